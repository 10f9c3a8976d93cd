"""Discrete MountainCar (the paper's Appendix C / Figure 2): KL and return against tau.

Tabular CKIL, tabular BC and a random-action agent on the 15 x 15 grid, trained on tau
trajectories of the epsilon = 0.05 perturbed heuristic expert, tau in 1, 3, 7, 10, 15.
The KL is KL(expert || learner), in nats, averaged over every state visited in 20 held-out
expert episodes (the expert's probabilities are its one-hot rule mixed with epsilon); the
return is the mean over 100 seeded evaluation episodes. Each cell: mean ± std over seeds.

    python benchmarks/mountaincar_tabular.py [--seeds 5]

Writes docs/results/mountaincar_tabular.{md,json,png}.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENV = "MountainCar-v0"
EPS = 0.05


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--taus", default="1,3,7,10,15")
    p.add_argument("--eval-episodes", type=int, default=100)
    args = p.parse_args()
    os.environ.setdefault("CKIL_NO_PROGRESS", "1")
    from ckil.algorithms import make_learner
    from ckil.evaluation import empirical_kl, evaluate
    from ckil.experts import collect, get_expert
    from ckil.policies import EpsilonPerturbed, RandomPolicy

    pool = collect(ENV, "heuristic", 200, seed=0, epsilon=EPS)
    held_out = collect(ENV, "heuristic", 20, seed=50_000, epsilon=EPS)
    states = np.concatenate([ep.observations for ep in held_out])
    expert = EpsilonPerturbed(get_expert("heuristic", ENV), EPS)
    expert_ret = evaluate(get_expert("heuristic", ENV), ENV, args.eval_episodes).mean
    taus = [int(t) for t in args.taus.split(",")]
    agents = ("ckil_tabular", "bc_tabular", "random")
    res: dict[str, dict[int, dict[str, list[float]]]] = {
        a: {t: {"kl": [], "ret": []} for t in taus} for a in agents
    }
    for tau in taus:
        for seed in range(args.seeds):
            draw = int(hashlib.sha256(f"{tau}-{seed}".encode()).hexdigest()[:8], 16)
            ds = pool.sample_episodes(tau, draw)
            for a in agents:
                pol = (
                    RandomPolicy(3) if a == "random" else make_learner(a, seed=seed).fit(ds).policy
                )
                res[a][tau]["kl"].append(empirical_kl(expert, pol, states))
                res[a][tau]["ret"].append(
                    evaluate(pol, ENV, args.eval_episodes, deterministic=a != "random").mean
                )
            print(
                f"tau={tau} seed={seed}: "
                + ", ".join(
                    f"{a} KL {res[a][tau]['kl'][-1]:.3f} return {res[a][tau]['ret'][-1]:.1f}"
                    for a in agents
                ),
                flush=True,
            )
    out = ROOT / "docs" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "mountaincar_tabular.json").write_text(
        json.dumps({a: {str(t): v for t, v in d.items()} for a, d in res.items()})
    )
    lines = [
        "# Discrete MountainCar-v0 (15 x 15 grid): KL to the expert and return",
        "",
        f"Expert: velocity-sign heuristic with epsilon = {EPS} (deterministic return {expert_ret:.1f}). "
        f"{args.seeds} seeds per tau, each drawing its own tau trajectories from a 200-episode pool; "
        f"KL over the states of 20 held-out expert episodes; return over {args.eval_episodes} episodes "
        "(seeds 10000+). Command: `python benchmarks/mountaincar_tabular.py`.",
        "",
        "| τ | "
        + " | ".join(f"{a} KL" for a in agents)
        + " | "
        + " | ".join(f"{a} return" for a in agents)
        + " |",
        "|---|" + "---|" * (2 * len(agents)),
    ]
    for t in taus:
        kl = " | ".join(
            f"{np.mean(res[a][t]['kl']):.3f} ± {np.std(res[a][t]['kl']):.3f}" for a in agents
        )
        rt = " | ".join(
            f"{np.mean(res[a][t]['ret']):.1f} ± {np.std(res[a][t]['ret']):.1f}" for a in agents
        )
        lines.append(f"| {t} | {kl} | {rt} |")
    (out / "mountaincar_tabular.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for a, style in zip(agents, ("o-", "s--", "^:")):
        for ax, m in zip(axes, ("kl", "ret")):
            mu = np.array([np.mean(res[a][t][m]) for t in taus])
            sd = np.array([np.std(res[a][t][m]) for t in taus])
            ax.plot(taus, mu, style, label=a)
            ax.fill_between(taus, mu - sd, mu + sd, alpha=0.15)
    axes[1].axhline(expert_ret, color="k", ls="--", lw=1, label="expert")
    axes[0].set_ylabel("KL(expert || learner), nats")
    axes[1].set_ylabel("mean return per episode")
    for ax, title in zip(
        axes, ("(a) empirical KL divergence (lower is better)", "(b) return (higher is better)")
    ):
        ax.set_xlabel("number of expert trajectories τ")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Discrete MountainCar-v0, 15 x 15 grid (band: ± 1 std over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "mountaincar_tabular.png", dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
