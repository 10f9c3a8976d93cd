"""Vectorised evaluation: agrees with the sequential loop, independent of n_envs, seeded."""

import json

import numpy as np
import pytest

from ckil.errors import CkilError
from ckil.evaluation import EvalResult, evaluate, evaluate_sequential, random_return, rollout
from ckil.experts import get_expert
from ckil.policies import MLPPolicy, RandomPolicy


@pytest.fixture(scope="module")
def mlp_lunar():
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return MLPPolicy(8, 4)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1", "LunarLander-v3"])
def test_evaluate_equals_sequential_for_a_deterministic_policy(env_id):
    pol = get_expert("heuristic", env_id)
    n = 5 if env_id == "LunarLander-v3" else 6
    vec = evaluate(pol, env_id, n, seed=123, n_envs=4)
    seq = evaluate_sequential(pol, env_id, n, seed=123)
    np.testing.assert_array_equal(vec.returns, seq.returns)
    np.testing.assert_array_equal(vec.lengths, seq.lengths)
    assert vec.lengths.dtype == seq.lengths.dtype == np.int64  # step counts


def test_evaluate_equals_sequential_for_an_mlp(mlp_lunar):
    vec = evaluate(mlp_lunar, "LunarLander-v3", 6, seed=0, n_envs=4)
    seq = evaluate_sequential(mlp_lunar, "LunarLander-v3", 6, seed=0)
    np.testing.assert_array_equal(vec.lengths, seq.lengths)
    np.testing.assert_allclose(vec.returns, seq.returns, rtol=0, atol=1e-9)


def test_start_shift_variant_evaluates(mlp_lunar):
    vec = evaluate(mlp_lunar, "LunarLander-v3", 3, seed=0, n_envs=2, variant="start_shift")
    seq = evaluate_sequential(mlp_lunar, "LunarLander-v3", 3, seed=0, variant="start_shift")
    np.testing.assert_array_equal(vec.lengths, seq.lengths)
    normal = evaluate(mlp_lunar, "LunarLander-v3", 3, seed=0, n_envs=2)
    assert vec.variant == "start_shift" and not np.array_equal(vec.returns, normal.returns)


@pytest.mark.parametrize("n_envs", [1, 3, 7, 50])
def test_results_independent_of_n_envs(n_envs):
    pol = get_expert("heuristic", "Acrobot-v1")
    ref = evaluate(pol, "Acrobot-v1", 7, seed=5, n_envs=2)
    r = evaluate(pol, "Acrobot-v1", 7, seed=5, n_envs=n_envs)
    np.testing.assert_array_equal(r.returns, ref.returns)
    np.testing.assert_array_equal(r.lengths, ref.lengths)


def test_stochastic_evaluation_is_reproducible_and_independent_of_n_envs(mlp_lunar):
    a = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=5, deterministic=False)
    b = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=2, deterministic=False)
    np.testing.assert_array_equal(a.returns, b.returns)
    det = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=5)
    assert not np.array_equal(a.returns, det.returns)
    c = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=2, deterministic=False)
    assert not np.array_equal(a.returns[1:], c.returns[:-1])  # episode i has its own draws


def test_random_return_is_seeded():
    a = random_return("CartPole-v1", 10, seed=0)
    b = random_return("CartPole-v1", 10, seed=0)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert 10 < a.mean < 50  # random CartPole lasts about 22 steps


def test_eval_result():
    r = evaluate(get_expert("heuristic", "CartPole-v1"), "cartpole", 3, seed=7)
    assert isinstance(r, EvalResult) and r.env_id == "CartPole-v1" and r.n_episodes == 3
    assert r.mean == pytest.approx(float(np.mean(r.returns))) and r.std >= 0
    d = r.to_dict()
    assert d["returns"] == [float(x) for x in r.returns] and d["seed"] == 7
    assert d["mean"] == r.mean and d["n_episodes"] == 3


def test_rollout_records_episodes():
    pol = get_expert("heuristic", "Acrobot-v1")
    ret, ln, traces = rollout("Acrobot-v1", pol, 3, 0, n_envs=2, record=True)
    assert traces is not None and len(traces) == 3
    for i, t in enumerate(traces):
        assert t["observations"].shape == (ln[i] + 1, 6) and t["actions"].shape == (ln[i],)
        assert t["rewards"].sum() == ret[i]
        assert t["terminated"] != t["truncated"]


