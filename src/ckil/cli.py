"""The ``ckil`` command line: collect, train, evaluate, info, quickstart.

Every user error (missing file, bad format version, unknown environment or algorithm, data
that does not match the environment, a bad option value) is one line on stderr and exit
code 2. ``--json`` prints one JSON object on stdout instead of the human-readable text.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ckil.console import configure_logging, emit, subcommand, text_table
from ckil.errors import CkilError, ConfigError, first_line
from ckil.fileio import atomic_write_text, check_output, json_default

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM

# Modules that add sub-commands: each defines add_commands(subparsers, common, formatter).
_EXTRA_COMMANDS: list[str] = ["ckil.bench.cli", "ckil.experts.cli"]


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except for algorithm options (their help names the algorithm's default;
    the parser default None means "not given") and for None / off defaults, which say nothing."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.dest.startswith("algo_") or action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, no usage dump
        raise CkilError(f"{self.prog}: {message}")


def _count(low: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``low`` (seeds >= 0, workers and episodes >= 1)."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


_SEED = _count(0)
_POSITIVE = _count(1)


# ---------------------------------------------------------------- algorithm options
def _parse_field_value(f: dataclasses.Field[Any]) -> Callable[[str], Any]:
    default = f.default
    if isinstance(default, tuple):
        floats = bool(default) and all(isinstance(x, float) for x in default)
        conv, what = (float, "numbers") if floats else (int, "integers")

        def parse_tuple(s: str) -> tuple[Any, ...]:
            parts = [p for p in s.replace(" ", "").split(",") if p]
            try:
                return tuple(conv(p) for p in parts)
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"expected a comma-separated list of {what}, got {s!r}"
                ) from None

        return parse_tuple
    if isinstance(default, bool):
        return str
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float

    def parse_any(s: str) -> Any:
        if s.lower() in ("none", "null"):
            return None
        try:
            return float(s)
        except ValueError:
            return s

    return str if isinstance(default, str) else parse_any


def _add_algo_options(p: argparse.ArgumentParser, algo: str) -> list[str]:
    from ckil.algorithms.base import get_learner_class

    cls = get_learner_class(algo)
    g = p.add_argument_group(f"options of --algo {cls.name} (defaults shown)")
    names = []
    for f in dataclasses.fields(cls.Config):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        help_ = f"{f.metadata.get('help', '')} (default: {shown})"
        if f.metadata.get("choices"):
            help_ += f"; one of {', '.join(map(str, f.metadata['choices']))}"
        if isinstance(default, bool):
            g.add_argument(
                flag,
                dest=f"algo_{f.name}",
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_,
            )
        else:
            g.add_argument(
                flag,
                dest=f"algo_{f.name}",
                type=_parse_field_value(f),
                default=None,
                metavar="V",
                help=help_,
            )
        names.append(f.name)
    if cls.presets:
        g.description = "presets: " + ", ".join(sorted(cls.presets))
    return names


# ------------------------------------------------------------------------ commands
def cmd_collect(args: argparse.Namespace) -> int:
    from ckil.data import save_dataset
    from ckil.data.io import dataset_path
    from ckil.experts import collect

    expert_file = args.expert.split(":")[-1] if ":" in args.expert else None
    check_output(dataset_path(args.out), inputs=[expert_file], what="--out")
    ds = collect(
        args.env,
        args.expert,
        args.episodes,
        args.seed,
        epsilon=args.epsilon,
        deterministic=not args.sample,
        n_envs=args.n_envs,
        progress=not args.no_progress,
    )
    path = save_dataset(ds, args.out)
    s = ds.summary()
    text = (
        f"wrote {path}: {s['episodes']} episodes, {s['steps']} steps of {s['env_id']} "
        f"from expert {args.expert}; return {s.get('mean_return', float('nan')):.1f} ± "
        f"{s.get('std_return', float('nan')):.1f}, mean length {s['mean_length']:.1f}"
    )
    emit(args, {"path": str(path), **s}, text)
    return 0


def _training_data(args: argparse.Namespace, ds: Any) -> Any:
    from ckil.data import to_transitions

    if args.stride == 1:
        return ds
    offset: int | str = args.offset
    if args.offset != "random":
        try:
            offset = int(args.offset)
        except ValueError:
            raise CkilError(
                f"--offset must be an integer or 'random', got {args.offset!r}"
            ) from None
    return to_transitions(ds, stride=args.stride, offset=offset, seed=args.seed_offset)


def _check_dataset_env(ds: Any) -> None:
    """If the dataset names an environment Gymnasium knows, its spaces must match it.

    Training itself needs no environment; a dataset from an unregistered environment (or with
    no ``env_id``) is trained on without this check."""
    from ckil.envs import check_compatible, resolve_env_id
    from ckil.errors import DataError

    if not ds.env_id:
        return
    try:
        env_id = resolve_env_id(ds.env_id)
    except CkilError:
        return
    check_compatible(ds, env_id, what="dataset", error=DataError)


def cmd_train(args: argparse.Namespace) -> int:
    from ckil.algorithms.base import config_to_dict, get_learner_class, make_learner
    from ckil.data import load_dataset

    get_learner_class(args.algo)  # an unknown algorithm is reported before any loading
    inputs = [args.data, args.config]
    # Outputs are checked before the (possibly long) training, so that a bad --out cannot
    # throw a finished run away, and no output may overwrite an input.
    check_output(args.out, inputs=inputs, what="--out")
    if args.log:
        check_output(args.log, inputs=[*inputs, args.out], what="--log")
    if args.checkpoint:
        check_output(args.checkpoint, inputs=[*inputs, args.out, args.log], what="--checkpoint")
    ds = load_dataset(args.data)
    _check_dataset_env(ds)
    overrides: dict[str, Any] = {}
    if args.config:
        overrides.update(_read_json_options(args.config))
    for name in args.algo_fields:
        v = getattr(args, f"algo_{name}")
        if v is not None:
            overrides[name] = v
    learner = make_learner(args.algo, preset=args.preset, **overrides)
    if getattr(learner.config, "bandwidth", None) == "paper" and learner.config.h1 is None:
        # The paper's Table 1 bandwidth depends on the environment and tau, which the
        # algorithm never sees; here, at the boundary, they are the dataset's env_id and its
        # number of episodes (as a benchmark profile's 'paper_table1_h1' table passes them).
        from ckil.density.bandwidth import paper_h1

        h1 = paper_h1(ds.env_id, len(ds.episodes))
        learner = make_learner(args.algo, preset=args.preset, **{**overrides, "h1": h1})
        logging.getLogger("ckil.cli").info(
            "bandwidth 'paper': h1 = %g (Table 1, %s, tau = %d)", h1, ds.env_id, len(ds.episodes)
        )
    result = learner.fit(
        _training_data(args, ds),
        progress=not args.no_progress,
        checkpoint=args.checkpoint,
        checkpoint_every=args.checkpoint_every,
    )
    path = result.policy.save(args.out)
    if args.log:
        atomic_write_text(args.log, json.dumps(result.log.to_dict(), default=json_default))
    if args.checkpoint:  # the policy is written: the checkpoint has served its purpose
        Path(args.checkpoint).unlink(missing_ok=True)
    last = result.log.last()
    terms = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if k != "step")
    text = f"trained {learner.name} on {ds.n_steps} steps in {result.wall_time_s:.1f}s -> {path}\nfinal log: {terms}"
    emit(
        args,
        {
            "path": str(path),
            "algo": learner.name,
            "config": config_to_dict(learner.config),
            "wall_time_s": result.wall_time_s,
            "final_log": last,
        },
        text,
    )
    return 0


def _read_json_options(path: str) -> dict[str, Any]:
    """``train --config``: a JSON object of algorithm options."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"config file not found: {p}")
    try:
        raw = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        msg = first_line(err)
        raise ConfigError(f"{p}: not a JSON file of options ({msg})") from None
    if not isinstance(raw, dict):
        raise ConfigError(
            f"{p}: must hold a JSON object of algorithm options, got a {type(raw).__name__}"
        )
    return raw


