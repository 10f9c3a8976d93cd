"""CLI sub-commands of the expert zoo: ``ckil experts train|list`` and ``ckil pool``.

``ckil experts train ENV`` trains a zoo expert with Stable-Baselines3 (``[sb3]`` extra);
``ckil experts list`` prints the cards of the shipped experts; ``ckil pool ENV`` builds (or
loads from the cache) the paper's pool of 1000 expert trajectories.
"""

from __future__ import annotations

import argparse
from typing import Any

from ckil.console import emit, subcommand, text_table

__all__ = ["add_commands"]


def cmd_experts_train(args: argparse.Namespace) -> int:
    from ckil.experts.zoo_train import train_expert

    card = train_expert(
        args.env,
        args.workdir,
        out_dir=args.out,
        seed=args.seed,
        total_steps=args.steps,
        checkpoint_every=args.checkpoint_every,
        resume=not args.no_resume,
        progress=not args.no_progress,
    )
    ev = card["evaluation"]
    text = (
        f"{card['env_id']} ({card['algorithm']}, {card['training_steps']} steps, seed "
        f"{card['seed']}): return {ev['mean_return']:.2f} ± {ev['std_return']:.2f} over "
        f"{ev['episodes']} episodes, mean length {ev['mean_length']:.1f}"
    )
    emit(args, card, text)
    return 0


def cmd_experts_list(args: argparse.Namespace) -> int:
    from ckil.experts.zoo import zoo_cards

    cards = zoo_cards()
    rows = []
    for env_id, c in cards.items():
        ev = c["evaluation"]
        rows.append(
            (
                env_id,
                c["algorithm"] + (f" (epsilon {c['epsilon']})" if c.get("epsilon") else ""),
                c.get("training_steps", "-"),
                f"{ev['mean_return']:.2f}",
                f"{ev['std_return']:.2f}",
                f"{ev['mean_length']:.1f}",
            )
        )
    text = text_table(rows, ["environment", "expert", "steps", "mean return", "std", "mean length"])
    emit(args, {"experts": cards}, text)
    return 0


def cmd_experts_measure(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from ckil.experts.zoo import heuristic_card, measure_zoo_expert, zoo_card

    if args.write_card:
        card = heuristic_card(args.env, args.episodes, progress=not args.no_progress)
        from ckil.fileio import atomic_write_text

        out = Path(args.write_card) / f"{card['env_id']}.json"
        atomic_write_text(out, json.dumps(card, indent=2) + "\n")
        m, label = card["evaluation"], f"wrote {out}: "
    else:
        m, label = measure_zoo_expert(args.env, args.episodes, progress=not args.no_progress), ""
    text = (
        f"{label}zoo expert on {args.env}: return {m['mean_return']:.2f} ± {m['std_return']:.2f} "
        f"over {m['episodes']} episodes (seeds {m['seeds']}, epsilon {m['epsilon']}), mean "
        f"length {m['mean_length']:.1f}"
    )
    if not args.write_card:
        try:
            c = zoo_card(args.env)["evaluation"]
            text += f"\ncard: {c['mean_return']:.2f} ± {c['std_return']:.2f}, length {c['mean_length']:.1f}"
        except Exception as err:
            text += f"\n(no card: {err})"
    emit(args, m, text)
    return 0


def cmd_pool(args: argparse.Namespace) -> int:
    from ckil.experts.pools import get_pool

    ds, info = get_pool(
        args.env,
        expert=args.expert,
        n_episodes=args.episodes,
        seed=args.seed,
        cache_dir=args.cache_dir,
        progress=not args.no_progress,
        rebuild=args.rebuild,
        return_info=True,
    )
    s = ds.summary()
    cached = info["cached"]
    how = "loaded from cache" if cached else f"built in {info['build_s']:.1f}s"
    text = (
        f"pool {s['env_id']} (expert {args.expert}, seed {args.seed}): {s['episodes']} episodes, "
        f"{s['steps']} steps; return {s['mean_return']:.2f} ± {s['std_return']:.2f}, mean "
        f"length {s['mean_length']:.1f}; {how} -> {info['path']}"
    )
    emit(args, {**s, **info, "cached": cached}, text)
    return 0


def add_commands(subparsers: Any, common: Any, formatter: Any) -> None:
    ex = subparsers.add_parser(
        "experts",
        help="the shipped zoo experts: train (needs [sb3]) or list",
        formatter_class=formatter,
    )
    exsub = ex.add_subparsers(dest="experts_command", required=True, parser_class=type(ex))
    with subcommand(
        exsub,
        "train",
        "train a zoo expert with Stable-Baselines3 and RL-Zoo hyperparameters (resumable)",
        cmd_experts_train,
        formatter,
        common,
    ) as t:
        t.add_argument("env", help="CartPole-v1 | Acrobot-v1 | LunarLander-v3 (or an alias)")
        t.add_argument(
            "--workdir", default="ckil-experts", help="folder for checkpoints (resume reads them)"
        )
        t.add_argument(
            "--out",
            default=None,
            help="folder for ENV.safetensors and ENV.json (default: workdir/ENV)",
        )
        t.add_argument(
            "--seed", type=int, default=None, help="training seed (default: the config's)"
        )
        t.add_argument("--steps", type=int, default=None, help="total steps (default: the zoo's)")
        t.add_argument(
            "--checkpoint-every",
            type=int,
            default=None,
            help="steps between checkpoints (default: 1/20 of the run)",
        )
        t.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint")

    with subcommand(
        exsub,
        "measure",
        "re-measure a shipped expert (as collected: with its epsilon) and compare to its card",
        cmd_experts_measure,
        formatter,
        common,
    ) as m:
        m.add_argument("env", help="environment id or alias")
        m.add_argument(
            "--episodes", type=int, default=300, help="episodes (seeds 10000, 10001, ...)"
        )
        m.add_argument(
            "--write-card",
            default=None,
            metavar="DIR",
            help="heuristic experts: write ENV.json to DIR",
        )

    with subcommand(
        exsub, "list", "cards of the shipped experts", cmd_experts_list, formatter, common
    ):
        pass

    with subcommand(
        subparsers,
        "pool",
        "build or load the paper's pool of expert trajectories (cached)",
        cmd_pool,
        formatter,
        common,
    ) as p:
        p.add_argument("env", help="environment id or alias")
        p.add_argument("--expert", default="zoo", help="expert name (see ckil collect --help)")
        p.add_argument("--episodes", type=int, default=1000, help="trajectories in the pool")
        p.add_argument("--seed", type=int, default=0, help="episode i resets with seed SEED+i")
        p.add_argument(
            "--cache-dir",
            default=None,
            help="ckil cache folder; pools go to its pools/ (default: $CKIL_CACHE_DIR or ~/.cache/ckil)",
        )
        p.add_argument("--rebuild", action="store_true", help="rebuild even if cached")
