"""The premise of benchmarks/convergence_snapshots.py: the policy read after k updates of a
longer run is the final policy of a run trained for k updates (same data, seeds, batching)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.data import to_transitions

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "convergence_snapshots.py"
_spec = importlib.util.spec_from_file_location("convergence_snapshots", _PATH)
assert _spec is not None and _spec.loader is not None
snapshots = importlib.util.module_from_spec(_spec)
sys.modules["convergence_snapshots"] = snapshots
_spec.loader.exec_module(snapshots)

SMALL: dict[str, dict[str, object]] = {
    "bc": {"batch_size": 16},
    "rcal": {"batch_size": 16},
    "iq_learn": {"batch_size": 16, "lr": 1e-3},
    "avril": {"batch_size": 16, "lr": 1e-3},
    "edm": {"batch_size": 16, "buffer_size": 100, "sgld_steps": 3},
    "valuedice": {"batch_size": 16, "actor_lr": 1e-3},
}
# log_every 7 puts no log point at update 9 or 23: a snapshot must not depend on one.
BUDGETS = (9, 23)


def test_every_snapshot_learner_is_listed():
    assert set(SMALL) == set(snapshots.SNAPSHOT_ALGOS)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_snapshot_is_the_shorter_run(name, cartpole_demos):
    data = [to_transitions(cartpole_demos, stride=2, offset="random", seed=s) for s in range(2)]
    seeds = [3, 4]
    learner = make_learner(name, log_every=7, **SMALL[name])
    snaps = snapshots.fit_snapshots(learner, data, seeds, BUDGETS)
    assert sorted(snaps) == list(BUDGETS)
    probe = np.concatenate([d.states for d in data])
    for k in BUDGETS:
        plain = make_learner(name, log_every=7, steps=k, **SMALL[name]).fit_many(data, seeds)
        for snap, ref in zip(snaps[k], plain, strict=True):
            np.testing.assert_allclose(
                snap.policy.scores(probe), ref.policy.scores(probe), rtol=1e-6, atol=1e-7
            )
            assert snap.policy.config == ref.policy.config
            assert snap.policy.config["steps"] == k
            last = {n: v for n, v in ref.log.last().items() if n != "step"}
            got = {n: v for n, v in snap.log.last().items() if n != "step"}
            assert got.keys() == last.keys()
            np.testing.assert_allclose(list(got.values()), list(last.values()), rtol=1e-6)


def test_snapshot_refuses_a_staged_learner(cartpole_demos):
    with pytest.raises(ValueError, match="only proven"):
        snapshots.fit_snapshots(make_learner("dsfn"), [cartpole_demos], [0], [5])


def test_snapshot_runs_that_fit_many_batches_apart(cartpole_demos):
    # BC groups runs by their effective minibatch size: a batch larger than both data sets
    # puts the two runs (of different sizes) in two groups, each read at its own snapshots.
    data = [to_transitions(cartpole_demos, stride=s) for s in (2, 3)]
    assert len(data[0]) != len(data[1])
    opts = {"batch_size": 100_000, "log_every": 7}
    snaps = snapshots.fit_snapshots(make_learner("bc", **opts), data, [3, 4], BUDGETS)
    probe = np.concatenate([d.states for d in data])
    for k in BUDGETS:
        plain = make_learner("bc", steps=k, **opts).fit_many(data, [3, 4])
        for snap, ref in zip(snaps[k], plain, strict=True):
            np.testing.assert_allclose(
                snap.policy.scores(probe), ref.policy.scores(probe), rtol=1e-6, atol=1e-7
            )
            assert snap.policy.config == ref.policy.config


SWEEP_TOML = """
name = "snap"
seed = 0
repeats = 2
taus = [1, 2]
eval_episodes = 2
eval_n_envs = 2
save_policies = false
algorithms = ["bc"]

[pool]
expert = "heuristic"
size = 4

[[experiments]]
name = "budget"
envs = ["CartPole-v1"]
ablation = { algo = "bc", label = "bc", param = "steps", values = [5, 11] }
"""


def test_main_trains_only_the_selected_slice_with_the_sweeps_run_ids(bench_env):
    from ckil.bench import read_rows
    from ckil.bench.config import expand_runs, load_config

    (bench_env / "snap.toml").write_text(SWEEP_TOML)
    assert snapshots.main(["snap.toml", "a.jsonl", "--only", "tau=2"]) == 0
    runs = expand_runs(load_config("snap.toml"))
    want = {s.run_id: s for s in runs if s.tau == 2}
    got = [r for r in read_rows("a.jsonl") if r.get("type") == "run"]
    # every run of the slice, once, under the id `ckil bench` gives it; nothing else
    assert sorted(r["run_id"] for r in got) == sorted(want) and len(want) == 4
    for r in got:
        s = want[r["run_id"]]
        assert r["status"] == "ok" and r["tau"] == 2 and r["repeat"] == s.repeat
        assert r["snapshot"] == {"trained_steps": 11, "read_after": s.ablation["value"]}
    # resumable: the same slice again trains nothing and writes no row
    assert snapshots.main(["snap.toml", "a.jsonl", "--only", "tau=2"]) == 0
    assert len([r for r in read_rows("a.jsonl") if r.get("type") == "run"]) == 4
    with pytest.raises(SystemExit, match="tau=4 matches no run"):
        snapshots.main(["snap.toml", "a.jsonl", "--only", "tau=4"])
