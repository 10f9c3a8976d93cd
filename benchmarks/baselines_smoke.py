"""Smoke benchmark of the baselines: every registered learner on the same few trajectories.

For each environment, ``--demos`` trajectories (default 3) are collected once from
``--expert`` (default: the built-in heuristic experts; pass another expert name, e.g. a
shipped ``zoo`` one, to rerun with it). Every algorithm in ``--algos`` that is registered
(default: bc, iq_learn, edm, rcal, valuedice, avril, dsfn, ckil) is trained on exactly these
transitions with each of ``--seeds`` training seeds, using its default config plus the
per-environment settings below, and evaluated deterministically for ``--episodes`` episodes
(evaluation seeds 10,000 onwards). The script prints a markdown table of the mean return ±
std over training seeds (sample std, ddof 1) and the mean training wall time, with the
expert's and a random policy's return for reference.

Per-environment settings: IQ-Learn's temperature is 0.01 on Acrobot (the reference's
value) and its default 0.001 elsewhere.

Every finished (algorithm, environment, seed) result is appended to ``--out`` (JSON lines)
as soon as it exists, and ``--resume`` skips the ones already there, so an interrupted run
loses nothing.

    OMP_NUM_THREADS=1 python benchmarks/baselines_smoke.py
    python benchmarks/baselines_smoke.py --algos bc,iq_learn --envs CartPole-v1 --seeds 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ckil.algorithms import available_algorithms, make_learner
from ckil.data import to_transitions
from ckil.errors import CkilError
from ckil.evaluation import evaluate, random_return
from ckil.experts import collect, get_expert

DEFAULT_ALGOS = "bc,iq_learn,edm,rcal,valuedice,avril,dsfn,ckil"
ENV_OVERRIDES: dict[tuple[str, str], dict[str, object]] = {
    ("iq_learn", "Acrobot-v1"): {"alpha": 0.01},
}


def fmt(values: list[float], digits: int = 1) -> str:
    v = np.asarray(values, dtype=float)
    sd = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return f"{v.mean():.{digits}f} ± {sd:.{digits}f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--expert", default="heuristic", help="expert name passed to ckil.experts.collect"
    )
    p.add_argument("--demos", type=int, default=3, help="expert trajectories per environment")
    p.add_argument("--data-seed", type=int, default=0, help="collection seed of the trajectories")
    p.add_argument("--stride", type=int, default=1, help="keep every STRIDE-th transition")
    p.add_argument("--seeds", type=int, default=3, help="training seeds 0..SEEDS-1")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per policy")
    p.add_argument("--algos", default=DEFAULT_ALGOS, help="comma-separated algorithm names")
    p.add_argument("--envs", default="CartPole-v1,Acrobot-v1", help="comma-separated env ids")
    p.add_argument("--out", default="baselines_smoke.jsonl", help="JSON-lines results file")
    p.add_argument("--resume", action="store_true", help="skip results already in --out")
    args = p.parse_args()

    registered = set(available_algorithms())
    algos = [a for a in args.algos.split(",") if a]
    missing = [a for a in algos if a not in registered]
    algos = [a for a in algos if a in registered]
    envs = [e for e in args.envs.split(",") if e]
    out = Path(args.out)
    done: dict[tuple[str, str, int], dict[str, float]] = {}
    if args.resume and out.exists():
        for line in out.read_text().splitlines():
            r = json.loads(line)
            done[(r["algo"], r["env"], r["seed"])] = r
    elif out.exists():
        out.unlink()
    print(
        f"algorithms: {', '.join(algos)}"
        + (f" (not registered: {', '.join(missing)})" if missing else "")
    )

    rows: list[str] = []
    for env in envs:
        ds = collect(env, args.expert, args.demos, args.data_seed)
        data = to_transitions(ds, stride=args.stride)
        expert = evaluate(get_expert(args.expert, env), env, args.episodes)
        rand = random_return(env, args.episodes)
        s = ds.summary()
        print(
            f"{env}: {args.demos} {args.expert} trajectories, {s['steps']} steps "
            f"(return {s['mean_return']:.1f}), {len(data)} transitions after stride {args.stride}"
        )
        rows.append(
            f"| {env} | expert ({args.expert}) | {expert.mean:.1f} ± {expert.std:.1f} (episodes) | – |"
        )
        rows.append(f"| {env} | random | {rand.mean:.1f} ± {rand.std:.1f} (episodes) | – |")
        # Seed-major order: an interrupted run has the same number of seeds for every algorithm.
        for seed in range(args.seeds):
            for algo in algos:
                key = (algo, env, seed)
                if key in done:
                    continue
                try:
                    fit = make_learner(algo, seed=seed, **ENV_OVERRIDES.get((algo, env), {})).fit(
                        data
                    )
                    r = evaluate(fit.policy, env, args.episodes)
                    rec = {
                        "algo": algo,
                        "env": env,
                        "seed": seed,
                        "return": r.mean,
                        "return_std": r.std,
                        "wall_time_s": fit.wall_time_s,
                    }
                    print(
                        f"  {algo} seed {seed}: return {r.mean:.1f}, train {fit.wall_time_s:.1f}s",
                        flush=True,
                    )
                except CkilError as err:
                    rec = {"algo": algo, "env": env, "seed": seed, "error": str(err)}
                    print(f"  {algo} seed {seed}: FAILED {err}", flush=True)
                done[key] = rec
                with out.open("a") as fh:
                    fh.write(json.dumps(rec) + "\n")
        for algo in algos:
            overrides = ENV_OVERRIDES.get((algo, env), {})
            recs = [done[(algo, env, seed)] for seed in range(args.seeds)]
            ok = [r for r in recs if "error" not in r]
            ret = fmt([r["return"] for r in ok]) if ok else "failed"
            wall = f"{np.mean([r['wall_time_s'] for r in ok]):.1f}" if ok else "–"
            failed = len(recs) - len(ok)
            extra = f" ({failed} of {args.seeds} seeds failed)" if failed else ""
            label = algo + (" " + json.dumps(overrides) if overrides else "")
            rows.append(f"| {env} | {label} | {ret}{extra} | {wall} |")

    print()
    print(
        f"Training data: {args.demos} trajectories per env from expert '{args.expert}' "
        f"(collection seed {args.data_seed}, stride {args.stride}); {args.seeds} training seeds; "
        f"{args.episodes} deterministic evaluation episodes per policy. Return: mean over seeds "
        f"of the per-policy mean return ± std over seeds (expert/random rows: over episodes)."
    )
    print()
    print("| env | algorithm | return | train time (s, mean) |")
    print("|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