def test_rollout_errors():
    pol = RandomPolicy(3)
    with pytest.raises(CkilError, match="n_episodes must be >= 1"):
        evaluate(pol, "Acrobot-v1", 0)
    with pytest.raises(CkilError, match="policy has 3 actions but environment CartPole-v1 has 2"):
        evaluate(pol, "CartPole-v1", 1)
    with pytest.raises(CkilError, match="n_envs must be >= 1, got 0"):
        evaluate(pol, "Acrobot-v1", 2, n_envs=0)
    with pytest.raises(CkilError, match="unknown environment"):
        evaluate(pol, "NoSuchEnv-v0", 1)
    with pytest.raises(CkilError, match=r"^n_workers must be >= 1, got 0$"):
        rollout("Acrobot-v1", pol, 2, n_workers=0)
    with pytest.raises(CkilError, match=r"^seed must be >= 0, got -1$"):
        rollout("Acrobot-v1", pol, 2, seed=-1)
    with pytest.raises(CkilError, match=r"^epsilon must be in \[0, 1\], got 1.5$"):
        rollout("Acrobot-v1", pol, 2, epsilon=1.5)


def test_rollout_defaults_are_seed_0_and_the_deterministic_action():
    """``rollout(env, policy, n)`` runs episodes seeded 0, 1, ... with the policy's
    deterministic action, without recording them: the sequential reference's numbers. (An untrained network's
    probabilities are near 1/2, so sampling would give other episodes.)"""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        pol = MLPPolicy(4, 2)
    ret, ln, traces = rollout("CartPole-v1", pol, 4)
    assert traces is None  # recorded only when asked
    seq = evaluate_sequential(pol, "CartPole-v1", 4, seed=0)
    np.testing.assert_array_equal(ret, seq.returns)
    np.testing.assert_array_equal(ln, seq.lengths)


def test_epsilon_replaces_the_action_by_a_uniformly_random_one_that_often():
    """With probability epsilon a step's action is drawn uniformly from all 3 actions, so
    it differs from the policy's with probability epsilon * 2/3: never at 0, about 1/3 at
    0.5 and 2/3 at 1 (within 4 standard errors over the episodes' ~400-600 steps)."""
    expert = get_expert("heuristic", "MountainCar-v0")
    for eps in (0.0, 0.5, 1.0):
        _, _, traces = rollout("MountainCar-v0", expert, 3, 0, epsilon=eps, record=True)
        assert traces is not None
        obs = np.concatenate([t["observations"][:-1] for t in traces])
        acts = np.concatenate([t["actions"] for t in traces])
        changed = float(np.mean(acts != expert.predict(obs)))
        want = eps * 2 / 3
        assert abs(changed - want) <= 4 * np.sqrt(want * (1 - want) / len(acts)), (eps, changed)


def test_worker_processes_change_speed_not_numbers():
    from ckil.evaluation import rollout
    from ckil.experts import get_expert

    expert = get_expert("heuristic", "MountainCar-v0")
    # 7 episodes on 3 workers: blocks of unequal size (2, 2, 3) still cover every episode.
    one = rollout("MountainCar-v0", expert, 7, 3, epsilon=0.3, record=True)
    two = rollout("MountainCar-v0", expert, 7, 3, epsilon=0.3, record=True, n_workers=3, n_envs=2)
    assert len(two[0]) == len(two[2]) == 7
    np.testing.assert_array_equal(one[0], two[0])
    for a, b in zip(one[2], two[2]):
        np.testing.assert_array_equal(a["actions"], b["actions"])


def test_eval_result_to_dict_by_hand():
    r = EvalResult("CartPole-v1", "normal", 7, np.array([1.0, 3.0]), np.array([10, 30]))
    d = r.to_dict()
    assert d == {
        "env_id": "CartPole-v1",
        "variant": "normal",
        "seed": 7,
        "returns": [1.0, 3.0],
        "lengths": [10, 30],
        "extra": {},
        "mean": 2.0,
        "std": 1.0,
        "n_episodes": 2,
    }
    assert [type(x) for x in d["returns"] + d["lengths"]] == [float, float, int, int]
    assert json.loads(json.dumps(d)) == d


