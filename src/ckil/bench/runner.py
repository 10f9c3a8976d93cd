"""Run a sweep: one run = draw the data, train, save the policy, evaluate, return a row.

Execution
---------
* ``workers == 1`` (and no Ray): runs execute one after another in the driver process.
* ``workers > 1``: a ``spawn`` process pool; each worker sets
  ``torch.set_num_threads(max(1, cores // workers))`` (capped by ``OMP_NUM_THREADS`` when
  that is set) so that the workers together do not oversubscribe the cores.
* Ray (``ray=True`` or ``ray_address``): one Ray task per run, ``num_cpus=1``, one torch
  thread each. ``ray_address=None`` starts a local Ray instance with ``workers`` CPUs (all
  cores when ``workers`` is not given); an address joins an existing cluster, whose size
  decides the parallelism (``workers`` is then only recorded). The pools are built by the driver and shipped through
  Ray's object store, so cluster nodes need no shared file system.

In every mode the driver alone writes the results store: each finished run's policy file,
then its row, fsynced, the moment the run comes back. A run that raises is recorded as a
``failed`` row with the one-line reason (it does not stop the sweep); rerunning skips it
unless ``retry_failed`` is set.

Metrics: besides the evaluation returns, each run records the registered metrics its
experiment names (``metrics = ["kl"]`` in the config; :mod:`ckil.bench.metrics`) in the
row's ``metrics`` table. The runner itself knows no environment.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import os
import platform
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ckil.algorithms.base import FitResult, Learner, config_to_dict
from ckil.algorithms.checkpoint import Position, checkpoint_progress
from ckil.bench.config import (
    RunSpec,
    SweepConfig,
    expand_runs,
    plan_cells,
    select_runs,
    stable_hash,
)
from ckil.bench.store import ResultsStore
from ckil.data.transitions import Transitions
from ckil.errors import CheckpointError, CkilError, FormatError, described
from ckil.fileio import json_default

__all__ = [
    "checkpoint_folder",
    "execute_group",
    "execute_run",
    "group_runs",
    "plan_sweep",
    "remove_task_checkpoints",
    "resumed_first",
    "run_sweep",
    "task_checkpoint",
    "versions",
    "worker_threads",
]

logger = logging.getLogger("ckil.bench")


# ------------------------------------------------------------------------- helpers
@functools.cache
def source_hash() -> str:
    """The first 12 hex digits of a SHA-256 over ckil's own source files (their paths
    relative to the package and their bytes, in sorted order): which code produced a row,
    also where ``ckil.__version__`` did not change between two edits (a run that spans
    sessions, an editable install)."""
    import ckil

    root = Path(ckil.__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.suffix in (".py", ".toml", ".json") and "__pycache__" not in f.parts:
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def cpu_kernels() -> str:
    """The machine's architecture and the CPU kernels torch dispatches to on it, e.g.
    ``"x86_64 AVX512"``. Two machines with the same code and versions but different kernels
    round differently, so their trainings agree only up to float rounding (docs/benchmark.md,
    "What reproduces bitwise")."""
    import torch

    return f"{platform.machine() or 'unknown'} {torch.backends.cpu.get_cpu_capability()}"


def versions() -> dict[str, str]:
    """ckil (its version and :func:`source_hash`), Python and library versions of this
    process, and its CPU kernels (:func:`cpu_kernels`)."""
    from importlib import metadata

    import ckil

    out = {
        "ckil": ckil.__version__,
        "ckil_source": source_hash(),
        "python": platform.python_version(),
        "cpu": cpu_kernels(),
    }
    for pkg in ("torch", "numpy", "gymnasium", "scipy", "box2d", "stable-baselines3", "ray"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def worker_threads(workers: int) -> int:
    """Torch threads per worker: the cores split between the workers, at least one."""
    n = max(1, _cores() // max(1, workers))
    env = os.environ.get("OMP_NUM_THREADS")
    if env and env.isdigit() and int(env) > 0:
        n = min(n, int(env))
    return n


def _init_worker(threads: int) -> None:
    from ckil.workers import exit_with_parent

    exit_with_parent()  # a worker whose driver died stops instead of running on as an orphan
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    os.environ.setdefault("CKIL_NO_PROGRESS", "1")
    import torch

    torch.set_num_threads(threads)


# ------------------------------------------------------------------------- one run
def checkpoint_folder(results: str | Path) -> Path:
    """Where a sweep's tasks keep their checkpoints: ``RESULTS.checkpoints/`` next to the
    results file."""
    p = Path(results)
    return p.with_name(p.name + ".checkpoints")


def _run_row(spec: RunSpec) -> dict[str, Any]:
    """The fields of a run's row that are known before it runs."""
    return {
        "type": "run",
        "run_id": spec.run_id,
        "config_hash": spec.config_hash,
        "config_name": spec.config_name,
        "experiment": spec.experiment,
        "env_id": spec.env_id,
        "variant": spec.variant,
        "tau": spec.tau,
        "repeat": spec.repeat,
        "algorithm": spec.algo,
        "label": spec.label,
        "preset": spec.preset,
        "overrides": spec.overrides,
        "ablation": spec.ablation,
        "pool": spec.pool,
        "subsample": {"stride": spec.stride, "offset": spec.offset},
        "seeds": {"data": spec.data_seed, "train": spec.train_seed, "eval": spec.eval_seed},
        "versions": versions(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "torch_threads": _torch_threads(),
    }


def _failed(row: dict[str, Any], err: BaseException) -> None:
    row["status"] = "failed"
    row["error"] = described(err)


_RUN_ERRORS = (CkilError, ValueError, RuntimeError, FloatingPointError)


#: updates between two checkpoints of a sweep's training (see :func:`task_checkpoint`)
CHECKPOINT_EVERY = 1000


def task_checkpoint(specs: list[RunSpec], directory: str | Path | None) -> Path | None:
    """The checkpoint file of a task (one run, or the runs of a group trained together) in
    the sweep's checkpoint folder, ``None`` without one. A killed sweep's rerun finds it
    (the task's runs are the same), so a long training resumes instead of restarting; the
    driver removes it when the task's rows land (:func:`remove_task_checkpoints`)."""
    if directory is None:
        return None
    key = (
        specs[0].run_id
        if len(specs) == 1
        else "group-" + stable_hash([s.run_id for s in specs])[:24]
    )
    return Path(directory) / f"{key}.safetensors"


def resumed_first(groups: list[list[RunSpec]], directory: str | Path | None) -> list[list[RunSpec]]:
    """``groups`` with the tasks that have a checkpoint in ``directory`` first, the most
    trained first (the training time their checkpoints hold; plan order among equals), then
    the rest in plan order: a resumed sweep finishes its half-trained tasks, those with the
    most work in them first, before it starts new ones, so an interrupted sweep's cells
    complete sooner across sessions. A checkpoint whose header cannot be read counts as no
    training time (resuming it raises the clear error)."""
    return [t for t, _ in _resume_order(groups, directory)]


def _resume_order(
    groups: list[list[RunSpec]], directory: str | Path | None
) -> list[tuple[list[RunSpec], tuple[Path, Position | None, float] | None]]:
    """:func:`resumed_first`'s order, each task with its :func:`_held_checkpoint` (each
    checkpoint header read once)."""
    if directory is None or not Path(directory).is_dir():
        return [(t, None) for t in groups]
    held = [_held_checkpoint(t, directory) for t in groups]
    held_s = {i: h[2] for i, h in enumerate(held) if h is not None}
    started = sorted(held_s, key=lambda i: -held_s[i])  # stable: plan order among equals
    if started:
        logger.info(
            f"{len(started)} task(s) resume from a checkpoint in {directory}; they go first, "
            "the most trained first"
        )
    return [(groups[i], held[i]) for i in started] + [
        (t, h) for t, h in zip(groups, held, strict=True) if h is None
    ]


def _held_checkpoint(
    specs: list[RunSpec], directory: str | Path
) -> tuple[Path, Position | None, float] | None:
    """The task's checkpoint file in ``directory`` that holds the most training, with where
    that training stands and its time in seconds (``None`` and 0 for a file whose header
    cannot be read); ``None`` when the task has no checkpoint."""
    best: tuple[Path, Position | None, float] | None = None
    for f in _checkpoint_files(specs, directory):
        try:
            pos, s = checkpoint_progress(f)
        except FormatError:
            pos, s = None, 0.0
        if best is None or s > best[2]:
            best = (f, pos, s)
    return best


def _checkpoint_files(specs: list[RunSpec], directory: str | Path) -> Iterator[Path]:
    """Every checkpoint file of a task in ``directory``: its group's and each run's own (a
    group that fell back to single runs), and ``fit_many``'s per-model parts."""
    tasks = [specs] + ([[s] for s in specs] if len(specs) > 1 else [])
    for t in tasks:
        path = task_checkpoint(t, directory)
        assert path is not None
        yield from path.parent.glob(path.stem + "*")


def remove_task_checkpoints(specs: list[RunSpec], directory: str | Path | None) -> None:
    """Remove every checkpoint file of a task (:func:`_checkpoint_files`)."""
    if directory is None or not Path(directory).is_dir():
        return
    for f in list(_checkpoint_files(specs, directory)):
        f.unlink(missing_ok=True)


def _refuses_checkpoint(error: str, specs: list[RunSpec], directory: str | Path | None) -> bool:
    """Whether ``error`` (an exception's message, or a failed row's ``"Type: message"``) is
    the refusal of one of the task's checkpoint files: not a checkpoint, corrupted, another
    training's, or not fitting the learner's state. Every such error names the file."""
    if directory is None or not Path(directory).is_dir():
        return False
    return any(str(f) in error for f in _checkpoint_files(specs, directory))


def _land(
    specs: list[RunSpec],
    results: Sequence[tuple[dict[str, Any], bytes | None]],
    finish: Callable[[dict[str, Any], bytes | None], None],
    directory: Path | None,
) -> None:
    """Append a task's rows, then remove its checkpoints, unless a run failed because one of
    them was refused: that file stays for the user to inspect or delete (a rerun with
    ``--retry-failed`` meets it again), as the failed row's error says."""
    for row, blob in results:
        finish(row, blob)
    if not any(
        row["status"] != "ok" and _refuses_checkpoint(row.get("error", ""), specs, directory)
        for row, _ in results
    ):
        remove_task_checkpoints(specs, directory)


def _fit_kwargs(learner: Learner[Any, Any], path: Path | None) -> dict[str, Any]:
    if path is None or not learner.checkpointable:
        return {}
    path.parent.mkdir(parents=True, exist_ok=True)
    return {"checkpoint": path, "checkpoint_every": CHECKPOINT_EVERY}


def execute_run(
    spec: RunSpec,
    *,
    pool: Any = None,
    cache: str | None = None,
    save_policy: bool = True,
    checkpoints: str | Path | None = None,
) -> tuple[dict[str, Any], bytes | None]:
    """Train and evaluate one run; return its results row (without ``policy_path``) and the
    policy file's bytes. Errors become a ``failed`` row instead of an exception.
    ``checkpoints``: the sweep's checkpoint folder (:func:`task_checkpoint`)."""
    row = _run_row(spec)
    blob = None
    t0 = time.perf_counter()
    try:
        prep = _prepare(spec, row, pool, cache)
        ckpt = task_checkpoint([spec], checkpoints)
        fit = prep.learner.fit(prep.trans, **_fit_kwargs(prep.learner, ckpt))
        blob = _evaluate_and_save(spec, row, prep, fit, save_policy)
        row["status"] = "ok"
    except _RUN_ERRORS as err:
        _failed(row, err)
    row["run_wall_s"] = time.perf_counter() - t0
    row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return row, blob


def execute_group(
    specs: list[RunSpec],
    *,
    pool: Any = None,
    cache: str | None = None,
    save_policy: bool = True,
    checkpoints: str | Path | None = None,
) -> list[tuple[dict[str, Any], bytes | None]]:
    """Train the runs of one cell (the same config but the repeat: see :func:`group_runs`)
    in one batched model (``Learner.fit_many``), then evaluate each; one row per run, as
    :func:`execute_run` would give, in the order of ``specs``. A run whose training data or
    config fails, or a batched training that raises, falls back to running every run of the
    group alone, so that each failure is recorded against its own run. A group checkpoint
    that cannot be resumed fails every run of the group with the one-line reason instead
    (alone, the runs would ignore it and retrain from the start, in another batching).
    ``checkpoints``: the sweep's checkpoint folder (:func:`task_checkpoint`)."""
    if len(specs) == 1:
        return [
            execute_run(
                specs[0], pool=pool, cache=cache, save_policy=save_policy, checkpoints=checkpoints
            )
        ]
    t0 = time.perf_counter()
    rows = [_run_row(s) for s in specs]
    try:
        prepared = [_prepare(s, r, pool, cache) for s, r in zip(specs, rows, strict=True)]
        learners = [pr.learner for pr in prepared]
        configs = {stable_hash({**config_to_dict(lrn.config), "seed": 0}) for lrn in learners}
        if not learners[0].batchable or len(configs) != 1:
            raise _Ungroupable()
        fits = learners[0].fit_many(
            [pr.trans for pr in prepared],
            [int(getattr(lrn.config, "seed", 0)) for lrn in learners],
            **_fit_kwargs(learners[0], task_checkpoint(specs, checkpoints)),
        )
    except (_Ungroupable, *_RUN_ERRORS) as err:
        if isinstance(err, (FormatError, CheckpointError)) and _refuses_checkpoint(
            str(err), specs, checkpoints
        ):
            for row in rows:
                _failed(row, err)
                row["run_wall_s"] = (time.perf_counter() - t0) / len(specs)
                row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            return [(row, None) for row in rows]
        return [
            execute_run(s, pool=pool, cache=cache, save_policy=save_policy, checkpoints=checkpoints)
            for s in specs
        ]
    train_share = (time.perf_counter() - t0) / len(specs)
    out = []
    for spec, row, prep, fit in zip(specs, rows, prepared, fits, strict=True):
        t1 = time.perf_counter()
        blob = None
        try:
            blob = _evaluate_and_save(spec, row, prep, fit, save_policy)
            row["status"] = "ok"
        except _RUN_ERRORS as err:
            _failed(row, err)
        row["batched_runs"] = len(specs)
        row["run_wall_s"] = train_share + time.perf_counter() - t1
        row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        out.append((row, blob))
    return out


class _Ungroupable(Exception):
    """The runs of a group cannot share one batched model."""


def group_runs(specs: list[RunSpec], group: bool = True) -> list[list[RunSpec]]:
    """The repeats of each cell together (runs whose specs differ only in the repeat and the
    seeds it implies), in the order of their first run; ``group=False``: one run each.

    A learner that cannot batch (``batchable = False``, e.g. the tabular ones) gets one task per run:
    grouped, its repeats would only run one after the other inside one task, their rows
    landing together at its end, so an interrupt would lose every finished repeat."""
    if not group:
        return [[s] for s in specs]
    from ckil.algorithms import get_learner_class

    cells: dict[str, list[RunSpec]] = {}
    for s in specs:
        if not get_learner_class(s.algo).batchable:
            cells[s.run_id] = [s]
            continue
        d = s.to_dict()
        for k in ("run_id", "repeat", "data_seed", "train_seed"):
            d.pop(k)
        cells.setdefault(stable_hash(d), []).append(s)
    return list(cells.values())


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


@dataclass
class _Prepared:
    """A run's training data, its learner, and where the data came from."""

    trans: Transitions
    learner: Learner[Any, Any]
    pool: Any
    episodes: list[int]


def _prepare(spec: RunSpec, row: dict[str, Any], pool: Any, cache: str | None) -> _Prepared:
    """Draw the run's data (recording it in ``row``) and build its learner."""
    from ckil.algorithms.base import get_learner_class, make_learner, normalize_options
    from ckil.bench.pools import draw_episodes, get_pool
    from ckil.data import to_transitions

    p = spec.pool
    if pool is None:
        pool = get_pool(spec.env_id, p["expert"], p["size"], p["seed"], p["epsilon"], cache=cache)
    data, idx = draw_episodes(pool, spec.tau, spec.data_seed)
    row["episodes"] = idx
    rets = [ep.total_reward for ep in data.episodes if ep.total_reward is not None]
    row["data_return"] = float(np.mean(rets)) if rets else None
    row["data_steps"] = int(sum(len(ep) for ep in data.episodes))
    trans = to_transitions(data, stride=spec.stride, offset=spec.offset, seed=spec.data_seed)
    row["n_transitions"] = len(trans)
    overrides = dict(spec.overrides)
    fields = {f.name for f in dataclasses.fields(get_learner_class(spec.algo).Config)}
    if "seed" in fields and "seed" not in overrides:
        overrides["seed"] = spec.train_seed
    overrides = normalize_options(overrides)
    return _Prepared(trans, make_learner(spec.algo, preset=spec.preset, **overrides), pool, idx)


def _train_info(info: dict[str, Any]) -> dict[str, Any]:
    """The learner's ``log.info`` (what it chose or measured while training: CKIL's bandwidth
    and scale selection, DSFN's feature distances, ...) as JSON values; an entry JSON cannot
    hold is kept as its ``repr``, never dropped. ``batched_runs`` is left to the row's own
    field of that name."""
    out: dict[str, Any] = {}
    for k, v in info.items():
        if k == "batched_runs":
            continue
        try:
            out[str(k)] = json.loads(json.dumps(v, default=json_default, allow_nan=True))
        except (TypeError, ValueError):
            out[str(k)] = repr(v)
    return out


def _evaluate_and_save(
    spec: RunSpec, row: dict[str, Any], prep: _Prepared, fit: FitResult, save_policy: bool
) -> bytes | None:
    """Record the fit in ``row``, evaluate its policy, and return the policy file's bytes."""
    from ckil.bench.metrics import RunContext, compute_metrics
    from ckil.evaluation import evaluate

    p, learner, trans, pool, idx = spec.pool, prep.learner, prep.trans, prep.pool, prep.episodes
    row["algo_config"] = config_to_dict(learner.config)
    row["train_wall_s"] = fit.wall_time_s
    last = fit.log.last()
    row["final_log"] = {k: v for k, v in last.items() if k != "step"}
    row["train_info"] = _train_info(fit.log.info)
    t0 = time.perf_counter()
    res = evaluate(
        fit.policy,
        spec.env_id,
        spec.eval_episodes,
        spec.eval_seed,
        n_envs=spec.eval_n_envs,
        variant=spec.variant,
    )
    row["eval_wall_s"] = time.perf_counter() - t0
    row["eval"] = {
        "mean": res.mean,
        "std": res.std,
        "n_episodes": res.n_episodes,
        "seed": res.seed,
        "returns": [float(r) for r in res.returns],
        "lengths": [int(x) for x in res.lengths],
    }
    row["policy_class"] = type(fit.policy).__name__
    ctx = RunContext(
        env_id=spec.env_id,
        variant=spec.variant,
        policy=fit.policy,
        train=trans,
        pool=pool,
        episodes=tuple(idx),
        data_seed=spec.data_seed,
        expert=p["expert"],
        epsilon=float(p["epsilon"]),
        evaluation=res,
    )
    row["metrics"] = compute_metrics(spec.metrics, ctx)
    if not save_policy:
        return None
    with tempfile.TemporaryDirectory(prefix="ckil-bench-") as d:
        path = fit.policy.save(Path(d) / "policy.safetensors")
        return Path(path).read_bytes()


# ------------------------------------------------------------------ reference levels
def _reference_specs(runs: list[RunSpec]) -> list[dict[str, Any]]:
    seen: dict[str, dict[str, Any]] = {}
    for r in runs:
        ref = {
            "env_id": r.env_id,
            "variant": r.variant,
            "pool": r.pool,
            "eval_seed": r.eval_seed,
            "eval_episodes": r.eval_episodes,
        }
        rid = "ref-" + stable_hash(ref)[:16]
        seen.setdefault(rid, {"run_id": rid, **ref})
    return list(seen.values())


def reference_row(ref: dict[str, Any], pool: Any) -> dict[str, Any]:
    """Expert level (returns of the pool's episodes) and random level (a uniformly random
    policy on the evaluation episodes, in the run's variant)."""
    from ckil.evaluation import random_return

    rets = np.array([ep.total_reward for ep in pool.episodes if ep.total_reward is not None])
    rnd = random_return(ref["env_id"], ref["eval_episodes"], ref["eval_seed"], ref["variant"])
    return {
        "type": "reference",
        **ref,
        "expert": {
            "mean": float(rets.mean()) if rets.size else None,
            "std": float(rets.std()) if rets.size else None,
            "n_episodes": int(rets.size),
            "source": "pool episodes (collection seeds, unmodified environment)",
        },
        "random": {"mean": rnd.mean, "std": rnd.std, "n_episodes": rnd.n_episodes},
        "versions": versions(),
    }


# -------------------------------------------------------------------------- sweeps
def _ray_task(
    specs: list[RunSpec], pool: Any, save_policy: bool, source: str | None = None
) -> list[tuple[dict[str, Any], bytes | None]]:
    """One task of a Ray sweep. ``source``: the driver's :func:`source_hash`; a worker
    whose ckil differs stops the sweep instead of adding rows of other code to it."""
    _check_same_source(source)
    _init_worker(1)
    return execute_group(specs, pool=pool, save_policy=save_policy)


def _check_same_source(expected: str | None) -> None:
    """Raise :class:`CkilError` if this process's ckil source is not ``expected``.

    A Ray worker imports ckil from its own node and working directory. A ckil installed
    differently there, or a relative ``PYTHONPATH`` that the workers resolve elsewhere,
    would otherwise train with other code than the driver's, silently."""
    got = source_hash()
    if expected is not None and got != expected:
        import ckil

        raise CkilError(
            f"a Ray worker on {socket.gethostname()} runs ckil source {got} from "
            f"{Path(ckil.__file__).parent}, but the driver runs {expected}: install the same "
            "ckil on every node (an editable install or an absolute PYTHONPATH)"
        )


def run_sweep(
    cfg: SweepConfig,
    results: str | Path,
    *,
    workers: int | None = None,
    ray: bool = False,
    ray_address: str | None = None,
    cache: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    group: bool = True,
    only: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Any]:
    """Run every unfinished run of ``cfg``, appending rows to ``results`` as they finish.

    ``only`` restricts the sweep to a slice (:func:`ckil.bench.config.select_runs`, e.g.
    ``{"experiment": ["figure1"], "env": ["CartPole-v1"]}``); the slice's runs keep their
    ``run_id``, so the whole sweep later resumes from what the slice finished.

    With ``group`` (the default) the unfinished repeats of each cell are one task that trains
    them in one batched model (:func:`execute_group`); rows stay one per run and the numbers
    equal those of ungrouped runs up to float rounding.

    Notices, pool sources and failed runs are logged to ``logging.getLogger("ckil.bench")``;
    progress is a progress bar (``progress=False`` hides it).

    The results file is locked for the whole sweep (:class:`~ckil.bench.store.ResultsStore`):
    a second sweep on the same file fails at once with one line naming this process."""
    store = ResultsStore(results)
    store.open(log=logger.warning)
    try:
        return _run_sweep(
            cfg,
            store,
            workers=workers,
            ray=ray,
            ray_address=ray_address,
            cache=cache,
            retry_failed=retry_failed,
            progress=progress,
            group=group,
            only=dict(only or {}),
        )
    finally:
        store.close()


def _select(
    cfg: SweepConfig, store: ResultsStore, only: dict[str, Sequence[str]], retry_failed: bool
) -> tuple[list[RunSpec], dict[str, Any], list[RunSpec], list[str]]:
    """The sweep's selected runs, the whole sweep's cells (``plan_cells``, also when a slice
    runs), the selected runs still to do (unfinished, or failed with ``retry_failed``) and
    the notices of expanding the config (logged too)."""
    notices: list[str] = []
    runs = expand_runs(cfg, notices)
    for n in notices:
        logger.info(f"notice: {n}")
    if not runs:
        raise CkilError(f"sweep {cfg.name!r} has no runs (no registered algorithm matched)")
    plan = plan_cells(runs)
    runs = select_runs(runs, only)
    if not runs:
        raise CkilError(f"sweep {cfg.name!r}: no run matches every key of the selection {only}")
    failed_ids = {r["run_id"] for r in store.rows if r["type"] == "run" and r["status"] == "failed"}

    def pending(rid: str) -> bool:
        return not store.finished(rid) or (retry_failed and rid in failed_ids)

    return runs, plan, [r for r in runs if pending(r.run_id)], notices


def _remaining_s(pos: Position | None, elapsed_s: float) -> float | None:
    """The training time a checkpointed task still needs at the pace it has trained so far:
    known for a first stage whose length the checkpoint records, else ``None``."""
    if pos is None or pos.stage != 0 or pos.steps is None or pos.step <= 0:
        return None
    return elapsed_s / pos.step * max(pos.steps - pos.step, 0)


def plan_sweep(
    cfg: SweepConfig,
    results: str | Path,
    *,
    ray: bool = False,
    retry_failed: bool = False,
    group: bool = True,
    only: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Any]:
    """What :func:`run_sweep` with the same arguments would train, in its order, without
    training, building a pool or writing anything (``ckil bench --dry-run``).

    Returns ``runs_total`` (the selection's runs), ``runs_finished`` (those ``results``
    already holds), ``runs_todo`` and ``tasks``: one dict per task (the runs trained
    together) with its ``experiment``, ``env_id``, ``tau``, ``label``, ``repeats`` and
    ``run_ids``, and ``checkpoint``: ``None``, or the checkpoint it resumes from (``path``;
    the ``stage``/``name``/``step`` it stands at and the stage's length ``steps``, absent
    where its header cannot be read, ``steps`` ``None`` in checkpoints written before ckil
    recorded it; the training ``elapsed_s`` it holds; and ``remaining_s``, the training time
    its first stage still needs at that pace, ``None`` where unknown); and the config's
    ``notices``."""
    store = ResultsStore(results)  # reads the file; takes no lock
    runs, _, todo, notices = _select(cfg, store, dict(only or {}), retry_failed)
    ckpt_dir = None if ray else checkpoint_folder(store.path)
    tasks = []
    for g, held in _resume_order(group_runs(todo, group), ckpt_dir):
        ckpt = None
        if held is not None:
            path, pos, elapsed = held
            ckpt = {
                "path": str(path),
                **(dataclasses.asdict(pos) if pos else {}),
                "elapsed_s": elapsed,
                "remaining_s": _remaining_s(pos, elapsed),
            }
        s = g[0]
        tasks.append(
            {
                "experiment": s.experiment,
                "env_id": s.env_id,
                "tau": s.tau,
                "label": s.label,
                "repeats": [x.repeat for x in g],
                "run_ids": [x.run_id for x in g],
                "checkpoint": ckpt,
            }
        )
    return {
        "sweep": cfg.name,
        "config_hash": cfg.config_hash,
        "results": str(store.path),
        "runs_total": len(runs),
        "runs_finished": len(runs) - len(todo),
        "runs_todo": len(todo),
        "tasks": tasks,
        "notices": notices,
    }


def _run_sweep(
    cfg: SweepConfig,
    store: ResultsStore,
    *,
    workers: int | None,
    ray: bool,
    ray_address: str | None,
    cache: str | None,
    retry_failed: bool,
    progress: bool,
    group: bool,
    only: dict[str, Sequence[str]],
) -> dict[str, Any]:
    from ckil.bench.pools import get_pool, pool_source
    from ckil.progress import progress_bar

    use_ray = ray or ray_address is not None
    if workers is None:  # local: one process; a local Ray instance: every core
        workers = _cores() if use_ray and ray_address is None else 1
    if workers < 1:
        raise CkilError(f"--workers must be >= 1, got {workers}")
    runs, plan, todo, notices = _select(cfg, store, only, retry_failed)
    t_start = time.time()
    logger.info(
        f"sweep {cfg.name} ({cfg.config_hash}): {len(runs)} runs, {len(runs) - len(todo)} already "
        f"in {store.path}, {len(todo)} to do"
    )
    # Pools (built once in the driver, cached on disk) and the reference levels.
    pools: dict[str, Any] = {}
    for r in runs:
        k = stable_hash([r.env_id, r.pool])
        if k not in pools:
            p = r.pool
            src = pool_source(r.env_id, p["expert"], p["size"], p["seed"], p["epsilon"], cache)
            logger.info(f"pool {r.env_id}: {p['size']} episodes of {p['expert']} (cache: {src})")
            pools[k] = get_pool(
                r.env_id,
                p["expert"],
                p["size"],
                p["seed"],
                p["epsilon"],
                cache=cache,
                progress=progress,
            )
    for ref in _reference_specs(runs):
        if not store.finished(ref["run_id"]):
            pool = pools[stable_hash([ref["env_id"], ref["pool"]])]
            store.append(reference_row(ref, pool))

    done_now = 0
    n_failed = 0
    interrupted = False
    bar = progress_bar(total=len(runs), desc=f"bench {cfg.name}", disable=not progress, unit="run")
    bar.update(len(runs) - len(todo))

    def finish(row: dict[str, Any], blob: bytes | None) -> None:
        nonlocal done_now, n_failed
        row["policy_path"] = store.write_policy(row["run_id"], blob) if blob else None
        store.append(row)
        done_now += 1
        if row["status"] != "ok":
            n_failed += 1
            logger.warning(
                f"run failed: {row['experiment']} {row['env_id']} tau={row['tau']} "
                f"{row['label']} repeat {row['repeat']}: {row['error']}"
            )
        bar.update(1)

    # Long trainings checkpoint into a folder next to the results file (local runs only: a
    # Ray cluster's nodes need not share a file system), removed as each task's rows land.
    ckpt_dir = None if use_ray else checkpoint_folder(store.path)
    groups = resumed_first(group_runs(todo, group), ckpt_dir)
    runner = "ray" if use_ray else ("inline" if workers == 1 else "processes")
    threads = 1 if use_ray else worker_threads(workers)
    try:
        if not todo:
            pass
        elif use_ray:
            _run_ray(cfg, groups, pools, workers, ray_address, finish)
        elif workers == 1:
            import torch

            old = torch.get_num_threads()
            torch.set_num_threads(threads)
            try:
                for specs in groups:
                    pool = pools[stable_hash([specs[0].env_id, specs[0].pool])]
                    results = execute_group(
                        specs, pool=pool, save_policy=cfg.save_policies, checkpoints=ckpt_dir
                    )
                    _land(specs, results, finish, ckpt_dir)
            finally:
                torch.set_num_threads(old)
        else:
            _run_processes(cfg, groups, workers, threads, cache, finish, ckpt_dir)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        bar.close()
        if ckpt_dir is not None and not interrupted and ckpt_dir.is_dir():
            with contextlib.suppress(OSError):  # only when empty: nothing else is removed
                ckpt_dir.rmdir()
        wall = time.time() - t_start
        store.append(
            {
                "type": "sweep",
                "config_hash": cfg.config_hash,
                "config_name": cfg.name,
                "report": cfg.report,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t_start)),
                "wall_s": wall,
                "runner": runner,
                "grouped": group,
                "workers": workers,
                "torch_threads_per_worker": threads,
                "ray_address": ray_address,
                "runs_total": len(runs),
                "only": {k: list(v) for k, v in only.items()},
                "plan": plan,
                "runs_done": done_now,
                "runs_failed": n_failed,
                "interrupted": interrupted,
                "versions": versions(),
                "host": socket.gethostname(),
            }
        )
    return {
        "runs_total": len(runs),
        "runs_skipped": len(runs) - len(todo),
        "runs_done": done_now,
        "runs_failed": n_failed,
        "wall_s": time.time() - t_start,
        "runner": runner,
        "grouped": group,
        "workers": workers,
        "threads": threads,
        "results": str(store.path),
        "notices": notices,
    }


