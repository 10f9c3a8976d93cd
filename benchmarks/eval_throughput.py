"""Evaluation throughput: vectorised ``evaluate`` against the one-episode-at-a-time loop.

For CartPole-v1 and LunarLander-v3 this script trains a BC policy on a few heuristic-expert
episodes (so that the evaluation episodes have realistic lengths), then evaluates it on the
same 300 seeded episodes twice in the same process: with ``ckil.evaluation.evaluate``
(``n_envs`` environments side by side, one batched policy call per step) and with
``evaluate_sequential`` (one environment, one policy call per step). It prints environment
steps per second for both and their ratio, and checks that both paths gave the same returns.

    OMP_NUM_THREADS=1 python benchmarks/eval_throughput.py [--episodes 300] [--n-envs 16]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--demos", type=int, default=5, help="expert episodes to train BC on")
    p.add_argument("--bc-steps", type=int, default=2000)
    p.add_argument("--envs", default="CartPole-v1,LunarLander-v3")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument(
        "--workers", type=int, default=2, help="worker processes for the third measurement"
    )
    args = p.parse_args()

    import torch

    from ckil.algorithms import make_learner
    from ckil.evaluation import evaluate, evaluate_sequential
    from ckil.experts import collect

    print(
        f"torch threads {torch.get_num_threads()}, cpus {os.cpu_count()}, "
        f"load average {os.getloadavg()[0]:.2f}, {platform.processor() or platform.machine()}"
    )
    rows = []
    for env_id in args.envs.split(","):
        demos = collect(env_id, "heuristic", args.demos, seed=0)
        policy = make_learner("bc", steps=args.bc_steps).fit(demos).policy
        t0 = time.perf_counter()
        vec = evaluate(policy, env_id, args.episodes, n_envs=args.n_envs)
        t_vec = time.perf_counter() - t0
        t0 = time.perf_counter()
        par = evaluate(policy, env_id, args.episodes, n_envs=args.n_envs, n_workers=args.workers)
        t_par = time.perf_counter() - t0
        t0 = time.perf_counter()
        seq = evaluate_sequential(policy, env_id, args.episodes)
        t_seq = time.perf_counter() - t0
        steps = int(vec.lengths.sum())
        same = (
            bool(np.array_equal(vec.lengths, seq.lengths))
            and bool(np.allclose(vec.returns, seq.returns))
            and bool(np.array_equal(par.returns, vec.returns))
        )
        rows.append(
            {
                "env": env_id,
                "episodes": args.episodes,
                "steps": steps,
                "mean_return": vec.mean,
                "vectorised_steps_per_s": steps / t_vec,
                "sequential_steps_per_s": int(seq.lengths.sum()) / t_seq,
                "vectorised_s": t_vec,
                "sequential_s": t_seq,
                "ratio": t_seq / t_vec,
                "workers": args.workers,
                "workers_s": t_par,
                "workers_ratio": t_seq / t_par,
                "same_returns": same,
            }
        )
    head = f"{'env':<16}{'episodes':>9}{'steps':>9}{'return':>9}{'vec steps/s':>13}{'seq steps/s':>13}{'ratio':>7}  same"
    print(f"n_envs={args.n_envs}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['env']:<16}{r['episodes']:>9}{r['steps']:>9}{r['mean_return']:>9.1f}"
            f"{r['vectorised_steps_per_s']:>13.0f}{r['sequential_steps_per_s']:>13.0f}"
            f"{r['ratio']:>6.2f}x  {r['same_returns']}   with {r['workers']} worker processes: "
            f"{r['workers_ratio']:.2f}x"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"n_envs": args.n_envs, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
