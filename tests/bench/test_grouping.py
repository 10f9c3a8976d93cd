"""`ckil bench` trains the repeats of a cell in one batched model: rows stay one per run and
the numbers do not depend on the grouping."""

from pathlib import Path

import numpy as np

from ckil.bench import parse_config, read_rows, run_sweep
from ckil.bench.config import expand_runs
from ckil.bench.runner import group_runs
from ckil.policies import load_policy

SWEEP = {
    "name": "grouping",
    "seed": 0,
    "repeats": 3,
    "taus": [1, 2],
    "eval_episodes": 3,
    "eval_n_envs": 3,
    "algorithms": [
        {"algo": "bc", "overrides": {"steps": 30, "log_every": 10}},
        {"algo": "rcal", "overrides": {"steps": 30, "log_every": 10}},
        {"algo": "bc_tabular", "overrides": {"bins": 4}},
    ],
    "pool": {"expert": "heuristic", "size": 4},
    "experiments": [{"name": "figure1", "envs": ["CartPole-v1"]}],
}
EXECUTION = {
    "finished_at",
    "run_wall_s",
    "train_wall_s",
    "eval_wall_s",
    "pid",
    "policy_path",
    "batched_runs",
    "final_log",
}


def test_groups_are_the_repeats_of_a_cell():
    runs = expand_runs(parse_config(SWEEP), [])
    groups = group_runs(runs)
    # bc and rcal batch: one task per (algorithm, tau) cell with its 3 repeats; the tabular
    # BC does not batch, so each of its 6 runs is a task of its own (its row lands when it ends)
    assert len(runs) == 18 and len(groups) == 4 + 6
    for g in groups:
        if g[0].algo == "bc_tabular":
            assert len(g) == 1
            continue
        assert [s.repeat for s in g] == [0, 1, 2]
        assert len({(s.algo, s.tau, s.label) for s in g}) == 1
        assert len({s.train_seed for s in g}) == 3
    assert sorted(s.run_id for g in groups for s in g) == sorted(s.run_id for s in runs)
    assert [len(g) for g in group_runs(runs, group=False)] == [1] * 18


def _rows(path):
    return {r["run_id"]: r for r in read_rows(path) if r["type"] == "run"}


def test_same_numbers_with_grouping_on_or_off(bench_env):
    cfg = parse_config(SWEEP)
    on = run_sweep(cfg, "on.jsonl", progress=False)
    off = run_sweep(cfg, "off.jsonl", progress=False, group=False)
    assert on["runs_done"] == off["runs_done"] == 18 and on["runs_failed"] == 0
    a, b = _rows("on.jsonl"), _rows("off.jsonl")
    assert a.keys() == b.keys()
    probe = np.random.default_rng(0).normal(scale=0.3, size=(50, 4))
    for rid, ra in a.items():
        rb = b[rid]
        assert ra["status"] == rb["status"] == "ok"
        assert {k: v for k, v in ra.items() if k not in EXECUTION} == {
            k: v for k, v in rb.items() if k not in EXECUTION
        }
        assert ra.get("batched_runs") == (None if ra["algorithm"] == "bc_tabular" else 3)
        for k, v in ra["final_log"].items():
            assert np.isclose(v, rb["final_log"][k], rtol=1e-4, atol=1e-6), (rid, k)
        pa = load_policy(Path(ra["policy_path"]))
        pb = load_policy(Path(rb["policy_path"]))
        np.testing.assert_allclose(pa.scores(probe), pb.scores(probe), rtol=1e-4, atol=1e-5)
    sweeps = [r for r in read_rows("on.jsonl") if r["type"] == "sweep"]
    assert sweeps[-1]["grouped"] is True
