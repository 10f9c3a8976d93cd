"""Sweep configs: TOML files (``tomllib``), validated, expanded into individual runs.

Format (``docs/benchmark.md`` has the full reference)::

    name = "quick"              # required
    seed = 0                    # base seed of every derived seed
    repeats = 10
    taus = [1, 3, 7, 10, 15]
    eval_episodes = 300
    eval_seed = 10000           # evaluation episode i resets with eval_seed + i
    variant = "normal"          # a registered environment variant (ckil.envs.VARIANTS)
    algorithms = ["bc", {algo = "ckil", preset = "paper", label = "ckil[paper]"}]

    [pool]                      # the expert pool each repeat draws its tau episodes from
    expert = "heuristic"        # "zoo" needs ckil.experts.pools; heuristic | sb3:PATH | policy:PATH
    size = 1000
    seed = 0
    epsilon = 0.0

    [subsample]                 # every stride-th transition; stride = 1 keeps all
    stride = 1
    offset = 0                  # an int in [0, stride) or "random" (seeded per run)

    [[experiments]]             # one table per experiment; each may override any key above
    name = "figure1"
    envs = ["CartPole-v1", "Acrobot-v1", "LunarLander-v3"]

Algorithm entries are a registry name, ``"*"`` (every registered algorithm not named
elsewhere in the list and not in the experiment's ``exclude``), or a table with ``algo``,
``preset``, ``label``, ``overrides`` (a table of options), ``env_tau_overrides`` (options
per environment id and tau, e.g. the paper's bandwidth table) and ``optional`` (skip with a
printed notice when the algorithm is not registered). An experiment may instead hold an
``ablation`` table (``algo``, ``preset``, ``param``, ``values``) that makes one entry per value.

Seeds (choices made here; the paper does not say)
-------------------------------------------------
* The data seed of a run is a stable hash of (base seed, pool spec, environment, tau,
  repeat) -- the data-relevant part of the config. It does not involve the algorithm, the
  experiment or the evaluation settings, so every algorithm of a repeat, and every experiment
  on the same environment and pool (Figure 1 and Table 2 share LunarLander), trains on the
  same episodes and the same subsampling offsets.
* The training seed (passed as the learner's ``seed`` option when it has one) is a stable
  hash of (base seed, environment, tau, repeat): a different initialisation per repeat, the
  same for every algorithm of the repeat.
* Every run is evaluated on the same episodes ``eval_seed .. eval_seed + n - 1``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ckil.envs import VARIANTS, check_variant, resolve_env_id
from ckil.errors import CkilError, ConfigError

__all__ = [
    "PLAN_FIELDS",
    "AlgoEntry",
    "Experiment",
    "PoolSpec",
    "RunSpec",
    "SweepConfig",
    "derive_seed",
    "expand_runs",
    "load_config",
    "load_profile",
    "parse_config",
    "plan_cells",
    "profile_names",
    "stable_hash",
]

DEFAULT_TAUS = (1, 3, 7, 10, 15)
_SHARED_KEYS = (
    "repeats",
    "taus",
    "eval_episodes",
    "eval_seed",
    "eval_n_envs",
    "variant",
    "metrics",
    "pool",
    "subsample",
    "algorithms",
)
_TOP_KEYS = (
    "name",
    "description",
    "seed",
    "save_policies",
    "override_tables",
    "report",
    "experiments",
    *_SHARED_KEYS,
)
_EXP_KEYS = ("name", "envs", "exclude", "ablation", *_SHARED_KEYS)
_POOL_KEYS = ("expert", "size", "seed", "epsilon")
_SUB_KEYS = ("stride", "offset")
_REPORT_KEYS = ("template", "sections")
_ALGO_KEYS = ("algo", "preset", "label", "overrides", "env_tau_overrides", "optional")
_ABL_KEYS = (
    "algo",
    "preset",
    "label",
    "param",
    "values",
    "overrides",
    "env_tau_overrides",
    "optional",
)


# ------------------------------------------------------------------------------ hashes
def stable_hash(obj: Any) -> str:
    """SHA-256 hex digest of the canonical JSON of ``obj`` (sorted keys): identical on every
    machine and Python version, unlike ``hash()``."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def derive_seed(*parts: Any) -> int:
    """A seed in ``[0, 2**31)`` from a stable hash of ``parts``."""
    return int(stable_hash(list(parts))[:16], 16) % (2**31)


