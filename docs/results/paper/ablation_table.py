"""The Appendix H ablation table of README.md: the mean evaluation return over repeats of
each (environment, ablated setting, τ) cell, one row per setting. A cell with fewer than
10 repeats shows its count in brackets; ``–`` marks a cell with no row yet.

    python docs/results/paper/ablation_table.py [--preset default|paper] [--std] [RESULTS]

``--preset default`` (the default) tabulates ``ablation_ckil_*`` (CKIL's default
configuration), ``--preset paper`` tabulates ``ablation_*`` (``ckil[paper]``). ``--std``
adds the standard deviation over repeats to each cell.
"""

from __future__ import annotations

import argparse
import collections
import statistics
from pathlib import Path

from ckil.bench.store import read_rows

DEFAULT = Path(__file__).with_name("results.jsonl")
TAUS = (1, 3, 7, 10, 15)
REPEATS = 10
PARAMS = {"lam": "λ", "lr": "lr", "hidden": "hidden"}
EXPERIMENTS = {
    "default": ("ablation_ckil_lambda", "ablation_ckil_lr", "ablation_ckil_network"),
    "paper": ("ablation_lambda", "ablation_lr", "ablation_network"),
}


def _setting(param: str, value: object) -> tuple[str, tuple[float, ...]]:
    """The row's label and its sort key (smaller values first, fewer layers first)."""
    if isinstance(value, list):
        return f"{PARAMS[param]} = " + "-".join(str(v) for v in value), (
            float(len(value)),
            *map(float, value),
        )
    assert isinstance(value, int | float), value
    return f"{PARAMS[param]} = {value}", (float(value),)


def table(rows: list[dict], experiments: tuple[str, ...], with_std: bool = False) -> list[str]:
    cells: dict[tuple[str, int, str, tuple[float, ...], int], list[float]] = (
        collections.defaultdict(list)
    )
    for r in rows:
        if r.get("type") != "run" or r.get("status") != "ok":
            continue
        if r.get("experiment") not in experiments:
            continue
        a = r["ablation"]
        label, key = _setting(a["param"], a["value"])
        order = list(PARAMS).index(a["param"])
        cells[(r["env_id"], order, label, key, r["tau"])].append(r["eval"]["mean"])
    settings = sorted({k[:4] for k in cells}, key=lambda k: (k[0], k[1], k[3]))
    out = [
        "| environment | setting | " + " | ".join(f"τ = {t}" for t in TAUS) + " |",
        "|---|---|" + "---|" * len(TAUS),
    ]
    for env, order, label, key in settings:
        shown = []
        for t in TAUS:
            v = cells.get((env, order, label, key, t), [])
            if not v:
                shown.append("–")
                continue
            s = f"{statistics.mean(v):.1f}"
            if with_std:
                s += f" ± {statistics.stdev(v):.1f}" if len(v) > 1 else " ± –"
            if len(v) != REPEATS:
                s += f" ({len(v)})"
            shown.append(s)
        out.append(f"| {env} | {label} | " + " | ".join(shown) + " |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="?", type=Path, default=DEFAULT)
    ap.add_argument("--preset", choices=sorted(EXPERIMENTS), default="default")
    ap.add_argument("--std", action="store_true", help="add the std over repeats")
    args = ap.parse_args()
    print("\n".join(table(read_rows(args.results), EXPERIMENTS[args.preset], args.std)))


if __name__ == "__main__":
    main()
