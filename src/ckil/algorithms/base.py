"""The one learner interface every algorithm implements, its configs, and the registry.

An algorithm is a :class:`Learner` subclass (see docs/adding_an_algorithm.md) with

* ``name``: the registry name (``--algo NAME``);
* ``Config``: a frozen dataclass whose fields are built with :func:`option` (default, help
  text, bounds), usually on the shared bases :class:`TrainConfig` (steps, batch_size, lr,
  seed, log_every) and :class:`MLPConfig` (hidden, activation, normalize_obs). It is
  JSON-serialisable, validated by :func:`validate_config`, and the CLI turns every field
  into a ``--flag``;
* ``presets``: named partial configs (for example ``"paper"``);
* the update contract: ``init_state(data, cfg, runs)`` builds the networks, optimisers and
  precomputed statistics of R runs (R = 1 for :meth:`Learner.fit`), ``update(state, batch,
  step)`` is one gradient step that returns its loss terms, ``stages(state, cfg)`` names the
  training phases (by default one, ``"train"``, of ``cfg.steps`` updates), and
  ``policies(state, cfg)`` reads out each run's policy. The engine
  (:mod:`ckil.algorithms.engine`) owns minibatch sampling, logging, divergence checks,
  progress bars and callbacks.

``__init__`` builds and validates the config (unknown names and bad values raise
:class:`~ckil.errors.ConfigError` at once); :meth:`Learner.fit` never changes it. Fitting
seeds torch locally (no global seeding: the global RNG state is restored afterwards), trains,
stores ``policy_`` and ``log_`` and returns a :class:`FitResult`. :meth:`Learner.fit_many`
trains R runs (R datasets, R seeds) in one batched model where the learner allows it
(``batchable``), with the same per-run results as R separate fits up to float rounding.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
import os
import time
from collections.abc import Hashable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

import numpy as np

from ckil.data.episodes import Dataset
from ckil.data.transitions import Transitions, to_transitions
from ckil.errors import CkilError, ConfigError, DataError

if TYPE_CHECKING:
    from torch import Tensor

    from ckil.algorithms.checkpoint import Checkpoint
    from ckil.algorithms.engine import Batch, Callback, Runs, Stage
    from ckil.policies import MLPPolicy, TabularPolicy

CfgT = TypeVar("CfgT")
C = TypeVar("C", bound="RunConfig")
S = TypeVar("S")

__all__ = [
    "FitResult",
    "Learner",
    "MLPConfig",
    "RunConfig",
    "TrainConfig",
    "TrainingLog",
    "as_transitions",
    "available_algorithms",
    "build_config",
    "config_from_dict",
    "config_to_dict",
    "get_learner_class",
    "make_learner",
    "normalize_options",
    "option",
    "validate_config",
]


# --------------------------------------------------------------------------- configs
def option(
    default: Any,
    help: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    choices: tuple[Any, ...] | None = None,
) -> Any:
    """A config field with its help text and allowed range (checked by validate_config).

    ``low``/``high`` are inclusive bounds; ``low_open=True`` makes ``low`` exclusive (so
    ``low=0, low_open=True`` means "> 0").
    """
    meta = {"help": help, "low": low, "high": high, "low_open": low_open, "choices": choices}
    if isinstance(default, list | dict):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata=meta)


def _check_value(algo: str, f: dataclasses.Field[Any], v: Any) -> Any:
    name = f"{algo}: option '{f.name}'"
    default = f.default
    kind = type(default)
    if kind is bool:
        if not isinstance(v, bool | np.bool_):
            raise ConfigError(f"{name} must be true or false, got {v!r}")
        return bool(v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise ConfigError(f"{name} must be an integer, got {v!r}")
        v = int(v)
    elif kind is float:
        if isinstance(v, bool) or not isinstance(v, int | float | np.number):
            raise ConfigError(f"{name} must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(f"{name} must be finite, got {v!r}")
    elif kind is tuple:
        if not isinstance(v, tuple | list):
            raise ConfigError(f"{name} must be a list, got {v!r}")
        v = tuple(v)
        if isinstance(default, tuple) and default and all(isinstance(x, int) for x in default):
            if not all(
                isinstance(x, int | np.integer) and not isinstance(x, bool) and int(x) > 0
                for x in v
            ):
                raise ConfigError(f"{name} must be a list of positive integers, got {list(v)!r}")
            v = tuple(int(x) for x in v)
    elif kind is str:
        if not isinstance(v, str):
            raise ConfigError(f"{name} must be a string, got {v!r}")
    elif default is None:
        pass  # Optional fields (e.g. a bandwidth that may be None) are checked by the algorithm.
    meta = f.metadata
    if meta.get("choices") is not None and v not in meta["choices"]:
        raise ConfigError(
            f"{name} must be one of {', '.join(map(str, meta['choices']))}; got {v!r}"
        )
    if isinstance(v, int | float) and not isinstance(v, bool):
        lo, hi = meta.get("low"), meta.get("high")
        if lo is not None and (v <= lo if meta.get("low_open") else v < lo):
            raise ConfigError(
                f"{name} must be {'>' if meta.get('low_open') else '>='} {lo}, got {v}"
            )
        if hi is not None and v > hi:
            raise ConfigError(f"{name} must be <= {hi}, got {v}")
    return v


def validate_config(cfg: CfgT, algo: str = "config") -> CfgT:
    """Check every field's type, bounds and choices; return a normalised copy."""
    values = {}
    for f in dataclasses.fields(cfg):  # type: ignore[arg-type]
        values[f.name] = _check_value(algo, f, getattr(cfg, f.name))
    out = dataclasses.replace(cfg, **values)  # type: ignore[type-var]
    check = getattr(out, "check", None)
    if check is not None:
        check()
    return out


