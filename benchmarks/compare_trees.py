"""One learner's training under two source trees: CPU time per update, and whether the
trained policies are bitwise equal.

For a change that should only make training faster, this checks both halves of that
claim in one run. ``--runs`` data sets of ``--episodes`` zoo-pool episodes each (the
paper profile's pool, episodes drawn with seeds 0..R-1) are trained with one ``fit_many``
(batched, as the sweep trains a cell's repeats) under tree A and under tree B. Each tree
runs in its own subprocess with ``PYTHONPATH=TREE/src``. The two trees alternate
``--repeats`` times, each process after a short warm-up fit. The script prints each
tree's median CPU time per update (``time.process_time``: less sensitive than wall time
to the other jobs on a shared machine), the ratio B / A, and whether every run's policy
scores on the training states are bitwise equal between the trees.

    OMP_NUM_THREADS=1 python benchmarks/compare_trees.py /path/to/old /path/to/new \
        --algo valuedice --env CartPole-v1 --runs 10 --steps 300
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def _worker(args: argparse.Namespace) -> None:
    import time

    import numpy as np
    import torch

    from ckil.algorithms import make_learner
    from ckil.bench.pools import draw_episodes, get_pool
    from ckil.data import to_transitions

    torch.set_num_threads(1)
    opts = json.loads(args.options)
    pool = get_pool(args.env, "zoo", 1000, 0)
    datas = [to_transitions(draw_episodes(pool, args.episodes, s)[0]) for s in range(args.runs)]
    seeds = list(range(args.runs))
    make_learner(args.algo, **{**opts, "steps": 5}).fit_many(datas, seeds)  # warm-up
    t0 = time.process_time()
    results = make_learner(args.algo, **{**opts, "steps": args.steps}).fit_many(datas, seeds)
    cpu = time.process_time() - t0
    probe = np.concatenate([d.states for d in datas])
    np.save(args.out, np.stack([r.policy.scores(probe) for r in results]))
    print(json.dumps({"ms_per_update": cpu / args.steps * 1000}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tree_a", type=Path, help="source tree A (holds src/ckil)")
    ap.add_argument("tree_b", type=Path, help="source tree B")
    ap.add_argument("--algo", default="valuedice")
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=3, help="episodes per run's data")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--options", default="{}", help="learner options as JSON")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return
    for tree in (args.tree_a, args.tree_b):
        if not (tree / "src" / "ckil").is_dir():
            sys.exit(f"compare_trees: {tree} has no src/ckil")
    times: dict[str, list[float]] = {"A": [], "B": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for key, tree in (("A", args.tree_a), ("B", args.tree_b)):
                env = {**os.environ, "PYTHONPATH": str(tree.resolve() / "src")}
                env.setdefault("OMP_NUM_THREADS", "1")
                env["CKIL_NO_PROGRESS"] = "1"
                cmd = [sys.executable, __file__, str(args.tree_a), str(args.tree_b)]
                cmd += ["--worker", "--out", str(Path(tmp) / f"{key}.npy")]
                for name in ("algo", "env", "runs", "episodes", "steps", "options"):
                    cmd += [f"--{name}", str(getattr(args, name))]
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
                if done.returncode != 0:
                    sys.exit(f"compare_trees: tree {key} failed:\n{done.stderr.strip()}")
                times[key].append(json.loads(done.stdout.strip().splitlines()[-1])["ms_per_update"])
        import numpy as np

        equal = bool(np.array_equal(np.load(Path(tmp) / "A.npy"), np.load(Path(tmp) / "B.npy")))
    a, b = statistics.median(times["A"]), statistics.median(times["B"])
    print(
        f"{args.algo} on {args.env}, {args.runs} runs batched, {args.steps} updates, "
        f"{args.repeats} alternations"
    )
    print(
        f"  A {args.tree_a}: {a:.2f} ms per update (each: {', '.join(f'{t:.2f}' for t in times['A'])})"
    )
    print(
        f"  B {args.tree_b}: {b:.2f} ms per update (each: {', '.join(f'{t:.2f}' for t in times['B'])})"
    )
    print(f"  ratio B / A: {b / a:.3f}; policies bitwise equal: {equal}")


if __name__ == "__main__":
    main()
