"""The benchmark: sweep configs, runners (local processes or Ray), a resumable results store
and the report that sets every number beside the paper's. See ``docs/benchmark.md``."""

from ckil.bench.config import (
    RunSpec,
    SweepConfig,
    derive_seed,
    expand_runs,
    load_config,
    load_profile,
    parse_config,
    profile_names,
)
from ckil.bench.runner import execute_run, plan_sweep, run_sweep
from ckil.bench.store import ResultsStore, read_rows

__all__ = [
    "ResultsStore",
    "RunSpec",
    "SweepConfig",
    "derive_seed",
    "execute_run",
    "expand_runs",
    "load_config",
    "load_profile",
    "parse_config",
    "plan_sweep",
    "profile_names",
    "read_rows",
    "run_sweep",
]
