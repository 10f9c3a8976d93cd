"""``ckil quickstart``: demonstrations -> training -> evaluation -> table and plot."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

ENV_ID = "CartPole-v1"


def run_quickstart(
    out: str | Path = "ckil-quickstart",
    *,
    episodes: int = 3,
    eval_episodes: int = 100,
    algo: str = "ckil",
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Collect ``episodes`` CartPole-v1 episodes from the heuristic expert, train ``algo``,
    and evaluate the learner, the expert and a random policy on the same seeded episodes.
    Writes ``dataset.npz``, ``policy.safetensors``, ``results.json`` and ``comparison.png``
    into ``out``."""
    from ckil.algorithms.base import make_learner
    from ckil.data import save_dataset
    from ckil.evaluation import evaluate, random_return
    from ckil.experts import collect, get_expert
    from ckil.fileio import atomic_write_text, check_output

    out = check_output(out, what="quickstart folder", directory=True)
    for name in ("dataset.npz", "policy.safetensors", "results.json", "comparison.png"):
        check_output(out / name, what="quickstart output")
    out.mkdir(parents=True, exist_ok=True)
    ds = collect(ENV_ID, "heuristic", episodes, seed, progress=progress)
    save_dataset(ds, out / "dataset.npz")
    fit = make_learner(algo, seed=seed).fit(ds, progress=progress)
    fit.policy.save(out / "policy.safetensors")
    learner = evaluate(fit.policy, ENV_ID, eval_episodes, progress=progress)
    expert = evaluate(get_expert("heuristic", ENV_ID), ENV_ID, eval_episodes)
    rand = random_return(ENV_ID, eval_episodes)
    rows = [
        {"name": f"{algo} ({episodes} demos)", "mean": learner.mean, "std": learner.std},
        {"name": "expert (heuristic)", "mean": expert.mean, "std": expert.std},
        {"name": "random", "mean": rand.mean, "std": rand.std},
    ]
    plot = out / "comparison.png"
    _plot(
        rows,
        plot,
        f"{ENV_ID}: {algo} from {episodes} expert episodes ({eval_episodes} eval episodes)",
    )
    res = {
        "env_id": ENV_ID,
        "rows": rows,
        "train_s": fit.wall_time_s,
        "plot": str(plot),
        "policy": str(out / "policy.safetensors"),
        "dataset": str(out / "dataset.npz"),
    }
    atomic_write_text(out / "results.json", json.dumps(res, indent=2))
    return res


def _plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    names = [r["name"] for r in rows]
    ax.bar(
        names,
        [r["mean"] for r in rows],
        yerr=[r["std"] for r in rows],
        capsize=6,
        color=["tab:blue", "tab:green", "tab:gray"],
    )
    ax.set_ylabel("episode return (mean ± std)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    from ckil.fileio import save_figure

    try:
        save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
