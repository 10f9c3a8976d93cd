"""Training speed: R runs of each method trained one after another, then in one batched model.

For each environment (LunarLander-v3 with 3 trajectories per run and CartPole-v1 with 10, by
default), ``--runs`` data sets are collected (expert ``--expert``, collection seeds
0..R-1: one data set per run, as the repeats of a benchmark cell) and every method in
``--algos`` is trained on them twice in this process: sequentially (``fit`` per run, seed
r) and batched (one ``fit_many`` over all runs). Both use the same configs: each method's
defaults, with the number of updates scaled by ``--steps-scale`` (1 = the defaults; smaller
values keep the script affordable on a shared machine, and the ratio of two equally scaled
loops does not depend on the scale beyond the fixed set-up costs). The script prints a
table of the wall times and ``batched_s / sequential_s`` (targets: <= 0.25 for bc, rcal,
iq_learn, avril and ckil; <= 0.5 for edm, valuedice and dsfn), and, with
``--json``, one object ``{"algorithms": {name: {"sequential_s", "batched_s", "ratio",
"per_run_sequential_s", "per_run_batched_s"}}, "engine_overhead": {...}, "load": ...}``.

The engine's per-update overhead is measured against a bare PyTorch loop of the same
network (BC's 2 x 64 ELU MLP, Adam, batch 64, numpy-drawn indices, the loss read only at
the end), as the ratio of their per-update times (target <= 1.2): against the loop with
torch's default Adam (``ratio``) and with the multi-tensor Adam the engine uses
(``ratio_same_adam``, bitwise the same updates: the engine's own overhead).

    OMP_NUM_THREADS=1 python benchmarks/training_speed.py
    python benchmarks/training_speed.py --algos bc,rcal --envs CartPole-v1 --steps-scale 0.1 --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

DEFAULT_ALGOS = "bc,rcal,iq_learn,avril,ckil,edm,valuedice,dsfn"
TRAJECTORIES = {"LunarLander-v3": 3, "CartPole-v1": 10}
STEP_FIELDS = ("steps", "pretrain_steps", "sf_steps", "dqn_steps")


def scaled_options(name: str, scale: float) -> dict[str, Any]:
    """The method's default update counts times ``scale`` (at least 10)."""
    from ckil.algorithms import make_learner

    cfg = make_learner(name).config
    return {f: max(10, round(getattr(cfg, f) * scale)) for f in STEP_FIELDS if hasattr(cfg, f)}


def time_method(name: str, data: list[Any], scale: float) -> dict[str, float]:
    from ckil.algorithms import make_learner

    opts = scaled_options(name, scale)
    seeds = list(range(len(data)))
    t0 = time.perf_counter()
    for d, s in zip(data, seeds):
        make_learner(name, **opts, seed=s).fit(d)
    seq = time.perf_counter() - t0
    t0 = time.perf_counter()
    make_learner(name, **opts).fit_many(data, seeds)
    bat = time.perf_counter() - t0
    r = len(data)
    return {
        "sequential_s": seq,
        "batched_s": bat,
        "ratio": bat / seq,
        "per_run_sequential_s": seq / r,
        "per_run_batched_s": bat / r,
        "options": opts,
    }


