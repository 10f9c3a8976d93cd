"""Why CartPole on every 20th transition collapses (docs/results/paper/README.md).

For every BC run of ``figure1`` and ``figure1_sub20`` on CartPole-v1, load the run's saved
policy (the sweep's ``results.policies/``, not committed: rerun the slice to get them) and
the run's drawn episodes, and print the policy's agreement with the expert's own actions on
the expert's first 20 steps of those episodes and on the later steps, beside the run's
evaluation return. Nothing is retrained; no environment is stepped.

    python docs/results/paper/sub20_start_states.py [RESULTS] [EXTRA_DIR ...]

RESULTS defaults to docs/results/paper/results.jsonl; a policy is looked up next to it
(its row's ``policy_path``) and then under each EXTRA_DIR (the results folders of other
worktrees that ran slices of the same sweep).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ckil.bench.pools import get_pool
from ckil.data.episodes import Dataset
from ckil.data.transitions import to_transitions
from ckil.policies import load_policy

EARLY = 20  # the expert's first steps of an episode: one kept step in 20 on sub20 data


def main(results: Path, extra: list[Path]) -> None:
    rows = [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
    runs = [
        r
        for r in rows
        if r.get("type") == "run"
        and r.get("status") == "ok"
        and r["env_id"] == "CartPole-v1"
        and r["label"] == "bc"
        and r["experiment"] in ("figure1", "figure1_sub20")
    ]
    pool = get_pool("CartPole-v1", "zoo", 1000, 0)
    every = to_transitions(pool)
    first = every.timestep < EARLY
    for name, m in (("t < 20", first), ("t >= 20", ~first)):
        x = every.states[m, 0]
        print(f"pool cart position, {name}: mean {x.mean():+.3f}, std {x.std():.3f}")
    print("experiment     tau  repeat  return  kept t<20  agree t<20  agree t>=20")
    summary: dict[tuple[str, int], list[tuple[float, float, float]]] = {}
    for r in sorted(runs, key=lambda r: (r["experiment"], r["tau"], r["repeat"])):
        candidates = [d / r["policy_path"] for d in (results.parent, *extra)]
        path = next((p for p in candidates if p.exists()), candidates[0])
        if not path.exists():
            print(f"{r['experiment']:13s} {r['tau']:4d} {r['repeat']:7d}  (no policy file {path})")
            continue
        ds = Dataset(
            tuple(pool.episodes[i] for i in r["episodes"]),
            pool.n_actions,
            pool.obs_dim,
            pool.env_id,
            dict(pool.metadata),
        )
        full = to_transitions(ds)
        sub = r["subsample"]
        kept = to_transitions(ds, stride=sub["stride"], offset=sub["offset"])
        pred = np.asarray(load_policy(path).predict(full.states, deterministic=True))
        early = full.timestep < EARLY
        a_early = float(np.mean(pred[early] == full.actions[early]))
        a_late = float(np.mean(pred[~early] == full.actions[~early]))
        ret = float(r["eval"]["mean"])
        print(
            f"{r['experiment']:13s} {r['tau']:4d} {r['repeat']:7d} {ret:7.1f} "
            f"{int((kept.timestep < EARLY).sum()):10d} {a_early:11.3f} {a_late:12.3f}"
        )
        summary.setdefault((r["experiment"], r["tau"]), []).append((ret, a_early, a_late))
    print("\nper cell: mean return, mean agreement t<20, mean agreement t>=20, and over the")
    print("cell's repeats the correlation of the return with the agreement t<20")
    for (exp, tau), vals in sorted(summary.items()):
        v = np.array(vals)
        varies = v[:, 0].std() > 0 and v[:, 1].std() > 0
        corr = np.corrcoef(v[:, 0], v[:, 1])[0, 1] if varies else float("nan")
        print(
            f"{exp:13s} tau {tau:2d}: {v[:, 0].mean():6.1f}  {v[:, 1].mean():.3f}  "
            f"{v[:, 2].mean():.3f}  corr {corr:+.2f}"
        )


if __name__ == "__main__":
    args = sys.argv[1:] or ["docs/results/paper/results.jsonl"]
    main(Path(args[0]), [Path(a) for a in args[1:]])