def config_to_dict(cfg: object) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    return {
        f.name: (list(v) if isinstance(v := getattr(cfg, f.name), tuple) else v)
        for f in dataclasses.fields(cfg)  # type: ignore[arg-type]
    }


def normalize_options(d: Mapping[str, Any]) -> dict[str, Any]:
    """Options as read from TOML, JSON or the CLI, in config form: lists become tuples."""
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}


def check_known_options(cls: type, names: Iterable[str], algo: str = "config") -> None:
    """Refuse option names that ``cls`` (a config dataclass) does not have, by name."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(names) - known)
    if unknown:
        raise ConfigError(
            f"{algo}: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )


def build_config(
    cls: type[CfgT],
    base: object | Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    algo: str = "config",
) -> CfgT:
    """``cls`` from a base (an instance, a dict or nothing) and overrides: unknown names
    refused, lists turned into tuples, every value validated."""
    if base is None:
        values: dict[str, Any] = {}
    elif isinstance(base, Mapping):
        values = dict(base)
    elif dataclasses.is_dataclass(base) and not isinstance(base, type):
        values = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    else:
        raise ConfigError(f"{algo}: expected a config or a dict of options, got {base!r}")
    values.update(overrides or {})
    check_known_options(cls, values, algo)
    return validate_config(cls(**normalize_options(values)), algo)


def config_from_dict(cls: type[CfgT], d: Mapping[str, Any], algo: str = "config") -> CfgT:
    """Build and validate ``cls`` from a dict, refusing unknown keys by name."""
    return build_config(cls, d, None, algo)


# ----------------------------------------------------------------------- shared bases
@dataclass(frozen=True)
class RunConfig:
    """Fields every learner has: the seed and the logging interval."""

    log_every: int = option(100, "log the loss terms every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


@dataclass(frozen=True)
class TrainConfig(RunConfig):
    """A gradient-trained learner's budget: updates, minibatch size, Adam learning rate."""

    lr: float = option(1e-3, "Adam learning rate", low=0, low_open=True)
    batch_size: int = option(64, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(10_000, "number of gradient updates", low=1)


@dataclass(frozen=True)
class MLPConfig:
    """An MLP over (optionally standardised) observations."""

    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the MLP")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")


