"""Sweep config validation, profile loading and seed derivation."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ckil.bench.config import derive_seed, expand_runs, load_config, load_profile, parse_config
from ckil.errors import ConfigError

HERE = Path(__file__).parent

BASE = """
name = "t"
algorithms = ["bc"]
[[experiments]]
name = "e"
envs = ["CartPole-v1"]
"""


def parse(text: str):
    return parse_config(tomllib.loads(text), "t.toml")


def test_minimal_config_gets_the_protocol_defaults():
    cfg = parse(BASE)
    e = cfg.experiments[0]
    assert e.taus == (1, 3, 7, 10, 15)
    assert e.repeats == 10 and e.eval_episodes == 300 and e.variant == "normal"
    assert e.pool.size == 1000 and e.stride == 1


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (BASE + "repeat = 3\n", "unknown key 'repeat' in experiments[0]"),
        (BASE.replace('name = "t"', 'name = "t"\nrepeats = 0'), "repeats must be >= 1"),
        (BASE.replace('name = "t"', 'name = "t"\ntaus = [1, 0]'), "taus must be a non-empty list"),
        (BASE.replace('name = "t"', 'name = "t"\ntaus = [1, 1]'), "taus has duplicates"),
        (
            BASE.replace('name = "t"', 'name = "t"\neval_episodes = "many"'),
            "eval_episodes must be an integer",
        ),
        (
            BASE.replace('name = "t"', 'name = "t"\nvariant = "upside_down"'),
            "variant must be one of",
        ),
        (BASE + 'variant = "start_shift"\n', "'start_shift' exists only for LunarLander"),
        (BASE.replace('"CartPole-v1"', '"Pong-v5"'), "envs[0] unknown environment 'Pong-v5'"),
        (
            BASE + "subsample = { stride = 5, offset = 7 }\n",
            "subsample.offset must be < stride (5)",
        ),
        (BASE + "subsample = { stride = 0 }\n", "subsample.stride must be >= 1"),
        (
            BASE + 'pool = { expert = "heuristic", epsilon = 2.0 }\n',
            "pool.epsilon must be a number in [0, 1]",
        ),
        (BASE + 'pool = { experts = "zoo" }\n', "unknown key 'experts' in experiments[0] (e).pool"),
        (BASE + 'algorithms = [{ preset = "paper" }]\n', "algorithms[0] needs an 'algo' key"),
        (BASE.replace('name = "t"\n', ""), "missing key 'name'"),
        ('name = "t"\n', "experiments must be a non-empty list"),
        (
            BASE + 'algorithms = [{ algo = "bc", env_tau_overrides = "h1" }]\n',
            "names override table 'h1'",
        ),
        (
            BASE
            + 'algorithms = [{ algo = "bc", env_tau_overrides = { "CartPole-v1" = { x = {} } } }]\n',
            "keys must be taus",
        ),
    ],
)
def test_bad_configs_give_one_line_errors_naming_the_key(text, needle):
    with pytest.raises(ConfigError) as ei:
        parse(text)
    msg = str(ei.value)
    assert needle in msg
    assert msg.startswith("t.toml: ")
    assert "\n" not in msg


def test_algorithm_problems_are_reported_before_any_training():
    cfg = parse(BASE + 'algorithms = [{ algo = "bc", overrides = { stepz = 3 } }]\n')
    with pytest.raises(ConfigError, match=r"bc: unknown option.*stepz"):
        expand_runs(cfg)
    cfg = parse(BASE + 'algorithms = [{ algo = "bc", overrides = { lr = -1.0 } }]\n')
    with pytest.raises(ConfigError, match="option 'lr' must be > 0"):
        expand_runs(cfg)
    cfg = parse(BASE + 'algorithms = ["no_such_algo"]\n')
    with pytest.raises(ConfigError, match="unknown algorithm 'no_such_algo'"):
        expand_runs(cfg)
    cfg = parse(BASE + "taus = [5]\npool = { size = 3 }\n")
    with pytest.raises(ConfigError, match="tau 5 exceeds the pool size 3"):
        expand_runs(cfg)


def test_optional_unregistered_algorithms_are_skipped_with_a_notice():
    cfg = parse(BASE + 'algorithms = ["bc", { algo = "future_algo", optional = true }]\n')
    notices: list[str] = []
    runs = expand_runs(cfg, notices)
    assert {r.label for r in runs} == {"bc"}
    assert len(notices) == 1 and "future_algo" in notices[0]


def test_star_means_every_registered_algorithm(monkeypatch):
    from ckil.algorithms import base

    # A registry of exactly two algorithms, whatever else is registered in ckil.
    monkeypatch.setattr(
        base, "_REGISTRY", {"bc": "ckil.algorithms.bc:BC", "bc_twin": "ckil.algorithms.bc:BC"}
    )
    cfg = parse(
        BASE + 'algorithms = ["*", { algo = "bc", label = "bc-fast", overrides = { steps = 5 } }]\n'
    )
    labels = {r.label for r in expand_runs(cfg)}
    assert labels == {"bc_twin", "bc-fast"}  # bc is named explicitly, so "*" leaves it out
    cfg = parse(BASE + 'algorithms = ["*"]\nexclude = ["bc_twin"]\n')
    assert {r.label for r in expand_runs(cfg)} == {"bc"}


def test_shipped_profiles_load_and_expand():
    quick = load_profile("quick")
    runs = expand_runs(quick)
    assert len(runs) == 2 * 2  # 2 taus x 2 repeats x bc
    paper = load_profile("paper")
    e = {x.name: x for x in paper.experiments}
    assert e["figure1"].taus == (1, 3, 7, 10, 15) and e["figure1"].repeats == 10
    assert e["figure1"].eval_episodes == 300 and e["figure1"].pool.size == 1000
    assert e["table2"].variant == "start_shift"
    assert e["figure2"].pool.epsilon == 0.05
    notices: list[str] = []
    runs = expand_runs(paper, notices)
    assert any(r.label == "bc" and r.experiment == "figure1" for r in runs)
    with pytest.raises(ConfigError, match=r"unknown profile 'nope'; known: .*paper, quick"):
        load_profile("nope")


def test_derived_seeds_are_stable_across_processes():
    code = "from ckil.bench.config import derive_seed; print(derive_seed('data', 0, {'a': 1}, 'CartPole-v1', 3, 2))"
    outs = set()
    for hashseed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hashseed}
        outs.add(
            subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
            ).stdout.strip()
        )
    assert outs == {str(derive_seed("data", 0, {"a": 1}, "CartPole-v1", 3, 2))}
    # A regression guard: changing the derivation would silently change every sweep's data.
    assert outs == {"1824746138"}
    assert derive_seed("x", 1) != derive_seed("x", 2)


def test_every_algorithm_of_a_repeat_gets_the_same_seeds():
    cfg = load_config(HERE / "tiny.toml")
    runs = expand_runs(cfg)
    by_cell: dict = {}
    for r in runs:
        by_cell.setdefault((r.experiment, r.env_id, r.tau, r.repeat), []).append(r)
    multi = [rs for rs in by_cell.values() if len(rs) > 1]
    assert multi, "the tiny config must have cells with several algorithms"
    for rs in multi:
        assert len({(r.data_seed, r.train_seed, r.eval_seed) for r in rs}) == 1
    seeds = {(r.env_id, r.tau, r.repeat): r.data_seed for r in runs if r.experiment == "figure1"}
    assert len(set(seeds.values())) == len(seeds)  # different repeats / taus draw differently
    # Same environment, pool, tau and repeat in two experiments: same data.
    f1 = {(r.tau, r.repeat): r.data_seed for r in runs if r.experiment == "figure1"}
    ab = {(r.tau, r.repeat): r.data_seed for r in runs if r.experiment == "ablation_lr"}
    assert all(f1[k] == v for k, v in ab.items())
    assert len({r.run_id for r in runs}) == len(runs)


def test_env_tau_override_tables_apply_per_environment_and_tau():
    text = BASE.replace(
        "[[experiments]]", "[override_tables.t.CartPole-v1]\n1 = { steps = 7 }\n\n[[experiments]]"
    )
    text += 'taus = [1, 3]\nalgorithms = [{ algo = "bc", overrides = { steps = 5, lr = 0.01 }, env_tau_overrides = "t" }]\n'
    runs = expand_runs(parse(text))
    by_tau = {r.tau: r.overrides for r in runs}
    assert by_tau == {1: {"steps": 7, "lr": 0.01}, 3: {"steps": 5, "lr": 0.01}}


def test_run_id_follows_the_effective_hyperparameters_not_only_the_overrides(monkeypatch):
    """A changed default must change run_id, so that resuming an old results file retrains
    the run instead of keeping a row trained under the old value."""
    import dataclasses

    from ckil.algorithms import get_learner_class

    cfg = parse(BASE + "taus = [1]\nrepeats = 2\n")
    before = [r.run_id for r in expand_runs(cfg)]
    assert before == [r.run_id for r in expand_runs(cfg)]  # deterministic
    assert len(set(before)) == 2

    bc = get_learner_class("bc")
    old = bc.Config
    fields = {f.name: f for f in dataclasses.fields(old)}
    new_cfg = dataclasses.make_dataclass(
        old.__name__,
        [
            (n, f.type, dataclasses.field(default=f.default))
            for n, f in fields.items()
            if n != "steps"
        ]
        + [("steps", int, dataclasses.field(default=fields["steps"].default + 1))],
        bases=old.__bases__,
        frozen=old.__dataclass_params__.frozen,  # type: ignore[attr-defined]
    )
    monkeypatch.setattr(bc, "Config", new_cfg)
    assert bc().config.steps == fields["steps"].default + 1
    after = [r.run_id for r in expand_runs(cfg)]
    assert set(after).isdisjoint(before)
    monkeypatch.setattr(bc, "Config", old)
    assert [r.run_id for r in expand_runs(cfg)] == before  # back to the old default
