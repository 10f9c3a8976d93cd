"""The update contract and the training engine (configs, one update, log points, stages)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from ckil.algorithms import make_learner
from ckil.algorithms.base import Learner, TrainConfig, build_config, normalize_options
from ckil.algorithms.bc import BC, BCConfig
from ckil.algorithms.engine import RunData, Runs, StackedMLP, Stage
from ckil.data import to_transitions
from ckil.errors import ConfigError, DivergenceError


# ------------------------------------------------------------------------- configs
def test_init_validates_and_normalises():
    with pytest.raises(ConfigError, match="unknown option"):
        BC(lr_typo=1)
    with pytest.raises(ConfigError, match="unknown option"):
        BC({"lr_typo": 1})
    with pytest.raises(ConfigError, match="option 'lr' must be > 0"):
        BC(lr=-1)
    assert isinstance(BC(lr=1).config.lr, float) and BC(lr=1).config.lr == 1.0
    assert BC(hidden=[8, 8]).config.hidden == (8, 8)
    assert BC(BCConfig(lr=0.5), steps=3).config == BCConfig(lr=0.5, steps=3)


def test_shared_bases_and_one_override_conversion():
    assert issubclass(BCConfig, TrainConfig)
    assert normalize_options({"hidden": [1, 2], "lr": 1}) == {"hidden": (1, 2), "lr": 1}
    with pytest.raises(ConfigError, match="unknown option"):
        build_config(BCConfig, None, {"bogus": 1}, "bc")


def test_fit_never_changes_the_config(cartpole_demos):
    learner = BC(steps=5, lr=1)  # an int lr, normalised at __init__
    cfg = learner.config
    learner.fit(cartpole_demos)
    learner.fit_many([cartpole_demos, cartpole_demos], seeds=[3, 4])
    assert learner.config is cfg and learner.config == BCConfig(steps=5, lr=1.0)


# ------------------------------------------------------------------- one update
def test_update_can_be_called_alone(cartpole_demos):
    data = to_transitions(cartpole_demos)
    learner = BC(batch_size=16)
    runs = Runs((0,))
    state = learner.init_state([data], learner.config, runs)
    before = [p.detach().clone() for p in state.net.parameters()]
    batch = state.data.sample(runs.rngs, 16)
    assert batch["s"].shape == (1, 16, 4) and batch["a"].shape == (1, 16)
    terms = learner.update(state, batch, 0)
    assert terms["loss"].shape == (1,) and torch.isfinite(terms["loss"]).all()
    assert any(not torch.equal(b, p) for b, p in zip(before, state.net.parameters()))


def test_runs_draw_from_their_own_generators():
    data = RunData.stack([{"x": np.arange(10)}, {"x": np.arange(10)}])
    runs = Runs((0, 1))
    b = data.sample(runs.rngs, 4)["x"]
    np.testing.assert_array_equal(b[0].numpy(), np.random.default_rng(0).integers(0, 10, 4))
    np.testing.assert_array_equal(b[1].numpy(), np.random.default_rng(1).integers(0, 10, 4))
    # a shorter run is padded but never drawn beyond its size
    short = RunData.stack([{"x": np.arange(3)}, {"x": np.arange(5)}])
    assert short.tensors["x"].shape == (2, 5) and short.sizes == (3, 5)
    with pytest.raises(ValueError, match="disagree on the minibatch size"):
        short.sample(Runs((0, 1)).rngs, 4)
    assert (short.sample(Runs((0, 1)).rngs, 2)["x"][0] < 3).all()


def test_a_ragged_batch_draws_what_each_run_draws_alone_and_masks_the_rest():
    short = RunData.stack([{"x": np.arange(3)}, {"x": 10 + np.arange(6)}])
    batch = short.sample(Runs((0, 1)).rngs, 4, ragged=True)
    # run 0 has 3 rows: it draws 3 indices (as alone, min(4, 3)), padded with row 0
    want0 = np.random.default_rng(0).integers(0, 3, 3)
    want1 = 10 + np.random.default_rng(1).integers(0, 6, 4)
    np.testing.assert_array_equal(batch["x"][0].numpy(), np.append(want0, 0))
    np.testing.assert_array_equal(batch["x"][1].numpy(), want1)
    np.testing.assert_array_equal(batch["mask"].numpy(), [[1, 1, 1, 0], [1, 1, 1, 1]])
    # equal sizes: a plain batch, no mask
    assert "mask" not in short.sample(Runs((0, 1)).rngs, 2, ragged=True)


def test_ragged_draws_match_each_runs_own_stream():
    runs = Runs((3, 4))
    x = runs.exponential((4, 2), rows=[2, 4])
    alone = [Runs((3,)).exponential((2, 2))[0], Runs((4,)).exponential((4, 2))[0]]
    torch.testing.assert_close(x[0, :2], alone[0], rtol=0, atol=0)
    torch.testing.assert_close(x[1], alone[1], rtol=0, atol=0)
    assert (x[0, 2:] == 1).all()  # padding rows
    u = Runs((3, 4)).rand((4, 1), rows=[2, 4])
    torch.testing.assert_close(u[0, :2], Runs((3,)).rand((2, 1))[0], rtol=0, atol=0)


def test_stacked_mlp_matches_its_modules():
    runs = Runs((0, 1, 2))
    net = StackedMLP.build(runs, 3, 2, (5, 4), "elu")
    x = torch.randn(3, 7, 3, generator=torch.Generator().manual_seed(0))
    y = net(x)
    for r in range(3):
        torch.testing.assert_close(y[r], net.module(r)(x[r]))
        alone = StackedMLP.build(Runs((r,)), 3, 2, (5, 4), "elu")
        torch.testing.assert_close(alone(x[r : r + 1])[0], y[r])


# -------------------------------------------------------------- the engine's loop
@dataclass(frozen=True)
class ToyConfig(TrainConfig):
    nan_at: int = -1


@dataclass
class ToyState:
    w: torch.Tensor
    calls: int = 0


class Toy(Learner[ToyConfig, ToyState]):
    """Minimises (w - 3)^2 by plain steps; optionally produces a NaN at one update."""

    name = "toy"
    Config = ToyConfig

    def init_state(self, data: Sequence[object], cfg: ToyConfig, runs: Runs) -> ToyState:
        return ToyState(torch.zeros(len(runs)))

    def stages(self, state: ToyState, cfg: ToyConfig) -> Iterator[Stage[ToyState]]:
        yield Stage("first", 5, self.update)
        state.w = state.w + 10.0  # code between stages sees the state
        yield Stage("second", cfg.steps, self.update, limits={"w": 100.0})

    def update(self, state, batch, step):
        assert batch is None
        state.calls += 1
        state.w = state.w - 0.1 * 2 * (state.w - 3.0)
        if step == self.config.nan_at:
            state.w = state.w * float("nan")
        return {"loss": (state.w - 3.0) ** 2, "w": state.w}


def _toy_runs(cfg, **kw):
    learner = Toy(cfg)
    runs = Runs((0,))
    state = learner.init_state([], learner.config, runs)
    from ckil.algorithms.engine import run_stages

    run_stages("toy", learner.stages(state, learner.config), state, runs, **kw)
    return state, runs


def test_log_points_stages_and_callbacks():
    events = []
    state, runs = _toy_runs(ToyConfig(steps=10), log_every=4, callbacks=[events.append])
    assert state.calls == 15
    steps = [r["step"] for r in runs.logs[0].records]
    assert steps == [0, 4, 0, 4, 8, 9]
    assert [e.stage for e in events] == ["first"] * 2 + ["second"] * 4
    assert events[-1].terms[0]["loss"] == pytest.approx(float((state.w - 3) ** 2))


def test_divergence_is_caught_at_the_next_log_point():
    with pytest.raises(DivergenceError, match="diverged at update 4: term 'loss' became nan"):
        _toy_runs(ToyConfig(steps=10, nan_at=3), log_every=4)
    # a bounded term that became non-finite is reported as beyond its limit
    with pytest.raises(DivergenceError, match=r"diverged at update 8: term 'w' reached nan"):
        _toy_runs(ToyConfig(steps=10, nan_at=6), log_every=4)


def test_limits_name_the_term():
    class Runaway(Toy):
        def update(self, state, batch, step):
            state.w = state.w * 3.0
            return {"w": state.w}

    learner = Runaway(ToyConfig(steps=10))
    runs = Runs((0,))
    state = learner.init_state([], learner.config, runs)
    from ckil.algorithms.engine import run_stages

    with pytest.raises(DivergenceError, match=r"term 'w' reached 270 \(limit 100\)"):
        run_stages("toy", learner.stages(state, learner.config), state, runs, log_every=1)


def test_fit_callbacks_see_every_log_point(cartpole_demos):
    events = []
    res = make_learner("bc", steps=7, log_every=3).fit(cartpole_demos, callbacks=[events.append])
    assert [e.step for e in events] == [0, 3, 6] == res.log.column("step").tolist()


def test_engine_adam_is_bitwise_the_default_adam():
    """Every learner's Adam (multi-tensor) gives the same parameters as torch's default
    per-tensor loop, so switching to it changed no result."""
    from ckil.algorithms.engine import adam

    g = torch.Generator().manual_seed(0)
    start = [torch.randn(3, 16, 8, generator=g), torch.randn(3, 16, generator=g)]
    grads = [[torch.randn(p.shape, generator=g) for p in start] for _ in range(50)]
    out = []
    for make in (lambda ps: adam(ps, lr=1e-2), lambda ps: torch.optim.Adam(ps, lr=1e-2)):
        ps = [p.clone().requires_grad_(True) for p in start]
        opt = make(ps)
        for gs in grads:
            for p, gr in zip(ps, gs):
                p.grad = gr.clone()
            opt.step()
        out.append([p.detach() for p in ps])
    for a, b in zip(*out):
        assert torch.equal(a, b)
