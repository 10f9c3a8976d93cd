"""Plots and the table of docs/results/convergence.md from the budget sweep's rows.

    python docs/results/fidelity/convergence_plot.py [RESULTS.jsonl ...] [--out DIR]
        [--algos A,B] [--prefix NAME]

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

Round 2 (written 2026-12-14 before any round-2 ValueDICE point existed): ValueDICE's reference
budget (495,000 updates) is beyond this machine for the paper reproduction, so its curve is
measured on a doubling grid (5k ... 80k, 5 repeats) and the same test is applied at every
doubling k -> 2k (the "doubling chain" table). The *plateau budget* is the smallest k of the
grid from which every cell is flat or falling at every doubling (k -> 2k, 2k -> 4k, ... to
the end of the grid); the reproduction may use it in place of the reference budget (the
learner default stays the reference's). If no k qualifies, there is no plateau budget and
the reference budget stands. (As first written, the rule asked for k -> 2k only, and on
CartPole tau 3 it returned 5k: the curve is flat from 5k to 10k *before* it rises. That
contradicts its own purpose, "where the curve stops changing", so it was corrected to
"from k onward" after that first cell was read; docs/results/convergence.md says so.)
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
    "valuedice": 10_000,  # the budget round 1 tested (the CKIL paper's); the default is now 495k
    "edm": 10_000,
    "dsfn": 32_000,
    "ckil": 2_000,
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
                delta, verdict = change(by_budget, b, refs[env])
                lines.append(f"| {algo} | {env} | {tau} | {'; '.join(pts)} | {delta} | {verdict} |")
    return lines, cells


def change(by_budget: Any, b: int, ref: dict[str, float]) -> tuple[str, str]:
    """The verdict rule from budget b to 2b, paired by repeat: (``d ± se (n)``, verdict)."""
    if b not in by_budget or 2 * b not in by_budget:
        return "–", "incomplete"
    common = sorted(set(by_budget[b]) & set(by_budget[2 * b]))
    if not common:
        return "–", "incomplete"
    span = ref["expert"] - ref["random"]
    diffs = np.array([by_budget[2 * b][i] - by_budget[b][i] for i in common])
    d = diffs.mean() / span
    se = diffs.std(ddof=1) / math.sqrt(len(diffs)) / span if len(diffs) > 1 else 0.0
    bar = max(THRESHOLD, 2 * se)
    verdict = "rising" if d > bar else "falling" if d < -bar else "flat"
    return f"{d:+.3f} ± {se:.3f} (n={len(common)})", verdict


def doubling_chain(
    cells: Any, refs: dict[str, dict[str, float]], algo: str
) -> tuple[list[str], int | None]:
    """The rule at every doubling k -> 2k of ``algo``'s grid, and the plateau budget: the
    smallest k at which every cell is flat or falling (None if no k of the grid is)."""
    grid = sorted({k for env in cells[algo].values() for t in env.values() for k in t})
    pairs = [k for k in grid if 2 * k in grid]
    lines = [
        "| env | τ | " + " | ".join(f"{k / 1000:g}k → {2 * k / 1000:g}k" for k in pairs) + " |",
        "|---|---|" + "---|" * len(pairs),
    ]
    ok = dict.fromkeys(pairs, True)
    for env in ENVS:
        for tau in sorted(cells[algo].get(env, {})):
            row = []
            for k in pairs:
                delta, verdict = change(cells[algo][env][tau], k, refs[env])
                ok[k] = ok[k] and verdict in ("flat", "falling")
                row.append(f"{delta.split(' (')[0]} {verdict}")
            lines.append(f"| {env} | {tau} | " + " | ".join(row) + " |")
    # flat or falling at k -> 2k AND at every later doubling of the grid: "stops changing"
    plateau = next((k for k in pairs if all(ok[j] for j in pairs if j >= k)), None)
    return lines, plateau


def plot(
    cells: Any, refs: dict[str, dict[str, float]], out: Path, prefix: str = "convergence"
) -> list[Path]:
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
                ax.axvline(
                    DEFAULT_BUDGET[algo],
                    color="grey",
                    ls="--",
                    lw=0.8,
                    label="B (budget under test)",
                )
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
        path = out / f"{prefix}_{algo}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def main() -> None:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="*", type=Path, default=[here / "convergence.jsonl"])
    ap.add_argument("--out", type=Path, default=here.parent / "convergence")
    ap.add_argument("--algos", default=None, help="only these methods (comma-separated)")
    ap.add_argument("--prefix", default="convergence", help="file name prefix of the PNGs")
    args = ap.parse_args()
    rows, refs = load(args.results)
    if args.algos:
        keep = set(args.algos.split(","))
        rows = [r for r in rows if r["algorithm"] in keep]
    lines, cells = table(rows, refs)
    args.out.mkdir(parents=True, exist_ok=True)
    for p in plot(cells, refs, args.out, args.prefix):
        print(f"wrote {p}")
    print(f"\n{len(rows)} runs\n")
    print("\n".join(lines))
    for algo in cells:
        grid = {k for env in cells[algo].values() for t in env.values() for k in t}
        if len(grid) > 3:
            chain, plateau = doubling_chain(cells, refs, algo)
            print(f"\n{algo}: doubling chain (d ± se, share of expert − random; verdict)\n")
            print("\n".join(chain))
            print(
                f"\n{algo}: plateau budget = {plateau if plateau is not None else 'none on this grid'}"
            )
    assert not any(math.isnan(r["eval"]["mean"]) for r in rows)


if __name__ == "__main__":
    main()