def _load_policy_arg(args: argparse.Namespace) -> tuple[Any, str]:
    from ckil.experts import get_expert
    from ckil.policies import load_policy

    if args.policy and args.expert:
        raise CkilError("give either --policy or --expert, not both")
    if args.expert:
        return get_expert(args.expert, args.env), f"expert {args.expert}"
    if not args.policy:
        raise CkilError("evaluate needs --policy FILE or --expert NAME")
    return load_policy(args.policy), str(args.policy)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ckil.envs import check_compatible
    from ckil.evaluation import evaluate

    policy, label = _load_policy_arg(args)
    check_compatible(policy, args.env, what=label)
    r = evaluate(
        policy,
        args.env,
        args.episodes,
        args.seed,
        n_envs=args.n_envs,
        n_workers=args.workers,
        deterministic=not args.sample,
        variant=args.variant,
        progress=not args.no_progress,
    )
    text = (
        f"{label} on {r.env_id} ({r.variant}): mean return {r.mean:.2f} ± {r.std:.2f} "
        f"over {r.n_episodes} episodes (seeds {r.seed}..{r.seed + r.n_episodes - 1})"
    )
    emit(args, r.to_dict(), text)
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import ckil
    from ckil.algorithms import available_algorithms
    from ckil.envs import ENV_IDS

    if not args.file:
        payload = {
            "ckil_version": ckil.__version__,
            "algorithms": available_algorithms(),
            "environments": list(ENV_IDS),
        }
        text = (
            f"ckil {ckil.__version__}\nalgorithms: {', '.join(payload['algorithms'])}\n"
            f"environments: {', '.join(ENV_IDS)}"
        )
        emit(args, payload, text)
        return 0
    path = Path(args.file)
    if not path.exists():
        raise FileNotFoundError(f"file not found: {path}")
    if path.suffix == ".npz":
        from ckil.data import load_dataset

        s = load_dataset(path).summary()
        emit(args, s, "\n".join(f"{k}: {v}" for k, v in s.items()))
    else:
        from ckil.policies import read_policy_header

        h = read_policy_header(path)
        emit(args, h, json.dumps(h, indent=2))
    return 0


