"""`ckil bench` checkpoints each task's training next to the results file: a killed sweep's
rerun resumes a half-trained task instead of restarting it, with the same numbers; the
checkpoints go once the rows land."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ckil.algorithms.checkpoint import checkpoint_progress
from ckil.bench import parse_config, plan_sweep, read_rows, run_sweep
from ckil.bench.config import expand_runs
from ckil.bench.runner import (
    _prepare,
    checkpoint_folder,
    group_runs,
    resumed_first,
    task_checkpoint,
)
from ckil.errors import FormatError

SWEEP = {
    "name": "checkpoints",
    "seed": 0,
    "repeats": 2,
    "taus": [1],
    "eval_episodes": 3,
    "eval_n_envs": 3,
    "algorithms": [{"algo": "bc", "overrides": {"steps": 60, "log_every": 10}}],
    "pool": {"expert": "heuristic", "size": 3},
    "experiments": [{"name": "figure1", "envs": ["CartPole-v1"]}],
}


class Kill(Exception):
    pass


def _rows(path):
    return {r["run_id"]: r for r in read_rows(path) if r["type"] == "run"}


@pytest.mark.parametrize("grouped", [True, False])
def test_a_killed_task_resumes_from_its_checkpoint(bench_env, monkeypatch, grouped):
    cfg = parse_config(SWEEP)
    clean = _rows(run_sweep(cfg, "clean.jsonl", progress=False, group=grouped)["results"])
    assert not checkpoint_folder("clean.jsonl").exists()  # removed as the rows landed

    # The state a sweep killed half-way through its first task leaves behind.
    folder = checkpoint_folder(bench_env / "killed.jsonl")
    specs = group_runs(expand_runs(cfg, []), grouped)[0]
    path = task_checkpoint(specs, folder)
    _half_train(specs, folder, 30)
    assert path.exists()

    loaded = _spy_on_loads(monkeypatch)
    resumed = _rows(run_sweep(cfg, "killed.jsonl", progress=False, group=grouped)["results"])
    assert 20 in [p.step for p in loaded if p]  # the killed task continued from update 20
    assert not folder.exists()
    _assert_same_rows(resumed, clean)


def _spy_on_loads(monkeypatch):
    """The positions of the checkpoints every ``Checkpoint.load`` from now on returns
    (``None`` where there was none)."""
    from ckil.algorithms import checkpoint as ck

    loaded = []
    real_load = ck.Checkpoint.load

    def spy(self):
        saved = real_load(self)
        loaded.append(saved and saved.position)
        return saved

    monkeypatch.setattr(ck.Checkpoint, "load", spy)
    return loaded


def _assert_same_rows(resumed, clean):
    """A resumed sweep's rows equal an uninterrupted one's: the same runs, returns and logs."""
    assert resumed.keys() == clean.keys()
    for rid, row in clean.items():
        assert resumed[rid]["status"] == row["status"] == "ok"
        np.testing.assert_array_equal(resumed[rid]["eval"]["returns"], row["eval"]["returns"])
        assert resumed[rid]["final_log"] == row["final_log"]


def _half_train(group, folder, stop_at):
    """Train a cell's runs as the sweep would, until a kill after update ``stop_at``, leaving
    its checkpoint (saved every 20 updates) in ``folder``."""

    def kill(event):
        if event.step >= stop_at:
            raise Kill()

    prepared = [_prepare(s, {}, None, None) for s in group]
    folder.mkdir(exist_ok=True)
    with pytest.raises(Kill):
        prepared[0].learner.fit_many(
            [p.trans for p in prepared],
            [p.learner.config.seed for p in prepared],
            checkpoint=task_checkpoint(group, folder),
            checkpoint_every=20,
            callbacks=[kill],
        )


def test_a_resumed_sweep_finishes_its_checkpointed_task_first(bench_env):
    """The second cell was half-trained when the sweep died: the rerun trains it before the
    first cell, which it has not started (without the reordering its rows would land last)."""
    cfg = parse_config({**SWEEP, "taus": [1, 3]})
    folder = checkpoint_folder(bench_env / "killed.jsonl")
    groups = group_runs(expand_runs(cfg, []), True)
    assert [g[0].tau for g in groups] == [1, 3]
    _half_train(groups[1], folder, 30)
    assert [g[0].tau for g in resumed_first(groups, folder)] == [3, 1]
    assert resumed_first(groups, bench_env / "nowhere") == groups

    rows = [
        r
        for r in read_rows(run_sweep(cfg, "killed.jsonl", progress=False)["results"])
        if r["type"] == "run"
    ]
    assert [r["tau"] for r in rows] == [3, 3, 1, 1]
    assert not folder.exists()


@pytest.mark.parametrize("grouped", [True, False])
@pytest.mark.parametrize("damage", ["not a checkpoint", "another training's"])
def test_a_checkpoint_that_cannot_be_resumed_fails_its_runs_and_is_kept(bench_env, grouped, damage):
    """A task's checkpoint that is garbage, or another training's, fails that task's runs
    with a one-line error naming the file; the file stays as it was (nothing the user put
    there is deleted), the sweep's other tasks train, and once the user removes the file
    ``--retry-failed`` trains the runs. Grouped, the runs must not quietly fall back to
    training one by one from the start."""
    cfg = parse_config(SWEEP)
    folder = checkpoint_folder(bench_env / "r.jsonl")
    tasks = group_runs(expand_runs(cfg, []), grouped)
    bad = task_checkpoint(tasks[-1], folder)
    if damage == "not a checkpoint":
        folder.mkdir()
        bad.write_bytes(b"not a checkpoint")
    else:  # the other batching's first task: other runs, or other seeds
        other = group_runs(expand_runs(cfg, []), not grouped)[0]
        _half_train(other, folder, 30)
        task_checkpoint(other, folder).rename(bad)
    kept = bad.read_bytes()

    rows = _rows(run_sweep(cfg, "r.jsonl", progress=False, group=grouped)["results"])
    refused = {s.run_id for s in tasks[-1]}
    assert {rid for rid, r in rows.items() if r["status"] == "failed"} == refused
    assert len(rows) == 2  # the other task (ungrouped: the other repeat) trained
    kind = "FormatError" if damage == "not a checkpoint" else "CheckpointError"
    for rid in refused:
        error = rows[rid]["error"]
        assert error.startswith(f"{kind}: ") and bad.name in error and "\n" not in error
    assert bad.read_bytes() == kept

    bad.unlink()
    retried = run_sweep(cfg, "r.jsonl", progress=False, group=grouped, retry_failed=True)
    rows = _rows(retried["results"])
    assert all(rows[rid]["status"] == "ok" for rid in refused)
    assert not folder.exists()


def _edit_header(path, edit):
    """Rewrite a checkpoint's header with ``edit(header)`` (its tensors unchanged)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["ckil"])
    edit(header)
    save_file(tensors, str(path), metadata={"ckil": json.dumps(header)})


