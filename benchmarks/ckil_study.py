"""The CKIL study: CKIL readings against BC on identical data (issue: CKIL, section 4).

For every environment, tau (number of expert trajectories), subsampling stride and seed,
one training set is drawn from an expert pool; every variant trains on exactly that set and
is evaluated on the same 100 seeded episodes. Rows are appended to a JSONL file as soon as
each run finishes, so an interrupted study resumes where it stopped (rerun the command).

    python benchmarks/ckil_study.py                       # heuristic experts, full study
    python benchmarks/ckil_study.py --expert zoo          # shipped reference experts
    python benchmarks/ckil_study.py --report-only         # rebuild the markdown table

Writes ``docs/results/ckil_study[_EXPERT].jsonl`` and ``.md``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# name -> (algorithm, preset, overrides). Every variant sees the same data.
VARIANTS: dict[str, tuple[str, str | None, dict[str, Any]]] = {
    "bc": ("bc", "paper", {}),
    "ckil_paper": ("ckil", "paper", {}),
    # The second literal reading: the paper preset with the normalising constants dropped;
    # and both with h read as a standard deviation (H = h^2 I).
    "ckil_paper_unnorm": ("ckil", "paper_unnormalized", {}),
    "ckil_paper_sd": ("ckil", "paper_sd", {}),
    "ckil_paper_sd_unnorm": ("ckil", "paper_sd_unnormalized", {}),
    # Today's default: the scale of the rule's h1 chosen on held-out demonstration episodes.
    "ckil_default": ("ckil", None, {}),
    # Fixed scales: the rule's h1 unscaled, and the earlier default 0.1 (chosen on returns).
    "ckil_scale1": ("ckil", None, {"bandwidth_scale": 1.0}),
    "ckil_scale01": ("ckil", None, {"bandwidth_scale": 0.1}),
}
ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3")

# The paper's Figure values (reference-results.md), read off the plots by eye.
PAPER = {
    ("CartPole-v1", 1): {"CKIL": 455, "BC": 130},
    ("CartPole-v1", 3): {"CKIL": 500, "BC": 310},
    ("Acrobot-v1", 1): {"CKIL": -82, "BC": -158},
    ("Acrobot-v1", 3): {"CKIL": -85, "BC": -95},
    ("LunarLander-v3", 1): {"CKIL": 25, "BC": -35},
    ("LunarLander-v3", 3): {"CKIL": 250, "BC": 180},
}


def derived_seed(*parts: Any) -> int:
    h = hashlib.sha256(json.dumps(parts).encode()).hexdigest()
    return int(h[:8], 16)


def get_pool(env_id: str, expert: str, size: int, cache: Path) -> Any:
    from ckil.data import load_dataset, save_dataset
    from ckil.experts import collect

    try:  # the shipped-expert pools, when that module exists
        from ckil.experts import pools  # type: ignore[attr-defined]

        if expert == "zoo":
            return pools.get_pool(env_id, expert="zoo", n_episodes=size, seed=0)
    except ImportError:
        pass
    path = cache / f"{env_id}-{expert.replace(':', '_').replace('/', '_')}-{size}.npz"
    if path.exists():
        return load_dataset(path)
    ds = collect(env_id, expert, size, seed=0, progress=True)
    save_dataset(ds, path)
    return ds


def run_one(job: dict[str, Any], pool: Any) -> dict[str, Any]:
    from ckil.algorithms.base import config_to_dict, make_learner
    from ckil.data import to_transitions
    from ckil.evaluation import evaluate

    algo, preset, overrides = VARIANTS[job["variant"]]
    ds = pool.sample_episodes(job["tau"], derived_seed(job["env"], job["tau"], job["seed"]))
    data = to_transitions(ds, stride=job["stride"], offset=0)
    learner = make_learner(algo, preset=preset, seed=job["seed"], **overrides)
    t0 = time.perf_counter()
    fit = learner.fit(data)
    train_s = time.perf_counter() - t0
    ev = evaluate(fit.policy, job["env"], job["eval_episodes"], seed=10_000)
    info = {
        k: v
        for k, v in fit.log.info.items()
        if k in ("bandwidth", "pi_star", "backend", "n_tuples")
    }
    if "bandwidth" in info:
        info["bandwidth"] = {k: v for k, v in info["bandwidth"].items() if k != "source"} | {
            "source": str(info["bandwidth"]["source"])[:60]
        }
    return {
        **job,
        "episodes": list(ds.metadata.get("subset_indices", [])),
        "n_transitions": len(data),
        "config": config_to_dict(learner.config),
        "train_s": train_s,
        "mean": ev.mean,
        "std": ev.std,
        "returns": [float(r) for r in ev.returns],
        "info": info,
    }


def key(row: dict[str, Any]) -> tuple[Any, ...]:
    return (row["env"], row["tau"], row["stride"], row["seed"], row["variant"])


def load_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a results file. (Rows written while the default was the fixed scale 0.1, before
    the selection rule existed, read as ``ckil_scale01``. Rows written before that default became
    0.1 were relabelled once by the configuration they ran: ``ckil_default`` at scale 1.0 is
    ``ckil_scale1``, the old ``ckil_cv_x0.1`` at scale 0.1 is today's ``ckil_default``; each
    row's ``config`` records what actually ran.)"""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill; it is rerun
            if (
                row.get("variant") == "ckil_default"
                and row.get("config", {}).get("bandwidth_scale") == 0.1
            ):
                # Written while the default was the fixed scale 0.1.
                row["variant"] = "ckil_scale01"
            rows.append(row)
    return rows


