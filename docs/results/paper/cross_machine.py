"""Rows of one run spec trained on two machines: Figure 1's CKIL rows against the ablation
rows at the ablated default (λ = 0.001), which are the same runs (data, seeds, config) but
for the experiment name. Prints the markdown table of README.md, "Reproducibility across
machines", then the same check on one machine (:func:`same_machine`).

    python docs/results/paper/cross_machine.py [docs/results/paper/results.jsonl]
"""

from __future__ import annotations

import collections
import statistics
import sys
from pathlib import Path

from ckil.bench.store import read_rows

DEFAULT = Path(__file__).with_name("results.jsonl")


def main(path: Path) -> None:
    rows = [r for r in read_rows(path) if r.get("type") == "run" and r.get("status") == "ok"]
    fig = {
        (r["env_id"], r["tau"], r["repeat"], r["label"]): r
        for r in rows
        if r["experiment"] == "figure1"
    }
    spread: dict[tuple[str, int, str], list[float]] = collections.defaultdict(list)
    for (env, tau, _, label), r in fig.items():
        spread[(env, tau, label)].append(r["eval"]["mean"])
    pairs: dict[tuple[str, str], list[tuple[int, float, float, bool]]] = collections.defaultdict(
        list
    )
    for r in rows:
        a = r.get("ablation")
        if not a or a["param"] != "lam" or a["value"] != 0.001:
            continue
        base = r["label"].split(" ")[0]
        f = fig[(r["env_id"], r["tau"], r["repeat"], base)]
        assert f["seeds"] == r["seeds"] and f["episodes"] == r["episodes"]
        assert f["algo_config"] == r["algo_config"]
        same = f["eval"]["returns"] == r["eval"]["returns"]
        pairs[(base, r["env_id"])].append((r["tau"], f["eval"]["mean"], r["eval"]["mean"], same))
    print(
        "| configuration | environment | runs | identical returns | abs. run difference: median"
        " / max | largest abs. cell-mean difference (τ) | that cell's std over Figure 1's repeats |"
    )
    print("|---|---|---|---|---|---|---|")
    for (label, env), v in sorted(pairs.items()):
        diffs = [abs(b - a) for _, a, b, _ in v]
        cells: dict[int, tuple[list[float], list[float]]] = collections.defaultdict(
            lambda: ([], [])
        )
        for tau, a, b, _ in v:
            cells[tau][0].append(a)
            cells[tau][1].append(b)
        cell = {t: abs(statistics.mean(b) - statistics.mean(a)) for t, (a, b) in cells.items()}
        t = max(cell, key=cell.__getitem__)
        sd = statistics.stdev(spread[(env, t, label)])
        print(
            f"| `{label}` | {env} | {len(v)} | {sum(s for *_, s in v)} | "
            f"{statistics.median(diffs):.1f} / {max(diffs):.1f} | {cell[t]:.1f} (τ = {t}) | "
            f"{sd:.1f} |"
        )
    same_machine(rows)


def same_machine(rows: list[dict]) -> None:
    """The same run spec trained in different tasks on this machine: each ablation's
    default value (λ = 0.001, lr = 0.01, hidden 64-32) is one run spec in all three of its
    experiments. Prints how many of the specs trained more than once gave identical
    returns in every copy."""
    default = {"lam": 0.001, "lr": 0.01, "hidden": [64, 32]}
    copies: dict[tuple, list[dict]] = collections.defaultdict(list)
    for r in rows:
        a = r.get("ablation")
        if a and a["value"] == default[a["param"]]:
            key = (r["label"].split(" ")[0], r["env_id"], r["tau"], r["repeat"])
            copies[key].append(r)
    multi = [c for c in copies.values() if len(c) > 1]
    for c in multi:  # one run spec: the same data, seeds and config in every copy
        assert all(x["seeds"] == c[0]["seeds"] and x["episodes"] == c[0]["episodes"] for x in c)
        assert all(x["algo_config"] == c[0]["algo_config"] for x in c)
    same = sum(all(x["eval"]["returns"] == c[0]["eval"]["returns"] for x in c) for c in multi)
    print(
        f"\nsame machine: {same} of {len(multi)} run specs trained in 2-3 ablation experiments"
        " gave identical returns in every copy"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT)