# ----------------------------------------------------------------------------- types
@dataclass(frozen=True)
class PoolSpec:
    """The expert pool: ``size`` episodes of ``expert`` on the environment, collection seed
    ``seed`` (episode i resets with seed + i), actions perturbed with probability ``epsilon``."""

    expert: str = "heuristic"
    size: int = 1000
    seed: int = 0
    epsilon: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AlgoEntry:
    """One line of an experiment: an algorithm, its preset and option overrides."""

    algo: str
    label: str
    preset: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    env_tau_overrides: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    optional: bool = False
    ablation: dict[str, Any] | None = None  # {"param": name, "value": v} for ablation entries

    def overrides_for(self, env_id: str, tau: int) -> dict[str, Any]:
        from ckil.algorithms.base import normalize_options

        out = dict(self.overrides)
        per_env = self.env_tau_overrides.get(env_id, {})
        out.update(per_env.get("*", {}))  # every tau of this environment
        out.update(per_env.get(str(tau), {}))
        if self.ablation is not None:  # the ablated value wins over any table
            out[self.ablation["param"]] = self.ablation["value"]
        return normalize_options(out)


@dataclass(frozen=True)
class Experiment:
    name: str
    envs: tuple[str, ...]
    repeats: int
    taus: tuple[int, ...]
    eval_episodes: int
    eval_seed: int
    eval_n_envs: int
    variant: str
    pool: PoolSpec
    stride: int
    offset: int | str
    algorithms: tuple[Any, ...]  # raw entries; resolved against the registry by expand_runs
    exclude: tuple[str, ...] = ()
    ablation: dict[str, Any] | None = None
    metrics: tuple[str, ...] = ()  # registered metrics (ckil.bench.metrics) each run records


@dataclass(frozen=True)
class SweepConfig:
    name: str
    seed: int
    experiments: tuple[Experiment, ...]
    description: str = ""
    save_policies: bool = True
    report: dict[str, Any] = field(default_factory=dict)  # the [report] table
    raw: dict[str, Any] = field(default_factory=dict, compare=False)
    source: str = ""

    @property
    def config_hash(self) -> str:
        return stable_hash(self.raw)[:16]


@dataclass(frozen=True)
class RunSpec:
    """Everything one (experiment, environment, tau, algorithm, repeat) run needs; plain data
    so that it pickles to a worker process or a Ray task."""

    run_id: str
    config_hash: str
    config_name: str
    experiment: str
    env_id: str
    variant: str
    tau: int
    repeat: int
    algo: str
    label: str
    preset: str | None
    overrides: dict[str, Any]
    ablation: dict[str, Any] | None
    pool: dict[str, Any]
    stride: int
    offset: int | str
    data_seed: int
    train_seed: int
    eval_seed: int
    eval_episodes: int
    eval_n_envs: int
    metrics: tuple[str, ...] = ()  # not part of run_id: metrics do not change what is trained

    @property
    def key(self) -> tuple[Any, ...]:
        return (self.experiment, self.env_id, self.variant, self.tau, self.label, self.repeat)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------- parsing
def _err(src: str, where: str, msg: str) -> ConfigError:
    return ConfigError(f"{src}: {where} {msg}" if where else f"{src}: {msg}")


def _check_keys(src: str, where: str, d: Mapping[str, Any], known: tuple[str, ...]) -> None:
    unknown = sorted(set(d) - set(known))
    if unknown:
        label = f"in {where}" if where else "at the top level"
        raise _err(
            src, "", f"unknown key '{unknown[0]}' {label}; known: {', '.join(sorted(known))}"
        )