def report(rows: list[dict[str, Any]], out: Path, expert: str, variants: list[str]) -> str:
    from collections import defaultdict

    cells: dict[tuple[Any, ...], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    times: dict[str, list[float]] = defaultdict(list)
    paired: dict[tuple[Any, ...], dict[str, dict[int, float]]] = defaultdict(
        lambda: defaultdict(dict)
    )
    for r in rows:
        cells[(r["env"], r["tau"], r["stride"])][r["variant"]].append(r["mean"])
        paired[(r["env"], r["tau"], r["stride"])][r["variant"]][r["seed"]] = r["mean"]
        times[r["variant"]].append(r["train_s"])
    lines = [
        f"# CKIL study ({expert} experts)",
        "",
        "Mean return over seeds (each seed: its own draw of tau trajectories from the pool and its own",
        "initialisation; each trained policy evaluated on 100 episodes, seeds 10000-10099), ± the std",
        "over seeds. `stride 20` keeps every 20th transition of each episode (offset 0) with its true",
        "successor. Paper values are read off the paper's Figure 1 (full data or subsampled: not stated).",
        "",
        "Variants: "
        + "; ".join(
            f"`{v}` = {VARIANTS[v][0]}"
            + (f" preset {VARIANTS[v][1]}" if VARIANTS[v][1] else " default")
            + (f" {VARIANTS[v][2]}" if VARIANTS[v][2] else "")
            for v in variants
        ),
        "",
        "| env | τ | data | "
        + " | ".join(variants)
        + " | paper CKIL | paper BC | best CKIL − BC (95% CI) |",
        "|---|---|---|" + "---|" * len(variants) + "---|---|---|",
    ]
    for (env, tau, stride), by in sorted(cells.items()):
        vals = []
        for v in variants:
            x = by.get(v, [])
            vals.append(f"{np.mean(x):.1f} ± {np.std(x):.1f} (n={len(x)})" if x else "–")
        ck = [v for v in variants if v.startswith("ckil") and by.get(v)]
        diff = "–"
        if ck and by.get("bc"):
            best = max(ck, key=lambda v: float(np.mean(by[v])))
            p = paired[(env, tau, stride)]
            common = sorted(set(p[best]) & set(p["bc"]))
            d = np.array([p[best][s] - p["bc"][s] for s in common])
            if d.size >= 2:
                from scipy.stats import t as student_t

                half = float(student_t.ppf(0.975, d.size - 1)) * d.std(ddof=1) / np.sqrt(d.size)
                diff = f"{best}: {d.mean():+.1f} ({d.mean() - half:+.1f}, {d.mean() + half:+.1f})"
        pp = PAPER.get((env, tau), {})
        lines.append(
            f"| {env} | {tau} | {'full' if stride == 1 else f'stride {stride}'} | "
            + " | ".join(vals)
            + f" | {pp.get('CKIL', '–')} | {pp.get('BC', '–')} | {diff} |"
        )
    lines += [
        "",
        "Mean training wall time per run (s): "
        + ", ".join(f"{v} {np.mean(times[v]):.1f}" for v in variants if times[v]),
        "",
    ]
    text = "\n".join(lines)
    out.write_text(text)
    return text


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--expert", default="heuristic")
    p.add_argument("--envs", default=",".join(ENVS))
    p.add_argument("--taus", default="1,3")
    p.add_argument("--strides", default="1,20")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--pool-size", type=int, default=100)
    p.add_argument(
        "--out", default=None, help="results stem (default docs/results/ckil_study[_EXPERT])"
    )
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    os.environ.setdefault("CKIL_NO_PROGRESS", "1")
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    suffix = (
        "" if args.expert == "heuristic" else "_" + args.expert.replace(":", "_").replace("/", "_")
    )
    stem = Path(args.out) if args.out else ROOT / "docs" / "results" / f"ckil_study{suffix}"
    stem.parent.mkdir(parents=True, exist_ok=True)
    results = stem.with_suffix(".jsonl")
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}", file=sys.stderr)
        return 2
    done = {key(r) for r in load_rows(results)}
    if not args.report_only:
        cache = (
            Path(os.environ.get("CKIL_CACHE_DIR", Path.home() / ".cache" / "ckil")) / "study-pools"
        )
        cache.mkdir(parents=True, exist_ok=True)
        jobs = [
            {
                "env": e,
                "tau": t,
                "stride": s,
                "seed": seed,
                "variant": v,
                "expert": args.expert,
                "eval_episodes": args.eval_episodes,
            }
            for e in args.envs.split(",")
            for t in map(int, args.taus.split(","))
            for s in map(int, args.strides.split(","))
            for seed in range(args.seeds)
            for v in variants
        ]
        todo = [j for j in jobs if key(j) not in done]
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already done", flush=True)
        pools: dict[str, Any] = {}
        t_start = time.perf_counter()
        with results.open("a") as fh:
            for k, job in enumerate(todo):
                if job["env"] not in pools:
                    pools[job["env"]] = get_pool(job["env"], args.expert, args.pool_size, cache)
                row = run_one(job, pools[job["env"]])
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
                el = time.perf_counter() - t_start
                print(
                    f"[{k + 1}/{len(todo)} {el / 60:.1f} min] {job['env']} tau={job['tau']} stride={job['stride']} "
                    f"seed={job['seed']} {job['variant']}: {row['mean']:.1f} ({row['train_s']:.1f}s)",
                    flush=True,
                )
    print(report(load_rows(results), stem.with_suffix(".md"), args.expert, variants))
    return 0


if __name__ == "__main__":
    sys.exit(main())
