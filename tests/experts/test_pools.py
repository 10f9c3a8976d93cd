"""Expert pools: deterministic from a seed, cached, cache reused, CLI."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from ckil.cli import main
from ckil.errors import CkilError
from ckil.experts.pools import cache_root, get_pool, load_pool, pool_path


def _arrays(ds):
    return [(ep.observations, ep.actions, ep.rewards) for ep in ds.episodes]


def _same(a, b):
    return len(a) == len(b) and all(
        all(np.array_equal(x, y) for x, y in zip(p, q)) for p, q in zip(_arrays(a), _arrays(b))
    )


def test_pool_is_deterministic_for_a_seed(tmp_path):
    a = get_pool("CartPole-v1", n_episodes=3, seed=7, cache_dir=tmp_path / "a")
    b = get_pool("CartPole-v1", n_episodes=3, seed=7, cache_dir=tmp_path / "b", n_envs=2)
    assert _same(a, b)
    c = get_pool("CartPole-v1", n_episodes=3, seed=8, cache_dir=tmp_path / "a")
    assert not _same(a, c)
    assert a.metadata["expert"] == "zoo" and a.metadata["seed"] == 7


def test_mountaincar_pool_is_perturbed_and_a_prefix_of_larger_pools(tmp_path):
    small = get_pool("MountainCar-v0", n_episodes=2, seed=0, cache_dir=tmp_path)
    big = get_pool("MountainCar-v0", n_episodes=4, seed=0, cache_dir=tmp_path)
    assert small.metadata["epsilon"] == 0.05
    assert _same(small, big.subset([0, 1]))
    again = get_pool("MountainCar-v0", n_episodes=2, seed=0, cache_dir=tmp_path, rebuild=True)
    assert _same(small, again)


def test_cache_is_reused(tmp_path, monkeypatch):
    ds, info = get_pool("Acrobot-v1", n_episodes=2, seed=1, cache_dir=tmp_path, return_info=True)
    assert not info["cached"] and info["build_s"] > 0
    assert pool_path("Acrobot-v1", n_episodes=2, seed=1, cache_dir=tmp_path).exists()

    def boom(*args, **kwargs):
        raise AssertionError("the cached pool was rebuilt")

    # The module (the package attribute of the same name is the function).
    collect_mod = importlib.import_module("ckil.experts.collect")
    monkeypatch.setattr(collect_mod, "collect", boom)
    again, info2 = get_pool("acrobot", n_episodes=2, seed=1, cache_dir=tmp_path, return_info=True)
    assert info2["cached"] and info2["path"] == info["path"]
    assert _same(ds, again)
    assert _same(ds, load_pool("Acrobot-v1", seed=1, n=2, cache_dir=tmp_path))


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("CKIL_CACHE_DIR", str(tmp_path))
    assert cache_root() == tmp_path / "pools"
    assert pool_path("CartPole-v1").parent == tmp_path / "pools"
    assert cache_root(tmp_path / "other") == tmp_path / "other" / "pools"
    monkeypatch.delenv("CKIL_CACHE_DIR")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "ckil" / "pools"


def test_cache_key_separates_experts_and_epsilon(tmp_path):
    paths = {
        pool_path("MountainCar-v0", "zoo", 10, 0, tmp_path),
        pool_path("MountainCar-v0", "heuristic", 10, 0, tmp_path),
        pool_path("MountainCar-v0", "zoo", 10, 0, tmp_path, epsilon=0.0),
        pool_path("MountainCar-v0", "zoo", 11, 0, tmp_path),
        pool_path("MountainCar-v0", "zoo", 10, 1, tmp_path),
    }
    assert len(paths) == 5


def test_bad_pool_arguments(tmp_path):
    with pytest.raises(CkilError, match="n_episodes"):
        get_pool("CartPole-v1", n_episodes=0, cache_dir=tmp_path)
    with pytest.raises(CkilError, match="unknown environment"):
        get_pool("NoSuchEnv-v0", n_episodes=1, cache_dir=tmp_path)


def test_pool_cli(tmp_path, capsys):
    args = ["pool", "cartpole", "--episodes", "2", "--cache-dir", str(tmp_path), "--json"]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["episodes"] == 2 and not first["cached"]
    assert main(args) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["cached"] and second["mean_return"] == first["mean_return"]
    assert main(["pool", "cartpole", "--episodes", "0", "--cache-dir", str(tmp_path)]) == 2
    assert "n_episodes" in capsys.readouterr().err
