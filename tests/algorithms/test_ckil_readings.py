"""CKIL: what each literal reading of the paper computes, and the bandwidth-scale rule that
uses the demonstrations alone."""

import math

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.algorithms.ckil import CKIL, select_bandwidth_scale, validation_split
from ckil.data import Dataset, Episode, to_transitions
from ckil.density.bandwidth import paper_h1
from ckil.density.ckde import ConditionalKDE, default_h3
from ckil.errors import ConfigError
from ckil.experts import collect


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 1, seed=0)


def _isolated(m=4, n=6):
    """Tuples whose states are far apart (distance 10 per step), so every kernel sum is its
    own term: P-hat / T-hat at a data point is then K1(0) / K3(0)."""
    rng = np.random.default_rng(0)
    s = np.arange(n)[:, None] * 10.0 + np.zeros((n, m))
    s2 = s + 0.5
    a = rng.integers(0, 2, n)
    a2 = rng.integers(0, 2, n)
    return s, a, s2, a2


@pytest.mark.parametrize(
    ("normalize", "expected"),
    [(True, (2 * math.pi) ** -0.5), (False, 1.0)],
)
def test_ratio_at_data_points_for_each_literal_reading(normalize, expected):
    """Gaussian action coordinate, h3 = h1^((m+1)/m): the h factors of |H1|^(-1/2) and
    |H3|^(-1/2) cancel; with the constants kept (2 pi)^(-1/2) is left over, without them 1."""
    s, a, s2, a2 = _isolated()
    h1 = 0.01
    kde = ConditionalKDE(h1, action_kernel="gaussian", normalize=normalize, backend="dense")
    kde.fit(s, a, s2, a2, 2)
    assert kde.h3_ == pytest.approx(default_h3(h1, 4, "gaussian"))
    p = kde.joint_density(s, a, s2, a2)
    t = kde.transition_density(s, a, s2)
    np.testing.assert_allclose(p / t, expected, rtol=1e-9)
    pi_star = kde.balance_statistics("observed").pi_star
    np.testing.assert_allclose(pi_star, expected, rtol=1e-9)


def test_presets_differ_only_in_the_reading():
    base = make_learner("ckil", preset="paper").config
    unnorm = make_learner("ckil", preset="paper_unnormalized").config
    sd = make_learner("ckil", preset="paper_sd").config
    assert base.normalize_kernels and not unnorm.normalize_kernels
    assert sd.bandwidth_reading == "std" and base.bandwidth_reading == "variance"
    for cfg in (unnorm, sd):
        diff = {k for k in base.__dataclass_fields__ if getattr(base, k) != getattr(cfg, k)}
        assert diff <= {"normalize_kernels", "bandwidth_reading"}
    assert base.bandwidth_scale == 1.0


def test_literal_readings_on_cartpole_pi_star(cartpole):
    """At the data the kept constants put A/B near 0.40 (< 1/2: the wrong action wins); the
    unnormalised reading puts it near 1; the sd reading squares Table 1's h1."""
    out = {}
    for preset in ("paper", "paper_unnormalized", "paper_sd", "paper_sd_unnormalized"):
        h1 = paper_h1("CartPole-v1", 1)  # Table 1: the benchmark profiles pass it in
        fit = make_learner("ckil", preset=preset, mode="exact", steps=1, h1=h1).fit(cartpole)
        out[preset] = fit.log.info
    assert out["paper"]["pi_star"]["median"] < 0.5
    assert out["paper_unnormalized"]["pi_star"]["median"] > 0.9
    assert out["paper"]["bandwidth"]["h1"] == 0.01  # Table 1, CartPole, tau = 1
    assert out["paper_sd"]["bandwidth"]["h1"] == pytest.approx(0.01**2)
    assert out["paper_sd_unnormalized"]["pi_star"]["median"] > 0.9
    assert out["paper_sd"]["pi_star"]["median"] < 0.5


def test_std_reading_squares_explicit_bandwidths(cartpole):
    fit = make_learner("ckil", h1=0.1, h3=0.2, bandwidth_reading="std", steps=1).fit(cartpole)
    bw = fit.log.info["bandwidth"]
    assert bw["h1"] == pytest.approx(0.01) and bw["h3"] == pytest.approx(0.04)


def test_std_reading_is_refused_with_a_variance_rule():
    with pytest.raises(ConfigError, match="bandwidth_reading"):
        make_learner("ckil", bandwidth="cv", bandwidth_reading="std")


@pytest.mark.parametrize("grid", [(), (0.1, -1.0), (0.0,)])
def test_bad_scale_grid_is_refused(grid):
    with pytest.raises(ConfigError, match="scale_grid"):
        make_learner("ckil", scale_grid=grid)


def test_validation_split_holds_out_whole_episodes():
    ds = collect("CartPole-v1", "heuristic", 5, seed=1)
    q = to_transitions(ds)
    train, val = validation_split(q, 0.2, seed=3)
    assert not np.any(train & val) and np.all(train | val)
    held = np.unique(q.episode[val])
    assert held.size == 1
    assert not np.isin(q.episode[train], held).any()
    again = validation_split(q, 0.2, seed=3)
    assert np.array_equal(again[1], val)


def test_validation_split_of_one_episode_is_its_last_steps(cartpole):
    q = to_transitions(cartpole)
    train, val = validation_split(q, 0.2, seed=0)
    assert q.timestep[val].min() > q.timestep[train].max()
    assert 0.15 < val.mean() < 0.25


def test_scale_selection_is_deterministic_and_uses_no_environment(monkeypatch):
    ds = collect("CartPole-v1", "heuristic", 2, seed=0)
    q = to_transitions(ds)
    import gymnasium

    def no_env(*args, **kwargs):
        raise AssertionError("the scale selection must not touch an environment")

    monkeypatch.setattr(gymnasium, "make", no_env)
    monkeypatch.setattr(gymnasium, "make_vec", no_env)
    cfg = CKIL(steps=30, scale_grid=(1.0, 0.1)).config
    s1, info1 = select_bandwidth_scale(cfg, q)
    s2, info2 = select_bandwidth_scale(cfg, q)
    assert s1 == s2 and info1["brier"] == info2["brier"]
    assert s1 in (1.0, 0.1) and s1 == info1["grid"][int(np.argmin(info1["brier"]))]
    assert all(0.0 <= b <= 2.0 for b in info1["brier"])


def test_default_fit_uses_the_selected_scale(cartpole):
    fit = make_learner("ckil", steps=30, scale_grid=(1.0, 0.1)).fit(cartpole)
    sel = fit.log.info["scale_selection"]
    bw = fit.log.info["bandwidth"]
    assert bw["scale"] == sel["chosen"]
    fixed = make_learner("ckil", steps=30, bandwidth_scale=sel["chosen"])
    assert fixed.fit(cartpole).log.info["bandwidth"]["h1"] == pytest.approx(bw["h1"])


def test_explicit_h1_skips_the_selection(cartpole):
    fit = make_learner("ckil", steps=5, h1=0.01).fit(cartpole)
    assert "scale_selection" not in fit.log.info


def test_too_little_data_falls_back_to_the_first_scale():
    eps = (Episode(np.arange(8.0).reshape(4, 2), np.array([0, 1, 0])),)
    q = to_transitions(Dataset(eps, 2))
    scale, info = select_bandwidth_scale(CKIL(steps=5, scale_grid=(1.0, 0.1)).config, q)
    assert scale == 1.0 and "fallback" in info