def test_random_return_is_a_seeded_uniformly_random_rollout():
    r = random_return("cartpole", 6, seed=42)
    ret, ln, _ = rollout("CartPole-v1", RandomPolicy(2), 6, 42, deterministic=False)
    assert (r.env_id, r.variant, r.seed) == ("CartPole-v1", "normal", 42)
    np.testing.assert_array_equal(r.returns, ret)
    np.testing.assert_array_equal(r.lengths, ln)
    # Defaults: 100 episodes from seed 10,000, the evaluation seeds.
    d = random_return("CartPole-v1")
    ret, ln, _ = rollout("CartPole-v1", RandomPolicy(2), 100, 10_000, deterministic=False)
    assert d.seed == 10_000 and d.n_episodes == 100
    np.testing.assert_array_equal(d.returns, ret)
    # The variant reaches the environment.
    shifted = random_return("LunarLander-v3", 3, seed=0, variant="start_shift")
    normal = random_return("LunarLander-v3", 3, seed=0)
    assert shifted.variant == "start_shift"
    assert not np.array_equal(shifted.returns, normal.returns)


def test_evaluate_sequential_defaults():
    pol = get_expert("heuristic", "Acrobot-v1")
    r = evaluate_sequential(pol, "acrobot", 2)
    assert (r.env_id, r.variant, r.seed) == ("Acrobot-v1", "normal", 10_000)
    assert r.lengths.dtype == np.int64
    np.testing.assert_array_equal(r.returns, evaluate(pol, "Acrobot-v1", 2, seed=10_000).returns)


def test_worker_processes_return_lengths_no_traces_and_watch_their_parent(monkeypatch, tmp_path):
    """Rollout workers install ckil's exit-with-parent watchdog (the initializer), return the
    episode lengths, and no traces unless asked to record."""
    import ckil.workers

    def mark(parent=None):
        (tmp_path / str(__import__("os").getpid())).touch()

    monkeypatch.setattr(ckil.workers, "exit_with_parent", mark)  # forked workers inherit it
    pol = get_expert("heuristic", "Acrobot-v1")
    ret, ln, traces = rollout("Acrobot-v1", pol, 4, 0, n_workers=2, n_envs=2)
    one = rollout("Acrobot-v1", pol, 4, 0, n_envs=2)
    assert traces is None and len(list(tmp_path.iterdir())) == 2
    np.testing.assert_array_equal(ret, one[0])
    np.testing.assert_array_equal(ln, one[1])


@pytest.mark.parametrize("n_workers", [1, 2])
def test_progress_bar_counts_episodes_only_when_asked(monkeypatch, capsys, n_workers):
    import ckil.progress

    bars = []
    real = ckil.progress.progress_bar

    class Recorder:
        def __init__(self, **kw):
            self.kw, self.count, self.closed = kw, 0, False
            bars.append(self)

        def update(self, k):
            self.count += k

        def close(self):
            self.closed = True

    monkeypatch.setattr(ckil.progress, "progress_bar", lambda **kw: Recorder(**kw))
    pol = RandomPolicy(2)
    rollout("CartPole-v1", pol, 3, 0, deterministic=False, n_workers=n_workers, progress=True)
    rollout("CartPole-v1", pol, 3, 0, deterministic=False, n_workers=n_workers, desc="probe")
    on, off = bars[0], bars[-1]  # (workers run their own, disabled, bars: not recorded)
    assert on.kw == {"total": 3, "desc": "rollout", "disable": False, "unit": "ep"}
    assert off.kw == {"total": 3, "desc": "probe", "disable": True, "unit": "ep"}
    assert on.count == off.count == 3 and on.closed and off.closed
    # The real bar writes to stderr only when asked.
    monkeypatch.delenv("CKIL_NO_PROGRESS", raising=False)
    monkeypatch.setattr(ckil.progress, "progress_bar", real)
    rollout("CartPole-v1", pol, 3, 0, deterministic=False, n_workers=n_workers)
    assert capsys.readouterr().err == ""
    rollout("CartPole-v1", pol, 3, 0, deterministic=False, n_workers=n_workers, progress=True)
    assert "rollout:   0%|" in capsys.readouterr().err


