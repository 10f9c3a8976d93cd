"""Mutation-testing scope and driver (docs/testing.md), around mutmut 3.

    python benchmarks/mutation/scope.py run [FILE ...]    # test the scope's unfinished mutants
    python benchmarks/mutation/scope.py run --recheck [FILE ...]  # rerun the survivors only
    python benchmarks/mutation/scope.py summary           # per-file scores, survivors listed

mutmut mutates every function of the files in pyproject's ``[tool.mutmut] only_mutate``.
For most files the whole file is in scope; for the algorithms only their loss code is (the
loss helpers and the ``update`` functions), listed in ``SCOPE`` below as mutmut's mangled
function names (``x_func`` for a module function, ``xǁClassǁmethod`` for a method). Mutants of
other functions in those files are generated but never run, and are not counted.

Resumable: mutmut stores each verdict in ``mutants/``; ``run`` passes mutmut only the in-scope
mutants that have no verdict yet (mutmut reruns every mutant it is given by name), so an
interrupted run continues where it stopped. Changing a function's source makes mutmut forget
that function's verdicts. One test process (``--max-children 1``): run it niced.
"""

from __future__ import annotations

import collections
import fnmatch
import json
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

ALL = ["*"]
SCOPE: dict[str, list[str]] = {
    "src/ckil/density/kernels.py": ALL,
    "src/ckil/density/bandwidth.py": ALL,
    "src/ckil/density/ckde.py": ALL,
    "src/ckil/data/transitions.py": ALL,
    "src/ckil/evaluation.py": ALL,
    "src/ckil/algorithms/bc.py": ["x_bc_loss", "xǁBCǁupdate"],
    "src/ckil/algorithms/rcal.py": ["x_next_state_value", "x_rcal_loss", "xǁRCALǁupdate"],
    "src/ckil/algorithms/avril.py": ["x_avril_loss", "xǁAVRILǁupdate"],
    "src/ckil/algorithms/iq_learn.py": ["x_soft_value", "x_iq_learn_loss", "xǁIQLearnǁupdate"],
    "src/ckil/algorithms/edm.py": ["x_edm_loss", "x_sgld", "xǁEDMǁupdate"],
    "src/ckil/algorithms/valuedice.py": [
        "x_valuedice_objective",
        "x_actor_action_vector",
        "x_orthogonal_regularization",
        "x__nu_in",
        "xǁValueDICEǁupdate",
    ],
    "src/ckil/algorithms/dsfn.py": [
        "x_expert_feature_expectation",
        "x_successor_td_loss",
        "x_dqn_td_loss",
        "x_max_margin_weights",
        "xǁDSFNǁupdate",
        "xǁDSFNǁsf_update",
        "xǁDSFNǁdqn_update",
    ],
    "src/ckil/algorithms/ckil.py": ["x_balance_loss", "xǁCKILǁupdate"],
    "src/ckil/algorithms/ckil_tabular.py": [
        "xǁCountingEstimatorǁbalance_statistics",
        "xǁCKILTabularǁupdate",
        "xǁBCTabularǁupdate",
    ],
}


def module_of(path: str) -> str:
    return path.removeprefix("src/").removesuffix(".py").replace("/", ".")


def in_scope(path: str, mutant: str) -> bool:
    """Whether mutant ``module.function__mutmut_N`` of ``path`` is in the scope."""
    function = mutant.removeprefix(module_of(path) + ".").rsplit("__mutmut_", 1)[0]
    return any(fnmatch.fnmatchcase(function, p) for p in SCOPE[path])


def check_config() -> None:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]
    if sorted(cfg["only_mutate"]) != sorted(SCOPE):
        sys.exit("mutation: pyproject's [tool.mutmut] only_mutate and SCOPE list different files")


def verdicts() -> dict[str, dict[str, int | None]]:
    """In-scope mutants of each file and their mutmut exit codes (None: not run yet)."""
    out: dict[str, dict[str, int | None]] = {}
    for path in SCOPE:
        meta = ROOT / "mutants" / (path + ".meta")
        if not meta.exists():
            continue
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        out[path] = {k: v for k, v in codes.items() if in_scope(path, k)}
    return out


def patterns(files: list[str]) -> list[str]:
    return [f"{module_of(f)}.{p}__mutmut_*" for f in files for p in SCOPE[f]]


def run(files: list[str]) -> None:
    recheck = "--recheck" in files  # after new tests: only the survivors, tested again
    files = [f for f in files if f != "--recheck"]
    check_config()
    files = files or list(SCOPE)
    unknown = [f for f in files if f not in SCOPE]
    if unknown:
        sys.exit(f"mutation: not in the scope: {', '.join(unknown)}")
    known = verdicts()
    if any(f not in known for f in files):
        names = patterns(files)  # first run: mutmut generates the mutants, then runs them all
    else:
        todo = (0,) if recheck else (None,)
        names = [k for f in files for k, v in known[f].items() if v in todo]
    if not names:
        print("mutation: every in-scope mutant has a verdict")
        return
    cmd = ["mutmut", "run", "--max-children", "1", *names]
    subprocess.run(cmd, cwd=ROOT, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)


def summary() -> None:
    from mutmut.stats import status_by_exit_code

    total: collections.Counter[str] = collections.Counter()
    survivors = []
    print(f"{'file':40} {'mutants':>7} {'killed':>6} {'survived':>8} {'other':>5}  score")
    for path, codes in verdicts().items():
        c = collections.Counter(status_by_exit_code[v] for v in codes.values())
        killed = c["killed"] + c["timeout"]
        other = len(codes) - killed - c["survived"]
        score = 100 * killed / max(killed + c["survived"], 1)
        print(f"{path:40} {len(codes):7} {killed:6} {c['survived']:8} {other:5}  {score:.1f}%")
        total.update(c)
        survivors += [k for k, v in codes.items() if status_by_exit_code[v] == "survived"]
    killed = total["killed"] + total["timeout"]
    tested = killed + total["survived"]
    print(f"all: {dict(total)}; killed {killed} of {tested}: {100 * killed / max(tested, 1):.1f}%")
    for k in survivors:
        print("  not killed:", k)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "run":
        run(sys.argv[2:])
    elif len(sys.argv) == 2 and sys.argv[1] == "summary":
        summary()
    else:
        sys.exit(__doc__)
