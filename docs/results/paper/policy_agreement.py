"""How often a run's final policy takes the expert's own action on the run's drawn episodes.

For every run selected (``--experiments``, ``--labels``, ``--envs``, ``--taus``), this loads
the run's saved policy and its drawn episodes, both full, whatever the run was trained on. It
then prints the fraction of the expert's steps where the policy's greedy action equals the
expert's. The fraction is given on the first ``--early`` steps of each episode and on the
later ones, beside the run's evaluation return and the share of each action the policy
picks. Nothing is retrained and no environment is stepped. The policy files are the
sweep's ``results.policies/`` folder, which is not committed; rerun the slice to get them.

    python docs/results/paper/policy_agreement.py docs/results/paper/results.jsonl \
        --experiments figure1,figure1_sub20 --labels bc --envs CartPole-v1 --early 20
    python docs/results/paper/policy_agreement.py docs/results/paper/results.jsonl \
        --experiments figure1 --labels bc,dsfn

A policy is looked up next to the results file (its row's ``policy_path``), then under
each ``--policies`` folder (the results folders of other worktrees that ran slices of the
same sweep). docs/results/paper/README.md quotes the output.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ckil.bench.pools import get_pool
from ckil.data.episodes import Dataset
from ckil.data.transitions import to_transitions
from ckil.policies import load_policy


def _csv(text: str | None) -> set[str] | None:
    return None if text is None else {t.strip() for t in text.split(",") if t.strip()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--experiments", default="figure1")
    ap.add_argument("--labels", default="bc")
    ap.add_argument("--envs", default=None, help="default: every environment")
    ap.add_argument("--taus", default=None, help="default: every tau")
    ap.add_argument("--early", type=int, default=20, help="steps counted as the start")
    ap.add_argument("--policies", type=Path, action="append", default=[])
    args = ap.parse_args()
    experiments, labels = _csv(args.experiments), _csv(args.labels)
    envs, taus = _csv(args.envs), _csv(args.taus)

    rows = [json.loads(x) for x in args.results.read_text().splitlines() if x.strip()]
    runs = [
        r
        for r in rows
        if r.get("type") == "run"
        and r.get("status") == "ok"
        and r["experiment"] in (experiments or ())
        and r["label"] in (labels or ())
        and (envs is None or r["env_id"] in envs)
        and (taus is None or str(r["tau"]) in taus)
    ]
    pools: dict[tuple[str, str], Dataset] = {}
    cells: dict[tuple[str, str, str, int], list[tuple[float, float, float]]] = defaultdict(list)
    print(
        f"{'experiment':14s} {'env':15s} {'label':10s} tau rep  return  "
        f"agree<{args.early}  agree>={args.early}  action shares"
    )
    for r in sorted(runs, key=lambda r: (r["experiment"], r["env_id"], r["label"], r["tau"])):
        found = [d / r["policy_path"] for d in (args.results.parent, *args.policies)]
        path = next((p for p in found if p.exists()), None)
        if path is None:
            print(f"{r['experiment']:14s} {r['env_id']:15s} {r['label']:10s} no policy file")
            continue
        pool = _pool(pools, r)
        ds = Dataset(
            tuple(pool.episodes[i] for i in r["episodes"]),
            pool.n_actions,
            pool.obs_dim,
            pool.env_id,
            dict(pool.metadata),
        )
        full = to_transitions(ds)
        pred = np.asarray(load_policy(path).predict(full.states, deterministic=True))
        early = full.timestep < args.early
        a_early = float(np.mean(pred[early] == full.actions[early]))
        a_late = float(np.mean(pred[~early] == full.actions[~early]))
        shares = np.bincount(pred, minlength=pool.n_actions) / len(pred)
        ret = float(r["eval"]["mean"])
        print(
            f"{r['experiment']:14s} {r['env_id']:15s} {r['label']:10s} {r['tau']:3d} "
            f"{r['repeat']:3d} {ret:7.1f} {a_early:9.3f} {a_late:10.3f}  "
            + " ".join(f"{s:.2f}" for s in shares)
        )
        cells[(r["experiment"], r["env_id"], r["label"], r["tau"])].append((ret, a_early, a_late))
    print(
        f"\nper cell (means over its repeats): return, agreement on the first {args.early} "
        "steps, agreement on the later steps, and the correlation of the return with the "
        "early agreement over the repeats"
    )
    for (exp, env, label, tau), vals in sorted(cells.items()):
        v = np.array(vals)
        varies = v[:, 0].std() > 0 and v[:, 1].std() > 0
        corr = np.corrcoef(v[:, 0], v[:, 1])[0, 1] if varies else float("nan")
        print(
            f"{exp:14s} {env:15s} {label:10s} tau {tau:2d} (n={len(v):2d}): "
            f"{v[:, 0].mean():7.1f}  {v[:, 1].mean():.3f}  {v[:, 2].mean():.3f}  "
            f"corr {corr:+.2f}"
        )
    for (env, _), pool in sorted(pools.items(), key=lambda kv: kv[0]):
        every = to_transitions(pool)
        first = every.timestep < args.early
        for name, m in ((f"t < {args.early}", first), (f"t >= {args.early}", ~first)):
            x = every.states[m]
            print(
                f"pool {env}, {name}: state mean {np.round(x.mean(0), 3).tolist()}, "
                f"std {np.round(x.std(0), 3).tolist()}"
            )


def _pool(pools: dict[tuple[str, str], Dataset], row: dict[str, Any]) -> Dataset:
    spec = row["pool"]
    key = (row["env_id"], json.dumps(spec, sort_keys=True))
    if key not in pools:
        pools[key] = get_pool(
            row["env_id"],
            spec["expert"],
            int(spec["size"]),
            int(spec.get("seed", 0)),
            float(spec.get("epsilon") or 0.0),
        )
    return pools[key]


if __name__ == "__main__":
    main()
