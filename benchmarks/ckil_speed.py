"""CKIL speed and memory on the same data, in one run (issue: CKIL, "Done when").

On 15 LunarLander-v3 trajectories it measures, each in a fresh subprocess (so peak memory
is the child's own maximum resident set size):

* the balance statistics A, B, C alone (bandwidth selection included);
* a full ``exact`` training run (statistics included);
* the same number of ``minibatch`` steps (Algorithm 1 as printed);
* BC with the paper's 10,000 updates;

and then the statistics for 10^5 CartPole-v1 transitions. It prints the ratios
exact / BC and the absolute times against the targets (exact <= 2x BC and <= 30 s;
10^5-transition statistics <= 60 s and <= 4 GB).

``--large`` adds (issue 12, CKIL at scale):

* the statistics for 10^6 CartPole-v1 transitions (2,000 heuristic episodes of 500 steps),
  target <= 5 minutes and <= 8 GB on 2 cores, with the neighbour-cap truncation reported;
* a CKIL training run (the default configuration, bandwidth-scale selection included) on
  a whole 1,000-trajectory CartPole-v1 zoo pool (500,000 transitions), and the same run at
  the fixed ``--scale`` (``pool_train_fixed``; the default's selection also fits the wide
  scales 1.0 and 0.3, whose kernels reach more than 5 % of the data, so the ``auto``
  backend computes them densely, O(n^2): hours at this size).

The statistics parts use the fixed ``--scale`` (default 0.1, the scale of the earlier
measurements) so that their numbers do not include the five validation fits of the
default's scale selection; the pool training run measures the default as a user gets it.

    python benchmarks/ckil_speed.py [--threads 2] [--large] [--only big_stats,huge_stats]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _data(env: str, episodes: int):
    from ckil.data import load_dataset, save_dataset
    from ckil.experts import collect

    path = f"/tmp/ckil-speed-{env}-{episodes}.npz"
    if os.path.exists(path):
        return load_dataset(path)
    ds = collect(env, "heuristic", episodes, seed=0)
    save_dataset(ds, path)
    return ds


SCALE = 0.1


def part(name: str) -> dict:
    from ckil.algorithms import make_learner
    from ckil.algorithms.ckil import CKIL
    from ckil.data import to_transitions

    if name == "big_stats":
        ds = _data("CartPole-v1", 200)
    elif name == "huge_stats":
        ds = _data("CartPole-v1", 2000)
    elif name in ("pool_train", "pool_train_fixed"):
        from ckil.experts.pools import get_pool

        ds = get_pool("CartPole-v1", "zoo", 1000, 0)
    else:
        ds = _data("LunarLander-v3", 15)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    out: dict = {"n_steps": ds.n_steps}
    if name in ("stats", "big_stats", "huge_stats"):
        learner = make_learner("ckil", bandwidth_scale=SCALE)
        assert isinstance(learner, CKIL)
        zz, _, _ = learner.standardized(to_transitions(ds).quadruples())
        bw = learner._bandwidths(zz, len(zz), SCALE)
        t_bw = time.perf_counter() - t0
        kde = learner._kde(bw, learner.config).fit(
            zz.states, zz.actions, zz.next_states, zz.next_actions, zz.n_actions
        )
        st = kde.balance_statistics(learner.config.balance_points)
        out.update(
            {
                "n_tuples": len(zz),
                "backend": st.backend,
                "nnz": st.nnz,
                "h1": bw["h1"],
                "scale": SCALE,
                "bandwidth_s": t_bw,
                "truncation": kde.truncation_,
            }
        )
    elif name in ("pool_train", "pool_train_fixed"):
        kw = {"bandwidth_scale": SCALE} if name == "pool_train_fixed" else {}
        fit = make_learner("ckil", **kw).fit(ds)
        info = fit.log.info
        out.update(
            {
                "n_tuples": info["n_tuples"],
                "backend": info.get("backend"),
                "h1": info["bandwidth"]["h1"],
                "scale": info["bandwidth"]["scale"],
                "truncation": info.get("truncation"),
            }
        )
    elif name == "exact":
        fit = make_learner("ckil", mode="exact").fit(ds)
        out.update({"steps": fit.log.last()["step"] + 1, "backend": fit.log.info.get("backend")})
    elif name == "minibatch":
        fit = make_learner("ckil", mode="minibatch").fit(ds)
        out.update({"steps": fit.log.last()["step"] + 1})
    elif name == "bc":
        fit = make_learner("bc", preset="paper").fit(ds)
        out.update({"steps": fit.log.last()["step"] + 1})
    out["wall_s"] = time.perf_counter() - t0
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss_increase_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 1024
    return out


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--part", default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--scale", type=float, default=0.1, help="fixed bandwidth scale of the statistics parts"
    )
    p.add_argument(
        "--large", action="store_true", help="add 10^6 transitions and a 1000-episode pool"
    )
    p.add_argument("--only", default=None, help="comma-separated parts to run")
    p.add_argument(
        "--part-timeout",
        type=float,
        default=None,
        help="stop a part after this many seconds and report that it did not finish",
    )
    args = p.parse_args()
    global SCALE
    SCALE = args.scale
    os.environ["CKIL_NO_PROGRESS"] = "1"
    if args.part:
        import torch

        torch.set_num_threads(args.threads)
        print(json.dumps(part(args.part)))
        return 0
    names = ["stats", "exact", "minibatch", "bc", "big_stats"]
    if args.large:
        names += ["huge_stats", "pool_train_fixed", "pool_train"]
    if args.only:
        names = [n for n in args.only.split(",") if n]
    if {"stats", "exact", "minibatch", "bc"} & set(names):
        _data("LunarLander-v3", 15)
    if "big_stats" in names:
        _data("CartPole-v1", 200)
    if "huge_stats" in names:
        _data("CartPole-v1", 2000)
    res = {}
    for name in names:
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        cmd = [sys.executable, __file__, "--part", name, "--threads", str(args.threads)]
        try:
            r = subprocess.run(
                [*cmd, "--scale", str(args.scale)],
                capture_output=True,
                text=True,
                env=env,
                check=False,
                timeout=args.part_timeout,
            )
        except subprocess.TimeoutExpired:
            res[name] = {"n_steps": 0, "wall_s": args.part_timeout, "timed_out": True}
            res[name]["peak_rss_mb"] = float("nan")
            print(f"{name:10s} did not finish within {args.part_timeout:.0f} s", flush=True)
            continue
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return 1
        res[name] = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"{name:10s} {json.dumps(res[name])}", flush=True)
    print()
    print(
        f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; torch threads {args.threads}"
    )
    print("| measurement | data | wall s | peak RSS MB | truncation |")
    print("|---|---|---|---|---|")
    labels = {
        "stats": "statistics A, B, C",
        "exact": "CKIL exact, full training",
        "minibatch": "CKIL minibatch, same steps",
        "bc": "BC, 10,000 updates",
        "big_stats": "statistics, 10^5 transitions",
        "huge_stats": "statistics, 10^6 transitions",
        "pool_train": "CKIL default training, 1000-episode CartPole pool",
        "pool_train_fixed": "CKIL training at the fixed --scale, 1000-episode CartPole pool",
    }
    for name in names:
        r = res[name]
        if r.get("timed_out"):
            print(f"| {labels[name]} | – | > {r['wall_s']:.0f} (not finished) | – | – |")
            continue
        data = f"{r.get('n_tuples', r['n_steps'])} {'tuples' if 'n_tuples' in r else 'steps'}"
        trunc = json.dumps(r.get("truncation")) if r.get("truncation") else "-"
        print(f"| {labels[name]} | {data} | {r['wall_s']:.1f} | {r['peak_rss_mb']:.0f} | {trunc} |")
    print()
    if "exact" in res and "bc" in res:
        ex, bc = res["exact"], res["bc"]
        print(
            f"exact / BC time ratio: {ex['wall_s'] / bc['wall_s']:.2f} (target <= 2); exact {ex['wall_s']:.1f}s (target <= 30 s)"
        )
    if "big_stats" in res:
        big = res["big_stats"]
        print(
            f"10^5-transition statistics: {big['wall_s']:.1f}s (target <= 60 s), peak RSS {big['peak_rss_mb']:.0f} MB (target <= 4096 MB)"
        )
    if "huge_stats" in res and not res["huge_stats"].get("timed_out"):
        huge = res["huge_stats"]
        print(
            f"10^6-transition statistics: {huge['wall_s']:.1f}s (target <= 300 s), peak RSS {huge['peak_rss_mb']:.0f} MB (target <= 8192 MB)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