# ------------------------------------------------------------------------ training log
@dataclass
class TrainingLog:
    """Loss terms per logging step: ``records[i] = {"step": t, term: value, ...}``."""

    records: list[dict[str, float]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def append(self, step: int, terms: Mapping[str, float]) -> None:
        self.records.append({"step": int(step), **{k: float(v) for k, v in terms.items()}})

    def column(self, name: str) -> np.ndarray:
        return np.array([r[name] for r in self.records if name in r])

    def last(self) -> dict[str, float]:
        return dict(self.records[-1]) if self.records else {}

    def to_dict(self) -> dict[str, Any]:
        return {"records": self.records, "info": self.info}


@dataclass(frozen=True)
class FitResult:
    """What :meth:`Learner.fit` returns: the policy, its training log and the wall time."""

    policy: MLPPolicy | TabularPolicy
    log: TrainingLog
    wall_time_s: float


@contextlib.contextmanager
def torch_seed(seed: int) -> Iterator[None]:
    """Seed torch inside the block only; the global RNG state is restored on exit."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def as_transitions(data: Dataset | Transitions) -> Transitions:
    """Learners accept a :class:`Dataset` (all steps used) or pre-made :class:`Transitions`
    (for example every-k-th subsampled ones)."""
    if isinstance(data, Transitions):
        return data
    if isinstance(data, Dataset):
        return to_transitions(data)
    raise DataError(f"expected a ckil Dataset or Transitions, got {type(data).__name__}")


def obs_stats(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std per dimension; a zero-variance dimension gets std 1 (it is then only
    centred, and carries no information either way)."""
    mean = states.mean(axis=0)
    std = states.std(axis=0)
    return mean, np.where(std > 1e-8, std, 1.0)


# --------------------------------------------------------------------------- learners
class Learner(Generic[C, S]):
    """Base of every algorithm (see the module docstring and docs/adding_an_algorithm.md).

    Type parameters: ``C`` the config dataclass, ``S`` the training state.
    """

    name: ClassVar[str] = ""
    Config: ClassVar[type[Any]] = RunConfig
    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    #: whether :meth:`fit_many` may train several runs in one batched model
    batchable: ClassVar[bool] = False
    #: whether :meth:`update` honours a ragged batch's ``"mask"``
    #: (:meth:`~ckil.algorithms.engine.RunData.sample`), so that runs with less data than
    #: the minibatch batch with the others instead of training alone
    ragged: ClassVar[bool] = False
    #: how divergence errors name the bounded terms of :meth:`limits`
    labels: ClassVar[Mapping[str, str]] = {}
    #: whether a fit can save checkpoints and resume from them
    #: (:mod:`ckil.algorithms.checkpoint`); if not, why not
    checkpointable: ClassVar[bool] = True
    not_checkpointable_reason: ClassVar[str] = ""

    def __init__(self, config: C | Mapping[str, Any] | None = None, **overrides: Any) -> None:
        self.config: C = build_config(self.Config, config, overrides, self.name)

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> Learner[C, S]:
        if preset not in cls.presets:
            known = ", ".join(sorted(cls.presets)) or "none"
            raise ConfigError(f"{cls.name}: unknown preset {preset!r}; known: {known}")
        return cls({**cls.presets[preset], **overrides})

    # ------------------------------------------------------------ the contract
    def init_state(self, data: Sequence[Transitions], cfg: C, runs: Runs) -> S:
        """Networks, optimisers and precomputed statistics of ``len(runs)`` runs, run r on
        ``data[r]`` (initialised from ``runs``' per-run generators)."""
        raise CkilError(f"{type(self).__name__} does not implement init_state")

    def update(self, state: S, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One gradient step of every run on ``batch`` (tensors ``(R, B, ...)``); returns
        the loss terms as ``(R,)`` tensors."""
        raise CkilError(f"{type(self).__name__} does not implement update")

    def stages(self, state: S, cfg: C) -> Iterator[Stage[S]]:
        """The training phases, in order. Default: one stage ``"train"`` of ``cfg.steps``
        updates on minibatches of ``cfg.batch_size`` rows of ``state.data``."""
        from ckil.algorithms.engine import Stage

        yield Stage(
            "train",
            int(getattr(cfg, "steps")),  # noqa: B009 (a TrainConfig field)
            self.update,
            getattr(state, "data"),  # noqa: B009
            int(getattr(cfg, "batch_size")),  # noqa: B009
            self.limits(cfg),
            self.labels,
            self.ragged,
        )

    def limits(self, cfg: C) -> dict[str, float]:
        """Largest ``|value|`` per loss term before training stops as diverged."""
        return {}

    def policies(self, state: S, cfg: C) -> Sequence[MLPPolicy | TabularPolicy]:
        """Each run's trained policy."""
        raise CkilError(f"{type(self).__name__} does not implement policies")

    def group_key(self, data: Transitions, cfg: C) -> Hashable:
        """Runs with equal keys may share a batched model (:meth:`fit_many`). The default,
        the effective minibatch size, suits learners that sample ``cfg.batch_size`` rows of
        the transitions; a ``ragged`` learner batches every run (key ``None``)."""
        if self.ragged:
            return None
        return min(int(getattr(cfg, "batch_size", len(data))), len(data))

    # ----------------------------------------------------------------- fitting
    def fit(
        self,
        data: Dataset | Transitions,
        *,
        progress: bool = False,
        callbacks: Sequence[Callback] = (),
        checkpoint: str | os.PathLike[str] | None = None,
        checkpoint_every: int = 1000,
    ) -> FitResult:
        """Validate the config and data, train, and return a :class:`FitResult`.

        ``checkpoint``: a file the training saves itself to every ``checkpoint_every``
        updates and when it ends; if the file exists, the fit resumes from it (and gives the
        result of an uninterrupted fit). A checkpoint of other data, config or seed is
        refused (:mod:`ckil.algorithms.checkpoint`)."""
        cfg = validate_config(self.config, self.name)
        trans = self._checked(data)
        ckpt = self._checkpoint(checkpoint, checkpoint_every, cfg, [trans], [cfg.seed])
        result = self._train([trans], [cfg.seed], cfg, progress, callbacks, ckpt)[0]
        self.policy_, self.log_ = result.policy, result.log
        return result

    def fit_many(
        self,
        datasets: Sequence[Dataset | Transitions],
        seeds: Sequence[int] | None = None,
        *,
        progress: bool = False,
        callbacks: Sequence[Callback] = (),
        checkpoint: str | os.PathLike[str] | None = None,
        checkpoint_every: int = 1000,
    ) -> list[FitResult]:
        """Fit run r on ``datasets[r]`` with seed ``seeds[r]`` (default ``config.seed + r``).

        A ``batchable`` learner trains runs that agree on :meth:`group_key` in one batched
        model; each result equals ``fit`` with that seed up to float rounding, and its
        ``wall_time_s`` is the group's wall time divided by the group size. Other learners
        fit the runs one after another. ``checkpoint`` as in :meth:`fit`, for the whole
        call: with more than one batched model (or unbatched runs), model g (run r) uses
        the file with ``.g<g>`` (``.r<r>``) before its suffix.
        """
        cfg = validate_config(self.config, self.name)
        data = [self._checked(d) for d in datasets]
        seeds = list(seeds) if seeds is not None else [cfg.seed + r for r in range(len(data))]
        if len(seeds) != len(data):
            raise ConfigError(f"{self.name}: {len(data)} datasets but {len(seeds)} seeds")
        for s in seeds:
            build_config(self.Config, cfg, {"seed": s}, self.name)
        out: list[FitResult | None] = [None] * len(data)
        if not self.batchable:
            for r, (d, s) in enumerate(zip(data, seeds, strict=True)):
                one = build_config(self.Config, cfg, {"seed": s}, self.name)
                out[r] = type(self)(one).fit(
                    d,
                    progress=progress,
                    callbacks=callbacks,
                    checkpoint=_part(checkpoint, f"r{r}", len(data)),
                    checkpoint_every=checkpoint_every,
                )
            return [r for r in out if r is not None]
        groups: dict[Hashable, list[int]] = {}
        for r, d in enumerate(data):
            groups.setdefault(self.group_key(d, cfg), []).append(r)
        for g, members in enumerate(groups.values()):
            part_data, part_seeds = [data[r] for r in members], [seeds[r] for r in members]
            ckpt = self._checkpoint(
                _part(checkpoint, f"g{g}", len(groups)),
                checkpoint_every,
                cfg,
                part_data,
                part_seeds,
            )
            results = self._train(part_data, part_seeds, cfg, progress, callbacks, ckpt)
            for r, res in zip(members, results, strict=True):
                out[r] = res
        return [r for r in out if r is not None]

    def _checked(self, data: Dataset | Transitions) -> Transitions:
        trans = as_transitions(data)
        if len(trans) == 0:
            raise DataError(f"{self.name}: the data holds no transitions")
        return trans

    def _checkpoint(
        self,
        path: str | os.PathLike[str] | None,
        every: int,
        cfg: C,
        data: Sequence[Transitions],
        seeds: Sequence[int],
    ) -> Checkpoint | None:
        """The checkpoint of a training of ``data`` with ``seeds`` (``None``: none)."""
        if path is None:
            return None
        from ckil.algorithms.checkpoint import Checkpoint, fingerprint
        from ckil.errors import CheckpointError

        if not self.checkpointable:
            raise CheckpointError(
                f"{self.name}: training cannot be checkpointed ({self.not_checkpointable_reason})"
            )
        key = fingerprint(self.name, config_to_dict(cfg), seeds, data)
        return Checkpoint(path, every, key, self.name)

    def _train(
        self,
        data: Sequence[Transitions],
        seeds: Sequence[int],
        cfg: C,
        progress: bool,
        callbacks: Sequence[Callback],
        checkpoint: Checkpoint | None = None,
    ) -> list[FitResult]:
        """Train the runs together: state, stages, policies (the engine's loop); resumed
        from ``checkpoint`` when its file exists."""
        from ckil.algorithms.engine import Runs, run_stages

        runs = Runs(tuple(int(s) for s in seeds))
        t0 = time.perf_counter()
        saved = checkpoint.load() if checkpoint is not None else None
        prior = saved.elapsed_s if saved is not None else 0.0
        with torch_seed(runs.seeds[0]):
            if saved is not None:
                saved.restore_logs(runs)  # init_state may reuse what they record
            state = self.init_state(data, cfg, runs)
            if saved is not None:
                saved.restore_state(state, runs)
            run_stages(
                self.name,
                self.stages(state, cfg),
                state,
                runs,
                log_every=cfg.log_every,
                progress=progress,
                callbacks=callbacks,
                checkpoint=checkpoint,
                start=saved.position if saved is not None else None,
                clock=lambda: prior + time.perf_counter() - t0,
            )
            policies = self.policies(state, cfg)
        wall = (prior + time.perf_counter() - t0) / len(runs)
        out = []
        for policy, log, seed in zip(policies, runs.logs, runs.seeds, strict=True):
            policy.algo = self.name
            policy.config = config_to_dict(build_config(self.Config, cfg, {"seed": seed}))
            if len(runs) > 1:
                log.info["batched_runs"] = len(runs)
            out.append(FitResult(policy, log, wall))
        return out


def _part(path: str | os.PathLike[str] | None, tag: str, parts: int) -> Path | None:
    """The checkpoint file of one part of a :meth:`Learner.fit_many` call."""
    if path is None:
        return None
    p = Path(path)
    return p if parts == 1 else p.with_name(f"{p.stem}.{tag}{p.suffix}")


# --------------------------------------------------------------------------- registry
# Names map to "module:Class"; modules are imported only when an algorithm is used.
_REGISTRY: dict[str, str] = {
    "bc": "ckil.algorithms.bc:BC",
    "ckil": "ckil.algorithms.ckil:CKIL",
    "ckil_tabular": "ckil.algorithms.ckil_tabular:CKILTabular",
    "bc_tabular": "ckil.algorithms.ckil_tabular:BCTabular",
    "valuedice": "ckil.algorithms.valuedice:ValueDICE",
    "avril": "ckil.algorithms.avril:AVRIL",
    "dsfn": "ckil.algorithms.dsfn:DSFN",
    "edm": "ckil.algorithms.edm:EDM",
    "iq_learn": "ckil.algorithms.iq_learn:IQLearn",
    "rcal": "ckil.algorithms.rcal:RCAL",
}


def register(name: str, target: str) -> None:
    """Register ``target`` (``"package.module:Class"``) under ``name``."""
    _REGISTRY[name] = target


def available_algorithms() -> list[str]:
    return sorted(_REGISTRY)


def get_learner_class(name: str) -> type[Learner[Any, Any]]:
    key = name.lower().replace("-", "_")
    if key not in _REGISTRY:
        raise CkilError(
            f"unknown algorithm {name!r}; available: {', '.join(available_algorithms())}"
        )
    mod, cls = _REGISTRY[key].split(":")
    return getattr(importlib.import_module(mod), cls)  # type: ignore[no-any-return]


def make_learner(name: str, preset: str | None = None, **overrides: Any) -> Learner[Any, Any]:
    """Build a learner by registry name, optionally from a preset, with overrides; the config
    is validated now so that mistakes surface before any training."""
    cls = get_learner_class(name)
    check_known_options(cls.Config, overrides, cls.name)
    return cls.from_preset(preset, **overrides) if preset else cls(**overrides)