def cmd_quickstart(args: argparse.Namespace) -> int:
    from ckil.quickstart import run_quickstart

    res = run_quickstart(
        args.out,
        episodes=args.episodes,
        eval_episodes=args.eval_episodes,
        algo=args.algo,
        seed=args.seed,
        progress=not args.no_progress,
    )
    rows = [(r["name"], f"{r['mean']:.1f}", f"{r['std']:.1f}") for r in res["rows"]]
    text = (
        text_table(rows, ["policy", "mean return", "std"])
        + f"\n\n{args.algo} trained on {args.episodes} CartPole-v1 episodes in {res['train_s']:.1f}s; "
        f"evaluated on {args.eval_episodes} episodes.\nplot: {res['plot']}\npolicy: {res['policy']}"
    )
    emit(args, res, text)
    return 0


# --------------------------------------------------------------------------- parser
def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    p = _Parser(prog="ckil", description="Strictly batch imitation learning (CKIL and baselines).")
    from ckil import __version__

    p.add_argument("--version", action="version", version=f"ckil {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--json", action="store_true", help="print one JSON object instead of text")
        sp.add_argument("--no-progress", action="store_true", help="hide progress bars")

    fmt = _HelpFormatter
    with subcommand(
        sub, "collect", "record expert demonstrations to a .npz file", cmd_collect, fmt, common
    ) as c:
        c.add_argument(
            "--env",
            required=True,
            help="environment id or alias (cartpole, acrobot, lunarlander, mountaincar)",
        )
        c.add_argument(
            "--expert",
            default="heuristic",
            help="zoo | heuristic | random | sb3:[algo:]PATH | policy:PATH",
        )
        c.add_argument("--episodes", type=_POSITIVE, default=10, help="number of episodes")
        c.add_argument("--seed", type=_SEED, default=0, help="episode i resets with seed SEED+i")
        c.add_argument(
            "--epsilon",
            type=float,
            default=None,
            help="probability of replacing an action by a random one (default: 0.05 for "
            "--expert zoo on MountainCar-v0, the paper's perturbed heuristic; else 0)",
        )
        c.add_argument(
            "--sample",
            action="store_true",
            help="sample the expert's actions instead of taking its argmax",
        )
        c.add_argument("--n-envs", type=_POSITIVE, default=16, help="parallel environments")
        c.add_argument("--out", required=True, help="output .npz path")

    with subcommand(
        sub,
        "train",
        "train a policy on a .npz dataset (add --algo NAME --help for its options)",
        cmd_train,
        fmt,
        common,
    ) as t:
        t.add_argument("--algo", required=True, help="algorithm name (ckil info lists them)")
        t.add_argument("--data", required=True, help="dataset .npz written by ckil collect")
        t.add_argument("--out", required=True, help="output policy file (.safetensors)")
        t.add_argument("--preset", default=None, help="named preset of the algorithm, e.g. paper")
        t.add_argument(
            "--config", default=None, help="JSON file of algorithm options (flags override it)"
        )
        t.add_argument(
            "--stride",
            type=_POSITIVE,
            default=1,
            help="keep every STRIDE-th transition of each episode",
        )
        t.add_argument("--offset", default="0", help="subsampling offset: an integer or 'random'")
        t.add_argument("--seed-offset", type=_SEED, default=0, help="seed for --offset random")
        t.add_argument("--log", default=None, help="write the training log (JSON) here")
        t.add_argument(
            "--checkpoint",
            default=None,
            help="save the training here every --checkpoint-every updates; if the file "
            "exists, resume from it (removed once the policy is written)",
        )
        t.add_argument(
            "--checkpoint-every",
            type=_POSITIVE,
            default=1000,
            help="updates between checkpoints (with --checkpoint)",
        )
        algo = _scan_flag(argv, "--algo")
        fields: list[str] = []
        if algo:
            try:
                fields = _add_algo_options(t, algo)
            except CkilError:
                fields = []  # reported when the command runs
        t.set_defaults(algo_fields=fields)

    with subcommand(
        sub, "evaluate", "roll out a saved policy or an expert", cmd_evaluate, fmt, common
    ) as e:
        e.add_argument("--policy", default=None, help="policy file written by ckil train")
        e.add_argument(
            "--expert",
            default=None,
            help="evaluate an expert instead (zoo, heuristic, random, sb3:PATH)",
        )
        e.add_argument("--env", required=True, help="environment id or alias")
        e.add_argument(
            "--episodes", type=_POSITIVE, default=300, help="number of evaluation episodes"
        )
        e.add_argument(
            "--seed", type=_SEED, default=10_000, help="episode i resets with seed SEED+i"
        )
        e.add_argument(
            "--variant",
            default="normal",
            help="normal | start_shift (LunarLander, the paper's Table 2)",
        )
        e.add_argument(
            "--sample", action="store_true", help="sample actions instead of taking the argmax"
        )
        e.add_argument(
            "--n-envs", type=_POSITIVE, default=16, help="parallel environments per worker process"
        )
        e.add_argument(
            "--workers",
            type=_POSITIVE,
            default=min(4, os.cpu_count() or 1),
            help="worker processes (episodes split between them; numbers do not change)",
        )

    with subcommand(
        sub,
        "info",
        "versions, algorithms and environments; or describe a .npz / policy file",
        cmd_info,
        fmt,
        common,
    ) as i:
        i.add_argument(
            "file",
            nargs="?",
            default=None,
            help="dataset (.npz) or policy (.safetensors) to describe",
        )

    with subcommand(
        sub,
        "quickstart",
        "collect CartPole demos, train, evaluate, plot (a few minutes)",
        cmd_quickstart,
        fmt,
        common,
    ) as q:
        q.add_argument("--out", default="ckil-quickstart", help="output folder")
        q.add_argument(
            "--algo",
            default="ckil",
            help="algorithm to train (default: CKIL, default configuration)",
        )
        q.add_argument(
            "--episodes", type=_POSITIVE, default=3, help="expert demonstration episodes"
        )
        q.add_argument(
            "--eval-episodes", type=_POSITIVE, default=100, help="evaluation episodes per policy"
        )
        q.add_argument("--seed", type=_SEED, default=0, help="seed for collection and training")
    for module in _EXTRA_COMMANDS:
        importlib.import_module(module).add_commands(sub, common, fmt)
    return p