def engine_overhead(data: Any, steps: int, repeats: int = 3) -> dict[str, float]:
    """Per-update time of BC through the engine and of a bare loop of the same network."""
    import torch
    import torch.nn.functional as F

    from ckil.algorithms import make_learner
    from ckil.algorithms.base import obs_stats
    from ckil.policies import build_mlp

    def bare(foreach: bool | None = None) -> float:
        rng = np.random.default_rng(0)
        torch.manual_seed(0)
        net = build_mlp(data.obs_dim, data.n_actions, (64, 64), "elu")
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, foreach=foreach)
        mean, std = obs_stats(data.states)
        s = torch.as_tensor((data.states - mean) / std, dtype=torch.float32)
        a = torch.as_tensor(data.actions)
        t0 = time.perf_counter()
        for _ in range(steps):
            idx = torch.as_tensor(rng.integers(0, len(s), size=64))
            loss = F.cross_entropy(net(s[idx]), a[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        loss.item()
        return (time.perf_counter() - t0) / steps

    def engine() -> float:
        learner = make_learner("bc", steps=steps, log_every=100)
        t0 = time.perf_counter()
        learner.fit(data)
        return (time.perf_counter() - t0) / steps

    b = min(bare() for _ in range(repeats))
    bf = min(bare(foreach=True) for _ in range(repeats))
    e = min(engine() for _ in range(repeats))
    return {
        "bare_ms_per_update": 1e3 * b,
        "bare_foreach_adam_ms_per_update": 1e3 * bf,
        "engine_ms_per_update": 1e3 * e,
        "ratio": e / b,
        "ratio_same_adam": e / bf,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", default=DEFAULT_ALGOS, help="comma-separated algorithm names")
    p.add_argument("--envs", default="LunarLander-v3,CartPole-v1", help="comma-separated env ids")
    p.add_argument("--runs", type=int, default=10, help="runs (data sets and seeds) per method")
    p.add_argument("--expert", default="zoo", help="expert that collects the trajectories")
    p.add_argument("--steps-scale", type=float, default=1.0, help="multiplier on update counts")
    p.add_argument("--overhead-steps", type=int, default=2000, help="updates of the overhead test")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()

    from ckil.data import to_transitions
    from ckil.experts import collect

    load_before = os.getloadavg()
    algos = [a for a in args.algos.split(",") if a]
    results: dict[str, dict[str, dict[str, Any]]] = {}
    first_data = None
    for env in [e for e in args.envs.split(",") if e]:
        tau = TRAJECTORIES.get(env, 3)
        data = [
            to_transitions(collect(env, args.expert, tau, seed=1000 * r)) for r in range(args.runs)
        ]
        first_data = first_data or data[0]
        for name in algos:
            results.setdefault(name, {})[env] = time_method(name, data, args.steps_scale)
            x = results[name][env]
            print(  # progress, on stderr so that --json stays one object on stdout
                f"{env} {name}: sequential {x['sequential_s']:.1f}s, batched "
                f"{x['batched_s']:.1f}s, ratio {x['ratio']:.3f}",
                file=sys.stderr,
                flush=True,
            )
    assert first_data is not None
    overhead = engine_overhead(first_data, args.overhead_steps)
    load_after = os.getloadavg()
    summary = {
        name: {
            "sequential_s": sum(v["sequential_s"] for v in per_env.values()),
            "batched_s": sum(v["batched_s"] for v in per_env.values()),
        }
        for name, per_env in results.items()
    }
    for v in summary.values():
        v["ratio"] = v["batched_s"] / v["sequential_s"]
    out = {
        "algorithms": summary,
        "per_env": results,
        "engine_overhead": overhead,
        "runs": args.runs,
        "steps_scale": args.steps_scale,
        "expert": args.expert,
        "load": {"before": load_before, "after": load_after, "cores": os.cpu_count()},
        "torch_threads": __import__("torch").get_num_threads(),
    }
    if args.json:
        print(json.dumps(out))
        return
    print()
    print(
        f"{args.runs} runs per method and environment, update counts x {args.steps_scale}; "
        f"load average {load_before[0]:.1f} -> {load_after[0]:.1f} on {os.cpu_count()} cores"
    )
    print()
    print("| method | env | sequential (s) | batched (s) | batched / sequential |")
    print("|---|---|---|---|---|")
    for name, per_env in results.items():
        for env, v in per_env.items():
            print(
                f"| {name} | {env} | {v['sequential_s']:.1f} | {v['batched_s']:.1f} | "
                f"{v['ratio']:.3f} |"
            )
        s = summary[name]
        print(
            f"| {name} | all | {s['sequential_s']:.1f} | {s['batched_s']:.1f} | {s['ratio']:.3f} |"
        )
    o = overhead
    print()
    print(
        f"engine overhead (BC, {args.overhead_steps} updates, best of 3): engine "
        f"{o['engine_ms_per_update']:.3f} ms/update, bare PyTorch loop "
        f"{o['bare_ms_per_update']:.3f} ms/update (ratio {o['ratio']:.2f}), with the "
        f"engine's foreach Adam {o['bare_foreach_adam_ms_per_update']:.3f} ms/update "
        f"(ratio {o['ratio_same_adam']:.2f})"
    )


if __name__ == "__main__":
    main()
