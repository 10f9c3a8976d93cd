"""Plots and the table of docs/results/convergence.md from the budget sweep's rows.

    python docs/results/fidelity/convergence_plot.py [RESULTS.jsonl ...] [--out DIR]

Reads the run rows of the sweeps (default: ``docs/results/fidelity/convergence.jsonl``),
keeps the latest ``ok`` row of every run id, and groups them by method, environment, tau
and budget (the number of updates). Every point is the final checkpoint of its own run.
Writes one PNG per method (rows: tau, columns: environment; thin lines: one repeat, the
same data draw and training seed at every budget; thick line: the mean) and prints the
markdown table: mean ± std over repeats at each budget, and the change from the default
budget B to 2B as a share of the expert-random range (paired by repeat).

The verdict rule (fixed before the curves were seen, in the issue's terms "has it
plateaued at our budget"): with d the paired mean change from B to 2B over the repeats and
se its standard error, both as shares of the expert-random range, a cell is *rising* when
d > max(5%, 2 se), *falling* when d < -max(5%, 2 se), else *flat*. It
reads returns only to decide whether more updates change them, never to pick a budget
among the points: a method that is rising somewhere goes to its reference budget.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3")
# The learner defaults (B) and the total number of updates of a DSFN label (5 rounds).
DEFAULT_BUDGET = {
    "bc": 10_000,
    "rcal": 10_000,
    "avril": 5_000,
    "iq_learn": 20_000,
    "valuedice": 10_000,
    "edm": 10_000,
    "dsfn": 32_000,
}
DSFN_TOTAL = {"x0.5": 16_000, "x1": 32_000, "x2": 64_000, "x4": 128_000, "paper": 900_000}
THRESHOLD = 0.05


def budget_of(row: dict[str, Any]) -> int:
    if row["algorithm"] == "dsfn":
        return DSFN_TOTAL[row["label"].split("@", 1)[1]]
    if row.get("ablation") and row["ablation"]["param"] == "steps":
        return int(row["ablation"]["value"])
    return int(row["algo_config"]["steps"])


def load(paths: list[Path]) -> tuple[list[dict[str, Any]], dict[str, dict[str, float]]]:
    latest: dict[str, dict[str, Any]] = {}
    refs: dict[str, dict[str, float]] = {}
    for p in paths:
        for line in p.read_text().splitlines():
            if not line.strip():
                continue
            r = json.loads(line)
            if r.get("type") == "reference":
                refs[r["env_id"]] = {"expert": r["expert"]["mean"], "random": r["random"]["mean"]}
            elif r.get("type") == "run":
                latest[r["run_id"]] = r
    rows = [r for r in latest.values() if r.get("status") == "ok"]
    return rows, refs


def table(rows: list[dict[str, Any]], refs: dict[str, dict[str, float]]) -> tuple[list[str], Any]:
    # cells[algo][env][tau][budget][repeat] = return
    cells: Any = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: defaultdict(dict))))
    for r in rows:
        cells[r["algorithm"]][r["env_id"]][r["tau"]][budget_of(r)][r["repeat"]] = r["eval"]["mean"]
    lines = [
        "| method | env | τ | mean ± std over repeats at each budget (updates; **B** = default) | B → 2B: d ± se, share of expert−random | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for algo in DEFAULT_BUDGET:
        if algo not in cells:
            continue
        b = DEFAULT_BUDGET[algo]
        for env in ENVS:
            for tau in sorted(cells[algo][env]):
                by_budget = cells[algo][env][tau]
                pts = []
                for k in sorted(by_budget):
                    v = np.array(list(by_budget[k].values()))
                    mark = "**" if k == b else ""
                    pts.append(
                        f"{mark}{k / 1000:g}k{mark}: {v.mean():.0f} ± {v.std():.0f} (n={len(v)})"
                    )
                delta, verdict = "–", "incomplete"
                if b in by_budget and 2 * b in by_budget:
                    common = sorted(set(by_budget[b]) & set(by_budget[2 * b]))
                    if common:
                        span = refs[env]["expert"] - refs[env]["random"]
                        diffs = np.array([by_budget[2 * b][i] - by_budget[b][i] for i in common])
                        d = diffs.mean() / span
                        se = (
                            diffs.std(ddof=1) / math.sqrt(len(diffs)) / span
                            if len(diffs) > 1
                            else 0.0
                        )
                        bar = max(THRESHOLD, 2 * se)
                        delta = f"{d:+.3f} ± {se:.3f} (n={len(common)})"
                        verdict = "rising" if d > bar else "falling" if d < -bar else "flat"
                lines.append(f"| {algo} | {env} | {tau} | {'; '.join(pts)} | {delta} | {verdict} |")
    return lines, cells


def plot(cells: Any, refs: dict[str, dict[str, float]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for algo, by_env in cells.items():
        taus = sorted({t for env in by_env.values() for t in env})
        all_k = [k for env in by_env.values() for t in env.values() for k in t]
        lo, hi = min([*all_k, DEFAULT_BUDGET[algo]]) / 1.4, max(all_k) * 1.4
        fig, axes = plt.subplots(
            len(taus), len(ENVS), figsize=(4 * len(ENVS), 3 * len(taus)), squeeze=False
        )
        for i, tau in enumerate(taus):
            for j, env in enumerate(ENVS):
                ax = axes[i][j]
                by_budget = by_env.get(env, {}).get(tau, {})
                ks = sorted(by_budget)
                repeats = sorted({rep for k in ks for rep in by_budget[k]})
                for rep in repeats:
                    xs = [k for k in ks if rep in by_budget[k]]
                    ax.plot(
                        xs,
                        [by_budget[k][rep] for k in xs],
                        "-o",
                        color=f"C{rep % 10}",
                        lw=0.8,
                        ms=3,
                        alpha=0.6,
                    )
                if ks:
                    ax.plot(
                        ks,
                        [np.mean(list(by_budget[k].values())) for k in ks],
                        "-s",
                        color="k",
                        lw=2,
                        label="mean",
                    )
                if env in refs:
                    ax.axhline(refs[env]["expert"], color="g", ls="--", lw=0.8, label="expert")
                    ax.axhline(refs[env]["random"], color="r", ls=":", lw=0.8, label="random")
                ax.axvline(DEFAULT_BUDGET[algo], color="grey", ls="--", lw=0.8, label="default")
                ax.set_xscale("log")
                ax.set_xlim(lo, hi)
                ax.set_xticks(sorted(set(all_k)))
                ax.set_xticklabels([f"{k / 1000:g}k" for k in sorted(set(all_k))], fontsize=7)
                ax.minorticks_off()
                ax.set_title(f"{algo}: {env}, τ = {tau}", fontsize=9)
                if i == len(taus) - 1:
                    ax.set_xlabel("updates (each point: final checkpoint of its own run)")
                if j == 0:
                    ax.set_ylabel("return (30 episodes)")
                if i == 0 and j == 0:
                    ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / f"convergence_{algo}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def main() -> None:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="*", type=Path, default=[here / "convergence.jsonl"])
    ap.add_argument("--out", type=Path, default=here.parent / "convergence")
    args = ap.parse_args()
    rows, refs = load(args.results)
    lines, cells = table(rows, refs)
    args.out.mkdir(parents=True, exist_ok=True)
    for p in plot(cells, refs, args.out):
        print(f"wrote {p}")
    print(f"\n{len(rows)} runs\n")
    print("\n".join(lines))
    assert not any(math.isnan(r["eval"]["mean"]) for r in rows)


if __name__ == "__main__":
    main()