def _set_elapsed(path, seconds):
    """Rewrite the training time a checkpoint's header holds."""
    _edit_header(path, lambda h: h.update(elapsed_s=seconds))


def test_the_most_trained_checkpointed_task_resumes_first(bench_env):
    """Of two half-trained cells, the one whose checkpoint holds more training time goes
    first, whatever the plan order; an unreadable checkpoint still goes before new work."""
    cfg = parse_config({**SWEEP, "taus": [1, 2, 3, 4], "pool": {"expert": "heuristic", "size": 4}})
    folder = checkpoint_folder(bench_env / "killed.jsonl")
    groups = group_runs(expand_runs(cfg, []), True)
    assert [g[0].tau for g in groups] == [1, 2, 3, 4]
    for g in groups[1:3]:
        _half_train(g, folder, 20)
    _set_elapsed(task_checkpoint(groups[1], folder), 5.0)
    _set_elapsed(task_checkpoint(groups[2], folder), 500.0)
    assert checkpoint_progress(task_checkpoint(groups[2], folder))[1] == 500.0
    assert [g[0].tau for g in resumed_first(groups, folder)] == [3, 2, 1, 4]

    task_checkpoint(groups[3], folder).write_bytes(b"not a checkpoint")
    assert [g[0].tau for g in resumed_first(groups, folder)] == [3, 2, 4, 1]
    with pytest.raises(FormatError, match="not a ckil checkpoint"):
        checkpoint_progress(task_checkpoint(groups[3], folder))


