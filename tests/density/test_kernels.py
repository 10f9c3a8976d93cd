"""ProductKernel: constants, log values and refusals, against values computed by hand."""

import math

import numpy as np
import pytest

from ckil.density import ACTION_KERNELS, ProductKernel
from ckil.errors import ConfigError

H = 2 / math.pi  # 2 pi h = 4, so log constants are multiples of log 2


@pytest.mark.parametrize(
    ("action", "normalize", "want"),
    [
        ("gaussian", True, -4 * math.log(2)),  # 3 state coordinates + the action coordinate
        ("indicator", True, -3 * math.log(2)),
        ("aitchison_aitken", True, -3 * math.log(2)),
        (None, True, -3 * math.log(2)),
        ("gaussian", False, 0.0),
        ("indicator", False, 0.0),
    ],
)
def test_log_constant(action, normalize, want):
    k = ProductKernel(H, state_dim=3, action=action, n_actions=3, normalize=normalize)
    assert k.log_const == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_gaussian_state_factor_is_a_variance_h_density():
    k = ProductKernel(0.25, state_dim=1, action=None)
    x = np.array([0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(k.log_state(x**2), [0.0, -0.5, -2.0, -8.0])  # -x^2 / (2 * 0.25)
    # With the constant it is the N(0, h) density, which integrates to one.
    grid = np.linspace(-5, 5, 20001)
    dens = np.exp(k.log_const + k.log_state(grid**2))
    assert np.trapezoid(dens, grid) == pytest.approx(1.0, rel=1e-9)
    assert dens[10000] == pytest.approx(1 / math.sqrt(2 * math.pi * 0.25))


def test_truncation_radius_is_where_the_kernel_falls_to_tol():
    k = ProductKernel(0.3, state_dim=2)
    for tol in (1e-3, 1e-8, 1e-12):
        r = k.truncation_radius(tol)
        assert r == pytest.approx(math.sqrt(2 * 0.3 * math.log(1 / tol)))
        assert math.exp(k.log_state(np.array(r * r))) == pytest.approx(tol, rel=1e-9)


def test_action_factors_by_hand():
    a, b = np.array([0, 1, 2, 2]), np.array([0, 0, 0, 2])
    ind = ProductKernel(0.5, 2, action="indicator", n_actions=3)
    np.testing.assert_array_equal(ind.log_action(a, b), [0.0, -np.inf, -np.inf, 0.0])
    gau = ProductKernel(0.5, 2, action="gaussian", n_actions=3)
    np.testing.assert_allclose(gau.log_action(a, b), [0.0, -1.0, -4.0, 0.0])  # -(a-b)^2 / (2 h)
    aa = ProductKernel(0.5, 2, action="aitchison_aitken", n_actions=3, aa_lambda=0.2)
    np.testing.assert_allclose(
        np.exp(aa.log_action(a, b)), [0.8, 0.1, 0.1, 0.8]
    )  # 1 - lam, lam / (c - 1)
    none = ProductKernel(0.5, 2, action=None)
    np.testing.assert_array_equal(none.log_action(a[:, None], b[None, :]), np.zeros((4, 4)))


@pytest.mark.parametrize("c", [2, 3, 5])
def test_action_tables(c):
    aa = np.exp(ProductKernel(1.0, 1, "aitchison_aitken", c, aa_lambda=0.3).log_action_table())
    assert aa.shape == (c, c)
    np.testing.assert_allclose(aa.sum(1), 1.0)  # a distribution over actions
    np.testing.assert_allclose(np.diag(aa), 0.7)
    ind = np.exp(ProductKernel(1.0, 1, "indicator", c).log_action_table())
    np.testing.assert_array_equal(ind, np.eye(c))
    gau = ProductKernel(2.0, 1, "gaussian", c).log_action_table()
    i = np.arange(c)
    np.testing.assert_allclose(gau, -((i[:, None] - i[None, :]) ** 2) / 4.0)


def test_refusals():
    for h in (0, -1.0, float("nan"), float("inf"), "1"):
        with pytest.raises(ConfigError, match="bandwidth must be a positive number"):
            ProductKernel(h, 2)  # type: ignore[arg-type]
    with pytest.raises(
        ConfigError,
        match=r"^action kernel must be one of gaussian, indicator, aitchison_aitken, got 'uniform'$",
    ):
        ProductKernel(1.0, 2, action="uniform")
    for lam in (0.0, 1.0, 1.5):
        with pytest.raises(ConfigError, match="lambda must be in"):
            ProductKernel(1.0, 2, action="aitchison_aitken", aa_lambda=lam)
    ProductKernel(1.0, 2, action="indicator", aa_lambda=5.0)  # lambda matters only for AA
    assert ACTION_KERNELS == ("gaussian", "indicator", "aitchison_aitken")