def _int(src: str, where: str, v: Any, low: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(src, where, f"must be an integer, got {v!r}")
    if v < low:
        raise _err(src, where, f"must be >= {low}, got {v}")
    return v


def _str(src: str, where: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise _err(src, where, f"must be a non-empty string, got {v!r}")
    return v


def _table(src: str, where: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _err(src, where, f"must be a table, got {v!r}")
    return v


def _pool(src: str, where: str, base: PoolSpec, d: Any) -> PoolSpec:
    d = _table(src, where, d)
    _check_keys(src, where, d, _POOL_KEYS)
    expert = _str(src, f"{where}.expert", d.get("expert", base.expert))
    size = _int(src, f"{where}.size", d.get("size", base.size), 1)
    seed = _int(src, f"{where}.seed", d.get("seed", base.seed), 0)
    eps = d.get("epsilon", base.epsilon)
    if isinstance(eps, bool) or not isinstance(eps, int | float) or not 0 <= eps <= 1:
        raise _err(src, f"{where}.epsilon", f"must be a number in [0, 1], got {eps!r}")
    return PoolSpec(expert, size, seed, float(eps))


def _subsample(src: str, where: str, base: tuple[int, int | str], d: Any) -> tuple[int, int | str]:
    if d == "full":
        return 1, 0
    d = _table(src, where, d)
    _check_keys(src, where, d, _SUB_KEYS)
    stride = _int(src, f"{where}.stride", d.get("stride", base[0]), 1)
    offset = d.get("offset", base[1] if "stride" not in d else 0)
    if offset != "random":
        offset = _int(src, f"{where}.offset", offset, 0)
        if offset >= stride:
            raise _err(src, f"{where}.offset", f"must be < stride ({stride}), got {offset}")
    return stride, offset


def builtin_override_tables() -> dict[str, Any]:
    """Override tables every config may name without defining them:

    * ``paper_table1_h1``: the CKIL paper's Table 1 bandwidth ``h1`` per environment and
      tau (:data:`ckil.density.bandwidth.PAPER_H1`), for entries of CKIL's ``paper`` preset
      (``bandwidth = "paper"`` takes h1 from the options; the algorithm knows no
      environment ids).
    """
    from ckil.density.bandwidth import PAPER_H1

    return {
        "paper_table1_h1": {
            env: {str(tau): {"h1": h1} for tau, h1 in row.items()} for env, row in PAPER_H1.items()
        }
    }


def _env_tau(
    src: str, where: str, e: Mapping[str, Any], tables: Mapping[str, Any]
) -> dict[str, Any]:
    """An entry's ``env_tau_overrides``: an inline table ``{env: {tau: {option: value}}}`` or
    the name of one in the top-level ``[override_tables]``."""
    ett = e.get("env_tau_overrides", {})
    if isinstance(ett, str):
        if ett not in tables:
            known = ", ".join(sorted(tables)) or "none"
            raise _err(
                src, where, f"names override table {ett!r}, which does not exist; known: {known}"
            )
        where, ett = f"override_tables.{ett}", tables[ett]
    ett = _table(src, where, ett)
    out: dict[str, Any] = {}
    for env_key, per_tau in ett.items():
        env_id = _resolve_env(src, f"{where} key", env_key)
        out[env_id] = {}
        for tau_key, opts in _table(src, f"{where}.{env_key}", per_tau).items():
            if not ((tau_key.isascii() and tau_key.isdigit()) or tau_key == "*"):
                raise _err(src, f"{where}.{env_key}", f"keys must be taus or '*', got {tau_key!r}")
            key = tau_key if tau_key == "*" else str(int(tau_key))
            out[env_id][key] = _table(src, f"{where}.{env_key}.{tau_key}", opts)
    return out


def _algo_list(src: str, where: str, v: Any, tables: Mapping[str, Any]) -> tuple[Any, ...]:
    if not isinstance(v, list) or not v:
        raise _err(src, where, f"must be a non-empty list of algorithm entries, got {v!r}")
    out: list[Any] = []
    for i, e in enumerate(v):
        w = f"{where}[{i}]"
        if isinstance(e, str):
            out.append(_str(src, w, e))
            continue
        e = _table(src, w, e)
        _check_keys(src, w, e, _ALGO_KEYS)
        if "algo" not in e:
            raise _err(src, w, "needs an 'algo' key naming the algorithm")
        _str(src, f"{w}.algo", e["algo"])
        for k in ("preset", "label"):
            if k in e:
                _str(src, f"{w}.{k}", e[k])
        _table(src, f"{w}.overrides", e.get("overrides", {}))
        e["env_tau_overrides"] = _env_tau(src, f"{w}.env_tau_overrides", e, tables)
        if not isinstance(e.get("optional", False), bool):
            raise _err(src, f"{w}.optional", f"must be true or false, got {e['optional']!r}")
        out.append(dict(e))
    return tuple(out)


def _metrics(src: str, where: str, v: Any) -> tuple[str, ...]:
    from ckil.bench.metrics import check_metrics

    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise _err(src, where, f"must be a list of metric names, got {v!r}")
    try:
        check_metrics(tuple(v))
    except CkilError as err:
        raise _err(src, where, str(err)) from None
    return tuple(v)


def _report(src: str, v: Any) -> dict[str, Any]:
    """The ``[report]`` table: a ``template`` name or a list of ``sections`` (the registered
    report sections of :mod:`ckil.bench.report`)."""
    from ckil.bench.report import check_report_spec

    d = _table(src, "report", v)
    _check_keys(src, "report", d, _REPORT_KEYS)
    try:
        check_report_spec(d)
    except CkilError as err:
        raise _err(src, "report", str(err)) from None
    return dict(d)


def _resolve_env(src: str, where: str, v: Any) -> str:
    try:
        return resolve_env_id(_str(src, where, v))
    except CkilError as err:
        raise _err(src, where, str(err)) from None


def parse_config(raw: Mapping[str, Any], source: str = "config") -> SweepConfig:
    """Validate a parsed TOML document; every error is one line naming the key."""
    src = source
    raw = dict(raw)
    _check_keys(src, "", raw, _TOP_KEYS)
    if "name" not in raw:
        raise _err(src, "", "missing key 'name'")
    name = _str(src, "name", raw["name"])
    seed = _int(src, "seed", raw.get("seed", 0), 0)
    save_policies = raw.get("save_policies", True)
    if not isinstance(save_policies, bool):
        raise _err(src, "save_policies", f"must be true or false, got {save_policies!r}")
    tables = {
        **builtin_override_tables(),
        **_table(src, "override_tables", raw.get("override_tables", {})),
    }
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise _err(src, "description", f"must be a string, got {description!r}")

    def shared(d: Mapping[str, Any], where: str, base: dict[str, Any]) -> dict[str, Any]:
        p = f"{where}." if where else ""
        out = dict(base)
        if "repeats" in d:
            out["repeats"] = _int(src, p + "repeats", d["repeats"], 1)
        if "taus" in d:
            taus = d["taus"]
            if (
                not isinstance(taus, list)
                or not taus
                or any(isinstance(t, bool) or not isinstance(t, int) or t < 1 for t in taus)
            ):
                raise _err(
                    src, p + "taus", f"must be a non-empty list of positive integers, got {taus!r}"
                )
            if len(set(taus)) != len(taus):
                raise _err(src, p + "taus", f"has duplicates: {taus!r}")
            out["taus"] = tuple(taus)
        if "eval_episodes" in d:
            out["eval_episodes"] = _int(src, p + "eval_episodes", d["eval_episodes"], 1)
        if "eval_seed" in d:
            out["eval_seed"] = _int(src, p + "eval_seed", d["eval_seed"], 0)
        if "eval_n_envs" in d:
            out["eval_n_envs"] = _int(src, p + "eval_n_envs", d["eval_n_envs"], 1)
        if "metrics" in d:
            out["metrics"] = _metrics(src, p + "metrics", d["metrics"])
        if "variant" in d:
            v = _str(src, p + "variant", d["variant"])
            if v not in VARIANTS:
                raise _err(src, p + "variant", f"must be one of {', '.join(VARIANTS)}, got {v!r}")
            out["variant"] = v
        if "pool" in d:
            out["pool"] = _pool(src, p + "pool", base["pool"], d["pool"])
        if "subsample" in d:
            out["subsample"] = _subsample(src, p + "subsample", base["subsample"], d["subsample"])
        if "algorithms" in d:
            out["algorithms"] = _algo_list(src, p + "algorithms", d["algorithms"], tables)
        return out

    defaults: dict[str, Any] = {
        "repeats": 10,
        "taus": DEFAULT_TAUS,
        "eval_episodes": 300,
        "eval_seed": 10_000,
        "eval_n_envs": 16,
        "variant": "normal",
        "metrics": (),
        "pool": PoolSpec(),
        "subsample": (1, 0),
        "algorithms": None,
    }
    top = shared(raw, "", defaults)
    exps_raw = raw.get("experiments")
    if not isinstance(exps_raw, list) or not exps_raw:
        raise _err(src, "experiments", "must be a non-empty list of [[experiments]] tables")
    experiments: list[Experiment] = []
    seen: set[str] = set()
    for i, e in enumerate(exps_raw):
        w = f"experiments[{i}]"
        e = _table(src, w, e)
        _check_keys(src, w, e, _EXP_KEYS)
        if "name" not in e:
            raise _err(src, w, "needs a 'name'")
        ename = _str(src, f"{w}.name", e["name"])
        if ename in seen:
            raise _err(src, f"{w}.name", f"duplicates the experiment name {ename!r}")
        seen.add(ename)
        w = f"experiments[{i}] ({ename})"
        if "envs" not in e:
            raise _err(src, w, "needs 'envs', a list of environment ids")
        envs_raw = e["envs"]
        if not isinstance(envs_raw, list) or not envs_raw:
            raise _err(
                src, f"{w}.envs", f"must be a non-empty list of environment ids, got {envs_raw!r}"
            )
        envs = tuple(_resolve_env(src, f"{w}.envs[{k}]", x) for k, x in enumerate(envs_raw))
        s = shared(e, w, top)
        for env_id in envs:
            try:
                check_variant(s["variant"], env_id)
            except CkilError as err:
                raise _err(src, f"{w}.variant", str(err)) from None
        exclude = e.get("exclude", [])
        if not isinstance(exclude, list) or not all(isinstance(x, str) for x in exclude):
            raise _err(src, f"{w}.exclude", f"must be a list of algorithm names, got {exclude!r}")
        ablation = None
        if "ablation" in e:
            ablation = _table(src, f"{w}.ablation", e["ablation"])
            _check_keys(src, f"{w}.ablation", ablation, _ABL_KEYS)
            for k in ("algo", "param"):
                if k not in ablation:
                    raise _err(src, f"{w}.ablation", f"needs '{k}'")
                _str(src, f"{w}.ablation.{k}", ablation[k])
            vals = ablation.get("values")
            if not isinstance(vals, list) or not vals:
                raise _err(src, f"{w}.ablation.values", f"must be a non-empty list, got {vals!r}")
            _table(src, f"{w}.ablation.overrides", ablation.get("overrides", {}))
            ablation = dict(ablation)
            ablation["env_tau_overrides"] = _env_tau(
                src, f"{w}.ablation.env_tau_overrides", ablation, tables
            )
            if "algorithms" in e:
                raise _err(src, w, "has both 'ablation' and 'algorithms'; give one")
            s["algorithms"] = ()
        elif s["algorithms"] is None:
            raise _err(src, w, "has no 'algorithms' (and there is no top-level default)")
        experiments.append(
            Experiment(
                name=ename,
                envs=envs,
                stride=s["subsample"][0],
                offset=s["subsample"][1],
                exclude=tuple(exclude),
                ablation=ablation,
                **{k: v for k, v in s.items() if k != "subsample"},
            )
        )
    return SweepConfig(
        name=name,
        seed=seed,
        experiments=tuple(experiments),
        description=description,
        save_policies=save_policies,
        report=_report(src, raw.get("report", {})),
        raw=raw,
        source=source,
    )


def load_config(path: str | Path) -> SweepConfig:
    """Read and validate a TOML sweep config."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    except OSError as err:  # a directory, unreadable
        raise ConfigError(f"{path}: cannot read the config ({err.strerror or err})") from None
    return parse_config(raw, str(path))


def profile_names() -> list[str]:
    files = resources.files("ckil.bench").joinpath("profiles")
    return sorted(p.name[: -len(".toml")] for p in files.iterdir() if p.name.endswith(".toml"))


def load_profile(name: str) -> SweepConfig:
    """A profile shipped with ckil (``quick``, ``paper``)."""
    names = profile_names()
    if name not in names:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(names)}")
    text = resources.files("ckil.bench").joinpath("profiles", f"{name}.toml").read_text()
    return parse_config(tomllib.loads(text), f"profile {name}")


# -------------------------------------------------------------------------- expansion
def _entry(raw: Any) -> AlgoEntry:
    if isinstance(raw, str):
        return AlgoEntry(algo=raw, label=raw)
    algo = raw["algo"]
    preset = raw.get("preset")
    label = raw.get("label") or (f"{algo}[{preset}]" if preset else algo)
    return AlgoEntry(
        algo=algo,
        label=label,
        preset=preset,
        overrides=dict(raw.get("overrides", {})),
        env_tau_overrides={k: dict(v) for k, v in raw.get("env_tau_overrides", {}).items()},
        optional=bool(raw.get("optional", False)),
    )


def _fmt_value(v: Any) -> str:
    return "x".join(map(str, v)) if isinstance(v, list | tuple) else str(v)


def resolve_entries(exp: Experiment, notices: list[tuple[str, str]]) -> list[AlgoEntry]:
    """The experiment's algorithm entries against the current registry; unregistered optional
    entries are skipped with a notice, unregistered required ones are an error."""
    from ckil.algorithms.base import available_algorithms

    registered = set(available_algorithms())
    if exp.ablation is not None:
        a = exp.ablation
        if a["algo"] not in registered:
            if a.get("optional", False):
                notices.append((a["algo"], f"{exp.name} (ablation)"))
                return []
            raise ConfigError(f"experiment {exp.name}: unknown algorithm {a['algo']!r} in ablation")
        base = a.get("label") or (f"{a['algo']}[{a['preset']}]" if a.get("preset") else a["algo"])
        out = []
        for v in a["values"]:
            value = v  # lists become tuples in AlgoEntry.overrides_for
            out.append(
                AlgoEntry(
                    algo=a["algo"],
                    label=f"{base} {a['param']}={_fmt_value(v)}",
                    preset=a.get("preset"),
                    overrides={**a.get("overrides", {}), a["param"]: value},
                    env_tau_overrides=a["env_tau_overrides"],
                    ablation={"param": a["param"], "value": v},
                )
            )
        return out
    named = {e if isinstance(e, str) else e["algo"] for e in exp.algorithms}
    entries: list[AlgoEntry] = []
    for raw in exp.algorithms:
        if raw == "*":
            for name in sorted(registered - named - set(exp.exclude)):
                entries.append(AlgoEntry(algo=name, label=name))
            continue
        e = _entry(raw)
        if e.algo not in registered:
            if e.optional:
                notices.append((e.algo, f"{exp.name} ({e.label})"))
                continue
            raise ConfigError(
                f"experiment {exp.name}: unknown algorithm {e.algo!r}; "
                f"registered: {', '.join(sorted(registered))}"
            )
        entries.append(e)
    labels = [e.label for e in entries]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise ConfigError(
            f"experiment {exp.name}: label {sorted(dup)[0]!r} appears twice; give entries distinct 'label's"
        )
    return entries


def expand_runs(cfg: SweepConfig, notices: list[str] | None = None) -> list[RunSpec]:
    """Every (experiment, environment, tau, algorithm, repeat) run of the sweep, in a stable
    order. Each algorithm's options are validated now (``make_learner``), so a typo in an
    override fails before any training."""
    from ckil.algorithms.base import config_to_dict, make_learner

    skipped: list[tuple[str, str]] = []
    runs: list[RunSpec] = []
    for exp in cfg.experiments:
        entries = resolve_entries(exp, skipped)
        pool = exp.pool.to_dict()
        for env_id in exp.envs:
            for tau in exp.taus:
                if tau > exp.pool.size:
                    raise ConfigError(
                        f"experiment {exp.name}: tau {tau} exceeds the pool size {exp.pool.size}"
                    )
                for e in entries:
                    overrides = e.overrides_for(env_id, tau)
                    try:
                        learner = make_learner(e.algo, preset=e.preset, **overrides)
                    except ConfigError as err:
                        raise ConfigError(f"experiment {exp.name}, {e.label}: {err}") from None
                    # The run's identity includes every effective hyperparameter, not only the
                    # overrides: when a default or a preset changes, resuming retrains the run
                    # instead of keeping a row trained under the old value. The seed is the
                    # run's train_seed (set per run), so it is left out here.
                    effective = config_to_dict(learner.config)
                    effective.pop("seed", None)
                    for r in range(exp.repeats):
                        data_seed = derive_seed("data", cfg.seed, pool, env_id, tau, r)
                        train_seed = derive_seed("train", cfg.seed, env_id, tau, r)
                        spec = {
                            "experiment": exp.name,
                            "env_id": env_id,
                            "variant": exp.variant,
                            "tau": tau,
                            "repeat": r,
                            "algo": e.algo,
                            "label": e.label,
                            "preset": e.preset,
                            "overrides": overrides,
                            "pool": pool,
                            "stride": exp.stride,
                            "offset": exp.offset,
                            "data_seed": data_seed,
                            "train_seed": train_seed,
                            "eval_seed": exp.eval_seed,
                            "eval_episodes": exp.eval_episodes,
                        }
                        runs.append(
                            RunSpec(
                                run_id=stable_hash({**spec, "algo_config": effective})[:20],
                                config_hash=cfg.config_hash,
                                config_name=cfg.name,
                                ablation=e.ablation,
                                eval_n_envs=exp.eval_n_envs,
                                metrics=exp.metrics,
                                **spec,  # type: ignore[arg-type]
                            )
                        )
    if notices is not None:
        by_algo: dict[str, list[str]] = {}
        for algo, where in skipped:
            by_algo.setdefault(algo, []).append(where)
        for algo, where_list in by_algo.items():
            notices.append(
                f"algorithm {algo!r} is not registered; skipped its optional entries in "
                + ", ".join(where_list)
            )
    return runs


SELECT_KEYS = ("experiment", "env", "tau", "label", "algorithm", "repeat")


def parse_selection(items: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """``["experiment=figure1,figure2", "label=bc"]`` -> ``{"experiment": ("figure1",
    "figure2"), "label": ("bc",)}`` (the ``ckil bench --only`` syntax); a key given twice
    takes the union of its values."""
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or key not in SELECT_KEYS or not values.strip():
            raise ConfigError(
                f"--only {item!r}: expected KEY=V1,V2,... with KEY one of {', '.join(SELECT_KEYS)}"
            )
        vals = tuple(v.strip() for v in values.split(",") if v.strip())
        out[key] = tuple(dict.fromkeys(out.get(key, ()) + vals))
    return out


#: the columns of a sweep row's ``plan["cells"]`` (:func:`plan_cells`)
PLAN_FIELDS = (
    "experiment",
    "env_id",
    "variant",
    "tau",
    "label",
    "stride",
    "offset",
    "repeats",
    "eval_episodes",
)


def plan_cells(runs: Sequence[RunSpec]) -> dict[str, Any]:
    """The cells a sweep plans, compactly, for its ``sweep`` row: ``{"fields": PLAN_FIELDS,
    "cells": [[...], ...]}``, one list per (experiment, environment, variant, tau, label,
    subsample) with its number of repeats and evaluation episodes, in the sweep's order.

    The report compares it with the rows, so that a cell that was never run is listed as
    such instead of silently missing (a slice run with ``--only`` still records the whole
    plan)."""
    cells: dict[tuple[Any, ...], list[Any]] = {}
    for r in runs:
        key = (r.experiment, r.env_id, r.variant, r.tau, r.label, r.stride, r.offset)
        if key in cells:
            cells[key][7] += 1
            cells[key][8] = min(cells[key][8], r.eval_episodes)
        else:
            cells[key] = [*key, 1, r.eval_episodes]
    return {"fields": list(PLAN_FIELDS), "cells": list(cells.values())}


def select_runs(runs: Sequence[RunSpec], selection: Mapping[str, Sequence[str]]) -> list[RunSpec]:
    """The runs of a sweep that match every key of ``selection`` (a run matches a key when
    its value is one of the listed ones). A selected run keeps its ``run_id``, so a slice of a
    sweep and the whole sweep share one results file: the whole sweep later skips what the
    slice finished. A listed value that matches no run of the sweep is an error naming the
    values it could have been."""
    if not selection:
        return list(runs)

    def value(r: RunSpec, key: str) -> str:
        return {
            "experiment": r.experiment,
            "env": r.env_id,
            "tau": str(r.tau),
            "label": r.label,
            "algorithm": r.algo,
            "repeat": str(r.repeat),
        }[key]

    for key, wanted in selection.items():
        if key not in SELECT_KEYS:
            raise ConfigError(f"unknown selection key {key!r}; use one of {', '.join(SELECT_KEYS)}")
        have = sorted({value(r, key) for r in runs}, key=lambda v: (len(v), v))
        missing = [w for w in wanted if w not in have]
        if missing:
            raise ConfigError(
                f"--only {key}={','.join(missing)} matches no run of the sweep; "
                f"its {key} values are: {', '.join(have)}"
            )
    return [r for r in runs if all(value(r, k) in set(v) for k, v in selection.items())]