def _run_processes(
    cfg: SweepConfig,
    groups: list[list[RunSpec]],
    workers: int,
    threads: int,
    cache: str | None,
    finish: Callable[[dict[str, Any], bytes | None], None],
    checkpoints: Path | None = None,
) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    ex = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(threads,)
    )
    try:
        futs = {
            ex.submit(
                execute_group,
                specs,
                cache=cache,
                save_policy=cfg.save_policies,
                checkpoints=checkpoints,
            ): specs
            for specs in groups
        }
        while futs:
            done, _ = wait(futs, return_when=FIRST_COMPLETED)
            for f in done:
                specs = futs.pop(f)
                _land(specs, f.result(), finish, checkpoints)
    except BaseException:
        # Ctrl-C (or any error): stop now. Without the terminate, the interpreter's exit
        # would wait for every worker to finish its task (hours for a long one); the
        # finished rows are already in the store and a task's progress is in its checkpoint.
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        raise
    ex.shutdown(wait=True)


def _run_ray(
    cfg: SweepConfig,
    groups: list[list[RunSpec]],
    pools: dict[str, Any],
    workers: int,
    address: str | None,
    finish: Callable[[dict[str, Any], bytes | None], None],
) -> None:
    try:
        import ray
    except ImportError:
        raise CkilError("--ray needs Ray: pip install 'ckil[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1)(_ray_task)
        refs = {k: ray.put(v) for k, v in pools.items()}
        source = source_hash()
        pending = [
            task.remote(
                specs,
                refs[stable_hash([specs[0].env_id, specs[0].pool])],
                cfg.save_policies,
                source,
            )
            for specs in groups
        ]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    if isinstance(e.cause, CkilError):  # its one line, not Ray's traceback
                        raise e.cause from None
                    raise
                for row, blob in out:
                    finish(row, blob)
    except BaseException:
        for ref in locals().get("pending", []):
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
