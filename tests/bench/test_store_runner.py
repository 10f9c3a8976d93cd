"""The MountainCar KL metric, and a local process-pool sweep."""

import numpy as np
import pytest

from ckil.bench.runner import worker_threads


def _kl_ctx(policy, states, eps):
    from types import SimpleNamespace

    # The metric reads the held-out expert states; here they are given directly.
    return SimpleNamespace(
        env_id="MountainCar-v0",
        policy=policy,
        expert="heuristic",
        epsilon=eps,
        held_out_states=lambda: states,
    )


def test_registered_kl_metric_is_zero_for_the_expert_and_positive_otherwise():
    from ckil.bench.metrics import METRICS
    from ckil.experts.heuristics import HeuristicExpert
    from ckil.policies import RandomPolicy

    rng = np.random.default_rng(0)
    s = np.column_stack([rng.uniform(-1.2, 0.6, 200), rng.uniform(-0.07, 0.07, 200)])
    eps = 0.05

    class Mixed:
        n_actions = 3

        def action_probabilities(self, x):
            return (1 - eps) * HeuristicExpert("MountainCar-v0").action_probabilities(x) + eps / 3

    kl = METRICS["kl"]
    assert kl(_kl_ctx(Mixed(), s, eps)) == pytest.approx(0.0, abs=1e-12)
    # Uniform learner: KL = sum p log(3 p) for p = (0.9667, 0.0167, 0.0167).
    p = np.array([1 - eps + eps / 3, eps / 3, eps / 3])
    assert kl(_kl_ctx(RandomPolicy(3), s, eps)) == pytest.approx(float((p * np.log(3 * p)).sum()))


def test_unknown_metric_is_a_one_line_config_error():
    from ckil.bench.config import parse_config
    from ckil.errors import ConfigError

    raw = {
        "name": "x",
        "metrics": ["kl", "nope"],
        "algorithms": ["bc"],
        "experiments": [{"name": "e", "envs": ["CartPole-v1"]}],
    }
    with pytest.raises(ConfigError, match="metrics unknown metric 'nope'; registered: kl, return"):
        parse_config(raw, "x.toml")


def test_worker_threads_split_the_cores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    import ckil.bench.runner as runner

    monkeypatch.setattr(runner, "_cores", lambda: 16)
    assert worker_threads(1) == 16 and worker_threads(4) == 4 and worker_threads(32) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert worker_threads(4) == 2


def test_a_run_row_records_what_the_learner_chose_while_training(bench_env):
    """``train_info`` is the learner's log.info: here CKIL's held-out bandwidth selection
    (a scale from its grid, scored on every candidate) and the bandwidth trained with it."""
    from ckil.bench.config import expand_runs, parse_config
    from ckil.bench.runner import execute_run

    raw = {
        "name": "x",
        "repeats": 1,
        "taus": [3],
        "eval_episodes": 2,
        "eval_n_envs": 2,
        "pool": {"expert": "heuristic", "size": 5},
        "algorithms": [{"algo": "ckil", "overrides": {"steps": 5}}],
        "experiments": [{"name": "e", "envs": ["CartPole-v1"]}],
    }
    (spec,) = expand_runs(parse_config(raw, "x.toml"))
    row, _ = execute_run(spec, save_policy=False)
    assert row["status"] == "ok", row.get("error")
    info = row["train_info"]
    sel = info["scale_selection"]
    assert sel["chosen"] in sel["grid"] and len(sel["brier"]) == len(sel["grid"])
    assert info["bandwidth"]["scale"] == sel["chosen"] and info["bandwidth"]["h1"] > 0


def test_train_info_keeps_what_json_cannot_hold_as_its_repr():
    from ckil.bench.runner import _train_info

    class Odd:
        def __repr__(self) -> str:
            return "Odd()"

    out = _train_info({"a": np.arange(3), "b": np.float32(0.5), "c": Odd(), 4: {"d": [1]}})
    assert out == {"a": [0, 1, 2], "b": 0.5, "c": "Odd()", "4": {"d": [1]}}