def _scan_flag(argv: Sequence[str], flag: str) -> str | None:
    for k, a in enumerate(argv):
        if a == flag and k + 1 < len(argv):
            return argv[k + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: stop the way Ctrl-C stops (finished work is kept, workers are ended)."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


def _on_sigterm_stop_cleanly() -> Any:
    """Make SIGTERM (``kill PID``, a scheduler's stop, a container's shutdown) take the Ctrl-C
    path instead of ending the process where it stands. Returns the handler to restore, or
    None where nothing was installed: off the main thread, and where SIGTERM was inherited as
    ignored (the parent asked for that; it is kept)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGTERM)
    if previous is signal.SIG_IGN:
        return None
    signal.signal(signal.SIGTERM, _raise_terminated)
    return previous


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    previous = _on_sigterm_stop_cleanly()
    try:
        return _main(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str]) -> int:
    try:
        args = build_parser(argv).parse_args(argv)
        configure_logging(quiet=bool(getattr(args, "json", False)))
        return int(args.func(args))
    except (CkilError, FileNotFoundError, json.JSONDecodeError) as err:
        msg = first_line(err)
        print(f"ckil: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # the file system refused (permissions, a full disk, ...)
        where = f"{err.filename}: " if err.filename else ""
        print(f"ckil: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_USAGE
    except Terminated:
        print("ckil: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("ckil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