def test_evaluate_defaults_and_the_settings_it_passes_on(monkeypatch, capsys, tmp_path):
    """``evaluate``'s defaults: 300 episodes from seed 10,000 in this process, no progress
    bar; ``n_workers`` and ``progress`` reach the rollout, the bar named after the
    environment."""
    import os

    import torch

    import ckil.workers

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        pol = MLPPolicy(4, 2)  # untrained: short CartPole episodes
    monkeypatch.delenv("CKIL_NO_PROGRESS", raising=False)
    monkeypatch.setattr(
        ckil.workers, "exit_with_parent", lambda parent=None: (tmp_path / str(os.getpid())).touch()
    )  # each rollout worker leaves a file
    r = evaluate(pol, "cartpole")
    assert (r.env_id, r.variant, r.seed, r.n_episodes) == ("CartPole-v1", "normal", 10_000, 300)
    assert capsys.readouterr().err == "" and not any(tmp_path.iterdir())
    ret, ln, _ = rollout("CartPole-v1", pol, 300, 10_000)
    np.testing.assert_array_equal(r.returns, ret)
    np.testing.assert_array_equal(r.lengths, ln)
    two = evaluate(pol, "cartpole", 2, seed=3, n_workers=2, progress=True)  # a worker each
    assert "evaluate CartPole-v1:" in capsys.readouterr().err
    assert len(list(tmp_path.iterdir())) == 2
    np.testing.assert_array_equal(two.returns, rollout("CartPole-v1", pol, 2, 3)[0])


def test_actions_as_floats_give_the_sequential_numbers():
    """A policy whose actions come as float64 values (as some libraries return them) is
    evaluated as the same integer actions, as the sequential reference takes them."""
    expert = get_expert("heuristic", "Acrobot-v1")

    class FloatActions:
        n_actions = expert.n_actions

        def predict(self, obs, deterministic=True, rng=None):
            return np.asarray(expert.predict(obs, deterministic, rng), np.float64)

        def action_probabilities(self, obs):
            return expert.action_probabilities(obs)

    vec = evaluate(FloatActions(), "Acrobot-v1", 3, seed=5, n_envs=2)
    seq = evaluate_sequential(FloatActions(), "Acrobot-v1", 3, seed=5)
    ref = evaluate(expert, "Acrobot-v1", 3, seed=5, n_envs=2)
    np.testing.assert_array_equal(vec.returns, seq.returns)
    np.testing.assert_array_equal(vec.returns, ref.returns)


def test_worker_processes_sample_and_vary_the_environment_as_asked(mlp_lunar):
    """Sampled actions and the environment variant reach the worker processes: their
    episodes are this process's, and differ from the deterministic and the normal ones."""
    kw = {"deterministic": False, "variant": "start_shift", "n_envs": 2}
    one = rollout("LunarLander-v3", mlp_lunar, 4, 0, **kw)
    two = rollout("LunarLander-v3", mlp_lunar, 4, 0, n_workers=2, **kw)
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])
    for other in ({**kw, "deterministic": True}, {**kw, "variant": "normal"}):
        assert not np.array_equal(rollout("LunarLander-v3", mlp_lunar, 4, 0, **other)[0], one[0])


def test_recorded_flags_when_the_time_limit_meets_the_end(monkeypatch):
    """A recorded episode is ``terminated`` or ``truncated``, never both: one that reaches a
    terminal state on the time limit's last step is terminated (so its last state's value is
    masked), one cut a step earlier is truncated."""
    import gymnasium as gym

    import ckil.evaluation as ev

    pol = get_expert("heuristic", "Acrobot-v1")
    length = int(rollout("Acrobot-v1", pol, 1, 0)[1][0])  # ends in the goal, before 500 steps
    real = ev.make_env
    for limit, terminated in ((length, True), (length - 1, False)):
        monkeypatch.setattr(
            ev, "make_env", lambda e, v="normal", n=limit: gym.wrappers.TimeLimit(real(e, v), n)
        )
        _, ln, traces = rollout("Acrobot-v1", pol, 1, 0, record=True)
        assert traces is not None and ln[0] == limit
        assert (traces[0]["terminated"], traces[0]["truncated"]) == (terminated, not terminated)
