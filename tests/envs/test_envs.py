"""Environment ids, the LunarLander start-shift variant and the grid discretiser."""

import numpy as np
import pytest

from ckil.envs import (
    ENV_IDS,
    GridDiscretizer,
    make_env,
    mountaincar_grid,
    resolve_env_id,
    space_info,
)
from ckil.errors import CkilError, DataError


@pytest.mark.parametrize(
    "alias,expected",
    [
        ("cartpole", "CartPole-v1"),
        ("CartPole", "CartPole-v1"),
        ("acrobot", "Acrobot-v1"),
        ("mountaincar", "MountainCar-v0"),
        ("lunarlander", "LunarLander-v3"),
        ("LunarLander-v2", "LunarLander-v3"),
        ("cartpole-v1", "CartPole-v1"),
        ("LunarLander-v3", "LunarLander-v3"),
        ("FrozenLake-v1", "FrozenLake-v1"),  # any registered Gymnasium id passes through
    ],
)
def test_resolve_env_id(alias, expected):
    assert resolve_env_id(alias) == expected


def test_unknown_environment():
    with pytest.raises(CkilError, match="unknown environment 'NoSuchEnv-v0'; known: CartPole-v1"):
        resolve_env_id("NoSuchEnv-v0")
    with pytest.raises(CkilError, match="unknown environment variant 'upside_down'"):
        make_env("CartPole-v1", "upside_down")


def test_space_info():
    assert [space_info(e) for e in ENV_IDS] == [(4, 2), (6, 3), (2, 3), (8, 4)]
    with pytest.raises(CkilError, match="non-discrete action space"):
        space_info("Pendulum-v1")


def _first_x(variant, seed):
    env = make_env("LunarLander-v3", variant)
    try:
        obs, _ = env.reset(seed=seed)
    finally:
        env.close()
    return float(obs[0])


def test_start_shift_moves_the_lander_to_the_left():
    for seed in range(3):
        assert abs(_first_x("normal", seed)) < 0.05
        assert _first_x("start_shift", seed) == pytest.approx(-0.6, abs=0.05)


def test_start_shift_keeps_the_episode_running():
    env = make_env("LunarLander-v3", "start_shift")
    try:
        obs, _ = env.reset(seed=0)
        y0 = obs[1]
        for _ in range(5):
            obs, _, term, trunc, _ = env.step(0)
            assert not (term or trunc)
        assert obs[1] < y0  # falling from the (unchanged) start height
    finally:
        env.close()


def test_start_shift_refused_for_other_envs():
    with pytest.raises(CkilError, match="variant 'start_shift' exists only for LunarLander"):
        make_env("CartPole-v1", "start_shift")


def test_grid_discretizer_indices():
    g = GridDiscretizer((0.0, -1.0), (1.0, 1.0), (4, 2))
    assert g.n_states == 8
    obs = np.array([[0.0, -1.0], [0.3, 0.5], [0.99, -0.2], [5.0, 9.0], [-3.0, -9.0]])
    np.testing.assert_array_equal(g.cells(obs), [[0, 0], [1, 1], [3, 0], [3, 1], [0, 0]])
    # row-major: index = cell_0 * bins_1 + cell_1
    np.testing.assert_array_equal(g.index(obs), [0, 3, 6, 7, 0])
    assert g.index(np.array([0.3, 0.5])).tolist() == [3]
    assert g.to_dict() == {"low": [0.0, -1.0], "high": [1.0, 1.0], "bins": [4, 2]}


def test_mountaincar_grid_covers_every_cell():
    g = mountaincar_grid(15)
    assert g.n_states == 225
    pos = np.linspace(-1.2, 0.6, 15, endpoint=False) + 0.06
    vel = np.linspace(-0.07, 0.07, 15, endpoint=False) + 0.0047
    pp, vv = np.meshgrid(pos, vel, indexing="ij")
    idx = g.index(np.stack([pp.ravel(), vv.ravel()], 1))
    np.testing.assert_array_equal(idx, np.arange(225))


def test_grid_errors():
    with pytest.raises(DataError, match="same length"):
        GridDiscretizer((0.0,), (1.0, 1.0), (2, 2))
    with pytest.raises(DataError, match="bins must be >= 1"):
        GridDiscretizer((0.0,), (1.0,), (0,))
    with pytest.raises(DataError, match="high must exceed low"):
        GridDiscretizer((1.0,), (1.0,), (2,))
    with pytest.raises(DataError, match="expects 2-dimensional observations, got 3"):
        mountaincar_grid().index(np.zeros((1, 3)))


def test_env_spec_resolves_once_and_is_accepted_where_ids_are():
    from ckil.envs import EnvSpec, env_spec, make_env, resolve_env_id, space_info

    spec = env_spec("cartpole")
    assert spec == EnvSpec("CartPole-v1", 4, 2) and env_spec(spec) is spec
    assert env_spec("CartPole-v1") is spec  # cached: no second environment is made
    assert resolve_env_id(spec) == "CartPole-v1" and space_info(spec) == (4, 2)
    env = make_env(spec)
    try:
        assert env.spec.id == "CartPole-v1"
    finally:
        env.close()


def test_variant_registry_refuses_unknown_and_inapplicable_variants():
    from ckil.envs import VARIANTS, EnvVariant, check_variant, register_variant

    assert {"normal", "start_shift"} <= set(VARIANTS)
    with pytest.raises(CkilError, match="unknown environment variant 'upside_down'"):
        check_variant("upside_down", "CartPole-v1")
    with pytest.raises(CkilError, match="already registered"):
        register_variant(EnvVariant("normal", lambda env: env))
    assert check_variant("start_shift", "LunarLander-v3").env_ids == ("LunarLander-v3",)