def _tree(root):
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_a_dry_run_plans_the_order_the_sweep_trains_in_and_writes_nothing(bench_env):
    """``plan_sweep`` (``ckil bench --dry-run``): the finished cell is left out, the
    half-trained one comes first with the update it resumes at, nothing on disk changes,
    and the real sweep then trains exactly those runs in that order."""
    cfg = parse_config({**SWEEP, "taus": [1, 2, 3]})
    run_sweep(cfg, "killed.jsonl", progress=False, only={"tau": ["3"]})
    folder = checkpoint_folder(bench_env / "killed.jsonl")
    groups = group_runs(expand_runs(cfg, []), True)
    _half_train(groups[1], folder, 30)
    before = _tree(bench_env)
    plan = plan_sweep(cfg, "killed.jsonl")
    assert _tree(bench_env) == before
    assert (plan["runs_total"], plan["runs_finished"], plan["runs_todo"]) == (6, 2, 4)
    assert [(t["tau"], t["repeats"]) for t in plan["tasks"]] == [(2, [0, 1]), (1, [0, 1])]
    ckpt = plan["tasks"][0]["checkpoint"]
    assert ckpt["step"] == 20 and ckpt["name"] == "train" and ckpt["elapsed_s"] > 0
    assert ckpt["steps"] == 60  # BC's steps in SWEEP: 20 done, 40 to go at the pace so far
    assert ckpt["remaining_s"] == pytest.approx(ckpt["elapsed_s"] * 2)
    assert ckpt["path"] == str(task_checkpoint(groups[1], checkpoint_folder("killed.jsonl")))
    assert plan["tasks"][1]["checkpoint"] is None
    assert [len(t["run_ids"]) for t in plan_sweep(cfg, "killed.jsonl", group=False)["tasks"]] == [
        1
    ] * 4

    rows = [
        r
        for r in read_rows(run_sweep(cfg, "killed.jsonl", progress=False)["results"])
        if r["type"] == "run"
    ][2:]
    assert [r["run_id"] for r in rows] == [i for t in plan["tasks"] for i in t["run_ids"]]
    assert plan_sweep(cfg, "killed.jsonl")["tasks"] == []


def test_the_plan_shows_how_far_a_checkpoint_is_and_old_checkpoints_still_resume(
    bench_env, monkeypatch, capsys
):
    """A checkpoint records its stage's length, so the dry run shows the share done and the
    training time left. One written before it did (no ``steps``) still resumes, with the
    numbers of an uninterrupted sweep; the plan then leaves the share and the time out. A
    malformed position is refused with a one-line error."""
    from ckil.algorithms import checkpoint as ck
    from ckil.bench.cli import _print_plan

    cfg = parse_config(SWEEP)
    clean = _rows(run_sweep(cfg, "clean.jsonl", progress=False)["results"])
    folder = checkpoint_folder(bench_env / "killed.jsonl")
    (group,) = group_runs(expand_runs(cfg, []), True)
    _half_train(group, folder, 30)
    path = task_checkpoint(group, folder)
    assert checkpoint_progress(path)[0] == ck.Position(0, "train", 20, 60)

    _print_plan(plan_sweep(cfg, "killed.jsonl"), False)
    line = capsys.readouterr().out.splitlines()[1]
    assert "resumes at update 20 of 60 in stage 'train' (33 %; " in line
    assert f"h to go in the stage at that pace) from {path.relative_to(bench_env)}" in line

    good = path.read_bytes()
    _edit_header(path, lambda h: h["position"].update(steps="many"))
    with pytest.raises(FormatError, match="malformed checkpoint"):
        checkpoint_progress(path)
    path.write_bytes(good)

    _edit_header(path, lambda h: h["position"].pop("steps"))  # as ckil wrote it before
    ckpt = plan_sweep(cfg, "killed.jsonl")["tasks"][0]["checkpoint"]
    assert (ckpt["step"], ckpt["steps"], ckpt["remaining_s"]) == (20, None, None)
    _print_plan(plan_sweep(cfg, "killed.jsonl"), False)
    line = capsys.readouterr().out.splitlines()[1]
    assert "resumes at update 20 in stage 'train' (" in line
    assert "%" not in line and "to go" not in line

    loaded = _spy_on_loads(monkeypatch)
    resumed = _rows(run_sweep(cfg, "killed.jsonl", progress=False)["results"])
    assert ck.Position(0, "train", 20, None) in loaded  # it resumed, not restarted
    _assert_same_rows(resumed, clean)
