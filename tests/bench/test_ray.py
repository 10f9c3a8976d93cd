"""The Ray runner on a local Ray instance with 2 CPUs gives the process pool's rows."""

from pathlib import Path

import numpy as np
import pytest
import ray  # part of the dev extra: CI runs this test, it is never skipped there

from ckil.bench import parse_config, read_rows, run_sweep
from ckil.policies import load_policy

SWEEP = {
    "name": "ray4",
    "seed": 0,
    "repeats": 2,
    "taus": [1, 2],
    "eval_episodes": 3,
    "eval_n_envs": 3,
    "algorithms": [{"algo": "bc", "overrides": {"steps": 30, "log_every": 10}}],
    "pool": {"expert": "heuristic", "size": 4},
    "experiments": [{"name": "figure1", "envs": ["CartPole-v1"]}],
}
# Fields that describe how and where a run was executed, not what it computed.
EXECUTION = {"finished_at", "run_wall_s", "train_wall_s", "eval_wall_s", "pid", "policy_path"}


def _runs(path):
    rows = [r for r in read_rows(path) if r["type"] == "run"]
    return sorted(
        ({k: v for k, v in r.items() if k not in EXECUTION} for r in rows),
        key=lambda r: r["run_id"],
    )


@pytest.mark.ray
def test_ray_rows_equal_process_pool_rows(bench_env):
    cfg = parse_config(SWEEP)
    local = run_sweep(cfg, "p.jsonl", workers=2, progress=False)
    assert local["runner"] == "processes" and local["runs_done"] == 4
    assert not ray.is_initialized()
    res = run_sweep(cfg, "r.jsonl", workers=2, ray=True, progress=False)
    assert not ray.is_initialized()  # the local instance it started is shut down again
    assert res["runner"] == "ray" and res["runs_done"] == 4 and res["runs_failed"] == 0
    rows = [r for r in read_rows("r.jsonl") if r["type"] == "run"]
    assert all(r["status"] == "ok" and r["torch_threads"] == 1 for r in rows)
    assert [r["runner"] for r in read_rows("r.jsonl") if r["type"] == "sweep"] == ["ray"]
    want, got = _runs("p.jsonl"), _runs("r.jsonl")
    assert len(want) == 4 and {r["tau"] for r in want} == {1, 2}
    assert got == want
    # and the saved policies are the same networks
    probe = np.random.default_rng(0).normal(size=(50, 4))
    for p, r in zip(*(sorted(Path(".").glob(f"{s}.policies/*.safetensors")) for s in "pr")):
        assert p.name == r.name
        np.testing.assert_array_equal(
            load_policy(p).action_probabilities(probe), load_policy(r).action_probabilities(probe)
        )


def test_a_worker_with_other_ckil_source_stops_the_sweep():
    """The check every Ray task runs first (no Ray needed): another source hash than the
    driver's is a one-line CkilError naming both, and nothing is trained."""
    from ckil.bench.runner import _check_same_source, _ray_task, source_hash
    from ckil.errors import CkilError

    with pytest.raises(CkilError, match=r"runs ckil source \w{12} from .*driver runs 000000000000"):
        _ray_task([], None, False, source="000000000000")
    _check_same_source(source_hash())  # the same source passes
    _check_same_source(None)  # and a caller that names none is not checked


@pytest.mark.ray
def test_ray_sweep_reports_a_source_mismatch_in_one_line(bench_env, monkeypatch):
    """A driver whose ckil source differs from its workers' (simulated on the driver's side)
    gets the workers' CkilError itself, not Ray's wrapped traceback, and no run rows."""
    from ckil.bench import runner
    from ckil.errors import CkilError

    cfg = parse_config({**SWEEP, "repeats": 1, "taus": [1]})
    monkeypatch.setattr(runner, "source_hash", lambda: "000000000000")
    with pytest.raises(CkilError) as info:
        run_sweep(cfg, "m.jsonl", workers=1, ray=True, progress=False)
    assert "driver runs 000000000000" in str(info.value) and "\n" not in str(info.value)
    assert not [r for r in read_rows("m.jsonl") if r["type"] == "run"]
