"""The one learner interface every algorithm implements, its configs, and the registry.

An algorithm is a :class:`Learner` subclass with

* ``name``: the registry name (``--algo NAME``);
* ``Config``: a frozen dataclass whose fields are built with :func:`option` (default, help
  text, bounds). It is JSON-serialisable, validated by :func:`validate_config`, and the CLI
  turns every field into a ``--flag``;
* ``presets``: named partial configs (for example ``"paper"``);
* ``_fit(transitions, rng, progress) -> (policy, TrainingLog)``: the algorithm itself.

Following scikit-learn, ``__init__`` only stores the config; :meth:`Learner.fit` validates it,
seeds torch locally (no global seeding: the global RNG state is restored afterwards),
trains, stores ``policy_`` and ``log_`` and returns a :class:`FitResult`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ckil.data.episodes import Dataset
from ckil.data.transitions import Transitions, to_transitions
from ckil.errors import CkilError, ConfigError, DataError, DivergenceError

__all__ = [
    "FitResult",
    "Learner",
    "TrainingLog",
    "as_transitions",
    "available_algorithms",
    "check_bounded",
    "config_from_dict",
    "config_to_dict",
    "get_learner_class",
    "make_learner",
    "option",
    "train_loop",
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


def validate_config(cfg: Any, algo: str = "config") -> Any:
    """Check every field's type, bounds and choices; return a normalised copy."""
    values = {}
    for f in dataclasses.fields(cfg):
        values[f.name] = _check_value(algo, f, getattr(cfg, f.name))
    out = dataclasses.replace(cfg, **values)
    check = getattr(out, "check", None)
    if check is not None:
        check()
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(cls: type, d: Mapping[str, Any], algo: str = "config") -> Any:
    """Build and validate ``cls`` from a dict, refusing unknown keys by name."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(
            f"{algo}: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
        )
    vals = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    return validate_config(cls(**vals), algo)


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

    policy: Any
    log: TrainingLog
    wall_time_s: float


def check_finite(algo: str, step: int, terms: Mapping[str, float]) -> None:
    """Raise :class:`DivergenceError` naming the first non-finite term."""
    for k, v in terms.items():
        if not math.isfinite(float(v)):
            raise DivergenceError(
                f"{algo}: training diverged at update {step}: term '{k}' became {float(v)}"
            )


def check_bounded(algo: str, step: int, term: str, value: float, limit: float) -> None:
    """Raise :class:`DivergenceError` when ``|value|`` exceeds ``limit``.

    For terms that can run away while staying finite (a critic's Q-values, an energy), so
    that a diverging run stops with the term's name instead of ending as a useless policy.
    """
    if not math.isfinite(float(value)) or abs(float(value)) > limit:
        raise DivergenceError(
            f"{algo}: training diverged at update {step}: term '{term}' reached "
            f"{float(value):.4g} (limit {limit:g}); lower the learning rate or check the data"
        )


def train_loop(
    algo: str,
    n_steps: int,
    step_fn: Callable[[int], Mapping[str, float]],
    *,
    log_every: int = 100,
    progress: bool = False,
    log: TrainingLog | None = None,
    desc: str | None = None,
) -> TrainingLog:
    """Run ``step_fn(t)`` for ``t < n_steps``; check every returned term is finite; log every
    ``log_every`` steps and the last one; show a progress bar with the latest terms."""
    from ckil.progress import progress_bar

    log = log if log is not None else TrainingLog()
    bar = progress_bar(
        total=n_steps, desc=desc or f"train {algo}", disable=not progress, unit="upd"
    )
    try:
        for t in range(n_steps):
            terms = step_fn(t)
            check_finite(algo, t, terms)
            if t % log_every == 0 or t == n_steps - 1:
                log.append(t, terms)
                bar.set_postfix(
                    {k: f"{float(v):.4g}" for k, v in list(terms.items())[:3]}, refresh=False
                )
            bar.update(1)
    finally:
        bar.close()
    return log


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


def mlp_policy_for(data: Transitions, cfg: Any, **kwargs: Any) -> Any:
    """The MLP policy a config describes (``hidden``, ``activation``, ``normalize_obs``) for
    ``data``'s spaces, standardising inputs with the data's states when asked."""
    from ckil.policies import MLPPolicy

    mean, std = obs_stats(data.states) if cfg.normalize_obs else (None, None)
    return MLPPolicy(data.obs_dim, data.n_actions, cfg.hidden, cfg.activation, mean, std, **kwargs)


def batch_indices(rng: np.random.Generator, n: int, batch_size: int) -> np.ndarray:
    """``min(batch_size, n)`` indices drawn uniformly with replacement."""
    return rng.integers(0, n, size=min(int(batch_size), n))


# --------------------------------------------------------------------------- learners
class Learner:
    """Base of every algorithm (see the module docstring)."""

    name: ClassVar[str] = ""
    Config: ClassVar[type] = object
    presets: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, config: Any = None, **overrides: Any) -> None:
        if config is None:
            config = self.Config()
        elif isinstance(config, Mapping):
            config = self.Config(
                **{k: (tuple(v) if isinstance(v, list) else v) for k, v in config.items()}
            )
        if overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = config

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> Learner:
        if preset not in cls.presets:
            known = ", ".join(sorted(cls.presets)) or "none"
            raise ConfigError(f"{cls.name}: unknown preset {preset!r}; known: {known}")
        return cls(cls.Config(**{**cls.presets[preset], **overrides}))

    def fit(self, data: Dataset | Transitions, *, progress: bool = False) -> FitResult:
        """Validate the config and data, train, and return a :class:`FitResult`."""
        self.config = validate_config(self.config, self.name)
        trans = as_transitions(data)
        if len(trans) == 0:
            raise DataError(f"{self.name}: the data holds no transitions")
        seed = int(getattr(self.config, "seed", 0))
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        with torch_seed(seed):
            policy, log = self._fit(trans, rng, progress)
        wall = time.perf_counter() - t0
        policy.algo = self.name
        policy.config = config_to_dict(self.config)
        self.policy_, self.log_ = policy, log
        return FitResult(policy, log, wall)

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        raise CkilError(f"{type(self).__name__} does not implement _fit")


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


def get_learner_class(name: str) -> type[Learner]:
    key = name.lower().replace("-", "_")
    if key not in _REGISTRY:
        raise CkilError(
            f"unknown algorithm {name!r}; available: {', '.join(available_algorithms())}"
        )
    mod, cls = _REGISTRY[key].split(":")
    return getattr(importlib.import_module(mod), cls)  # type: ignore[no-any-return]


def make_learner(name: str, preset: str | None = None, **overrides: Any) -> Learner:
    """Build a learner by registry name, optionally from a preset, with overrides; the config
    is validated now so that mistakes surface before any training."""
    cls = get_learner_class(name)
    names = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(
            f"{cls.name}: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
        )
    learner = cls.from_preset(preset, **overrides) if preset else cls(**overrides)
    learner.config = validate_config(learner.config, cls.name)
    return learner
