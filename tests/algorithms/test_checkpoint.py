"""Checkpoint and resume: a fit killed after a checkpoint and resumed from it gives the
uninterrupted fit's result exactly; checkpoints of other trainings are refused."""

from __future__ import annotations

import numpy as np
import pytest

from ckil.algorithms import available_algorithms, get_learner_class, make_learner
from ckil.data import to_transitions
from ckil.errors import CheckpointError, FormatError, IntegrityError

SMALL: dict[str, dict[str, object]] = {
    "bc": {"steps": 60, "batch_size": 16},
    "rcal": {"steps": 60, "batch_size": 16},
    "iq_learn": {"steps": 60, "batch_size": 16},
    "avril": {"steps": 60, "batch_size": 16},
    "edm": {"steps": 60, "batch_size": 16, "buffer_size": 50, "sgld_steps": 2},
    "valuedice": {"steps": 60, "batch_size": 16},
    "ckil": {"steps": 60, "batch_size": 16, "scale_grid": (1.0, 0.1)},
    "ckil_tabular": {"steps": 60, "bins": 3},
    "bc_tabular": {"bins": 3},
}


class Kill(Exception):
    """Stands for the process being killed."""


def _kill_after(step: int):
    def cb(event):
        if event.step >= step:
            raise Kill()

    return cb


def test_every_algorithm_is_checkpointable_or_says_why():
    for name in available_algorithms():
        cls = get_learner_class(name)
        assert cls.checkpointable == (name in SMALL), name
        assert cls.checkpointable or cls.not_checkpointable_reason


@pytest.mark.parametrize("name", sorted(SMALL))
def test_resumed_fit_equals_the_uninterrupted_fit(name, cartpole_demos, tmp_path):
    opts = {**SMALL[name], "seed": 4, "log_every": 10}
    path = tmp_path / "run.ckpt.safetensors"
    full = make_learner(name, **opts).fit(cartpole_demos)
    with pytest.raises(Kill) if full.log.records[-1]["step"] >= 40 else _nothing():
        make_learner(name, **opts).fit(
            cartpole_demos, checkpoint=path, checkpoint_every=25, callbacks=[_kill_after(40)]
        )
    assert path.exists()
    seen: list[int] = []
    res = make_learner(name, **opts).fit(
        cartpole_demos,
        checkpoint=path,
        checkpoint_every=25,
        callbacks=[lambda e: seen.append(e.step)],
    )
    if full.log.records[-1]["step"] >= 40:
        assert seen and seen[0] > 25  # it continued from the checkpoint, not from the start
    s, _ = cartpole_demos.all_states_actions()
    np.testing.assert_array_equal(
        res.policy.action_probabilities(s), full.policy.action_probabilities(s)
    )
    assert res.log.records == full.log.records
    assert res.policy.config == full.policy.config


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_batched_fit_many_resumes(cartpole_demos, tmp_path):
    data = [to_transitions(cartpole_demos, stride=2, offset="random", seed=s) for s in range(3)]
    opts = {"steps": 60, "batch_size": 16, "log_every": 10}
    full = make_learner("bc", **opts).fit_many(data, [1, 2, 3])
    path = tmp_path / "cell.safetensors"
    with pytest.raises(Kill):
        make_learner("bc", **opts).fit_many(
            data, [1, 2, 3], checkpoint=path, checkpoint_every=20, callbacks=[_kill_after(30)]
        )
    res = make_learner("bc", **opts).fit_many(data, [1, 2, 3], checkpoint=path)
    for a, b in zip(res, full):
        np.testing.assert_array_equal(
            a.policy.action_probabilities(data[0].states),
            b.policy.action_probabilities(data[0].states),
        )
        assert a.log.records == b.log.records


def test_ckil_resume_does_not_select_the_scale_again(cartpole_demos, tmp_path, monkeypatch):
    import ckil.algorithms.ckil as ckil_mod

    opts = {"steps": 60, "batch_size": 16, "scale_grid": (1.0, 0.1), "log_every": 10}
    path = tmp_path / "ckil.safetensors"
    with pytest.raises(Kill):
        make_learner("ckil", **opts).fit(
            cartpole_demos, checkpoint=path, checkpoint_every=20, callbacks=[_kill_after(30)]
        )

    def no_selection(*args, **kwargs):
        raise AssertionError("the resumed fit selected the bandwidth scale again")

    monkeypatch.setattr(ckil_mod, "select_bandwidth_scales", no_selection)
    res = make_learner("ckil", **opts).fit(cartpole_demos, checkpoint=path)
    assert "chosen" in res.log.info["scale_selection"]


def test_a_checkpoint_of_another_training_is_refused(cartpole_demos, tmp_path):
    path = tmp_path / "bc.safetensors"
    make_learner("bc", steps=30, seed=1).fit(cartpole_demos, checkpoint=path, checkpoint_every=10)
    for learner, data in [
        (make_learner("bc", steps=30, seed=2), cartpole_demos),  # another seed
        (make_learner("bc", steps=30, seed=1, lr=1e-2), cartpole_demos),  # another config
        (make_learner("bc", steps=30, seed=1), to_transitions(cartpole_demos, stride=2)),
        (make_learner("rcal", steps=30, seed=1), cartpole_demos),  # another algorithm
    ]:
        with pytest.raises(CheckpointError, match="checkpoint of another training") as err:
            learner.fit(data, checkpoint=path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_bad_checkpoint_files_are_refused(cartpole_demos, tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04not a checkpoint")  # e.g. a pickle
    with pytest.raises(FormatError, match="not a ckil checkpoint"):
        make_learner("bc", steps=5).fit(cartpole_demos, checkpoint=junk)
    policy = tmp_path / "policy.safetensors"
    make_learner("bc", steps=5).fit(cartpole_demos).policy.save(policy)
    with pytest.raises(FormatError, match="not a ckil checkpoint"):
        make_learner("bc", steps=5).fit(cartpole_demos, checkpoint=policy)
    good = tmp_path / "good.safetensors"
    make_learner("bc", steps=5).fit(cartpole_demos, checkpoint=good)
    blob = bytearray(good.read_bytes())
    blob[-1] ^= 0xFF  # flip the last tensor byte
    good.write_bytes(bytes(blob))
    with pytest.raises(IntegrityError, match="checksum"):
        make_learner("bc", steps=5).fit(cartpole_demos, checkpoint=good)


def test_dsfn_refuses_a_checkpoint_clearly(cartpole_demos, tmp_path):
    with pytest.raises(CheckpointError, match="dsfn: training cannot be checkpointed"):
        make_learner("dsfn").fit(cartpole_demos, checkpoint=tmp_path / "d.safetensors")
    assert not (tmp_path / "d.safetensors").exists()


def test_checkpoint_every_is_validated(cartpole_demos, tmp_path):
    with pytest.raises(CheckpointError, match="checkpoint_every"):
        make_learner("bc", steps=5).fit(
            cartpole_demos, checkpoint=tmp_path / "c.safetensors", checkpoint_every=0
        )
