"""``ckil bench`` and ``ckil report`` from the command line, end to end on small sweeps."""

import json
from pathlib import Path

import numpy as np
import pytest

from ckil.bench.config import expand_runs, load_config
from ckil.bench.store import read_rows
from ckil.cli import main
from ckil.policies import load_policy

HERE = Path(__file__).parent
RUN_KEYS = {
    "run_id",
    "config_hash",
    "seeds",
    "versions",
    "train_wall_s",
    "eval",
    "policy_path",
    "episodes",
    "n_transitions",
    "algo_config",
    "metrics",
    "status",
}


def _runs(path):
    return [r for r in read_rows(path) if r["type"] == "run"]


def test_quick_profile_then_report(bench_env, capsys):
    assert main(["bench", "--profile", "quick", "--results", "q.jsonl", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "4 runs done (0 failed)" in out
    runs = _runs("q.jsonl")
    assert len(runs) == 4 and all(r["status"] == "ok" for r in runs)
    for r in runs:
        assert RUN_KEYS <= set(r)
        assert r["versions"]["ckil"] and r["versions"]["torch"]
        # which CPU kernels trained it (rows of two machines differ by float rounding)
        import torch

        assert r["versions"]["cpu"].endswith(" " + torch.backends.cpu.get_cpu_capability())
        assert len(r["eval"]["returns"]) == 20 == r["eval"]["n_episodes"]
        assert r["eval"]["mean"] == pytest.approx(np.mean(r["eval"]["returns"]))
        assert len(r["episodes"]) == r["tau"]
        pol = load_policy(Path("q.jsonl").parent / r["policy_path"])
        assert pol.algo == "bc"
    # A second run of the same command has nothing left to do.
    assert main(["bench", "--profile", "quick", "--results", "q.jsonl", "--no-progress"]) == 0
    assert "0 runs done (0 failed), 4 already finished" in capsys.readouterr().out
    assert len(_runs("q.jsonl")) == 4
    assert main(["report", "q.jsonl", "--out", "rep"]) == 0
    md = Path("rep/report.md").read_text()  # the generic report: one section per experiment
    assert "## Experiments" in md and "### figure1: CartPole-v1 (normal)" in md
    assert "| bc | 1 |" in md and "## Headline" not in md
    assert Path("rep/figure1_cartpole.png").stat().st_size > 10_000
    # The paper's layout is a template any results file can be reported in.
    assert main(["report", "q.jsonl", "--out", "rep2", "--template", "paper"]) == 0
    md = Path("rep2/report.md").read_text()
    assert "## Headline" in md and "| CartPole-v1 | figure1 | bc | 1 |" in md
    assert main(["report", "q.jsonl", "--out", "rep3", "--sections", "experiments,nope"]) == 2
    assert "unknown report section 'nope'" in capsys.readouterr().err


def test_tiny_sweep_covers_every_report_section(bench_env, capsys):
    cfg_path = HERE / "tiny.toml"
    assert main(["bench", "--config", str(cfg_path), "--results", "t.jsonl", "--no-progress"]) == 0
    assert "not_yet_registered" in capsys.readouterr().err  # the logged skip notice
    runs = _runs("t.jsonl")
    expected = {s.run_id for s in expand_runs(load_config(cfg_path))}
    assert {r["run_id"] for r in runs} == expected and len(runs) == len(expected)
    # Every algorithm of a repeat saw the same episodes; repeats saw different ones.
    f1 = [r for r in runs if r["experiment"] == "figure1"]
    by_cell: dict = {}
    for r in f1:
        by_cell.setdefault((r["tau"], r["repeat"]), set()).add(tuple(r["episodes"]))
    assert all(len(v) == 1 for v in by_cell.values())
    # Same config and seeds: bc and bc-copy must agree exactly.
    for tau, rep in by_cell:
        a, b = (
            next(r for r in f1 if (r["tau"], r["repeat"], r["label"]) == (tau, rep, lab))
            for lab in ("bc", "bc-copy")
        )
        assert a["eval"]["returns"] == b["eval"]["returns"]
    sub = [r for r in runs if r["experiment"] == "figure1_sub2"]
    assert sub and all(r["n_transitions"] < r["data_steps"] for r in sub)
    mc = [r for r in runs if r["env_id"] == "MountainCar-v0"]
    assert mc and all(r["metrics"]["kl"] > 0 for r in mc)
    ss = [r for r in runs if r["variant"] == "start_shift"]
    assert ss and all(r["env_id"] == "LunarLander-v3" for r in ss)
    refs = [r for r in read_rows("t.jsonl") if r["type"] == "reference"]
    assert {(r["env_id"], r["variant"]) for r in refs} >= {
        ("CartPole-v1", "normal"),
        ("LunarLander-v3", "start_shift"),
    }

    assert main(["report", "t.jsonl", "--out", "rep", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    figures = set(res["figures"])
    stats_figures = {f for f in figures if f.startswith("stats_")}
    assert figures - stats_figures == {
        "figure1_cartpole.png",
        "figure1_sub2_cartpole.png",
        "figure2_mountaincar.png",
        "table2_lunarlander_start_shift.png",
        "ablation_lr_cartpole.png",
    }
    assert {"stats_t_figure1_aggregate.png", "stats_t_figure1_profiles.png"} <= stats_figures
    assert all(Path("rep", f).stat().st_size > 5_000 for f in stats_figures)
    md = Path("rep/report.md").read_text()
    for section in (
        "## Figure 1 style",
        "## Figure 2 style",
        "## Table 2",
        "## Ablations",
        "## Versions",
        "## Statistics",
        "## Explain the paper",
    ):
        assert section in md
    assert "| bc lr=0.001 | 1 |" in md and "| bc lr=0.01 | 1 |" in md


def test_cli_errors_are_one_line(bench_env, capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nrepeats = -1\n[[experiments]]\nname = "e"\nenvs = ["CartPole-v1"]\nalgorithms = ["bc"]\n'
    )
    assert main(["bench", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"ckil: error: {bad}: repeats must be >= 1, got -1"
    assert main(["bench", "--profile", "nope"]) == 2
    assert "unknown profile 'nope'" in capsys.readouterr().err
    assert main(["report", "missing.jsonl"]) == 2
    assert "results file not found" in capsys.readouterr().err


def test_only_runs_a_slice_and_the_whole_sweep_resumes_from_it(bench_env, capsys):
    cfg = str(HERE / "tiny.toml")
    args = ["bench", "--config", cfg, "--results", "s.jsonl", "--no-progress"]
    assert main([*args, "--only", "experiment=figure1", "--only", "label=bc-copy"]) == 0
    part = _runs("s.jsonl")
    assert {(r["experiment"], r["label"]) for r in part} == {("figure1", "bc-copy")}
    assert len(part) == 4  # 2 taus x 2 repeats
    sweep = [r for r in read_rows("s.jsonl") if r["type"] == "sweep"][-1]
    assert sweep["only"] == {"experiment": ["figure1"], "label": ["bc-copy"]}
    # the slice records the WHOLE sweep's plan, so the report can list what never ran
    specs = expand_runs(load_config(cfg))
    total = len(specs)
    plan = [dict(zip(sweep["plan"]["fields"], c, strict=True)) for c in sweep["plan"]["cells"]]
    assert sum(c["repeats"] for c in plan) == total
    assert {(c["experiment"], c["env_id"], c["tau"], c["label"]) for c in plan} == {
        (r.experiment, r.env_id, r.tau, r.label) for r in specs
    }
    assert main(["report", "s.jsonl", "--out", "rep"]) == 0
    md = Path("rep/report.md").read_text()
    n_cells = len(plan)
    assert f"4 of {total} planned runs finished" in md
    assert (
        f"of {n_cells} planned cells (experiment × data × environment × τ × method), 2 have" in md
    )
    assert f"0 are started but short, and {n_cells - 2} are not started" in md
    not_started = md.split("Planned cells not started yet", 1)[1].split("</details>", 1)[0]
    assert "| figure2 | full | bc | MountainCar-v0: 1 |" in not_started
    assert "| figure1 | full | bc | CartPole-v1: 1, 2 |" in not_started
    assert "bc-copy" not in not_started  # both of its cells are finished
    capsys.readouterr()
    assert main(args) == 0  # the whole sweep keeps the slice's rows and does the rest
    assert f"{total - 4} runs done (0 failed), 4 already finished" in capsys.readouterr().out
    assert len(_runs("s.jsonl")) == total
    assert main(["report", "s.jsonl", "--out", "rep"]) == 0
    md = Path("rep/report.md").read_text()
    assert f"{total} of {total} planned runs finished (100.0 %)" in md
    assert "not started yet" not in md
    assert main([*args, "--only", "label=nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("ckil: error: --only label=nope matches no run")


def test_bench_dry_run_prints_the_plan_and_writes_nothing(bench_env, capsys):
    args = ["bench", "--profile", "quick", "--results", "q.jsonl", "--dry-run"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "4 runs selected, 0 already in q.jsonl, 4 to do in" in out
    assert "dry run: nothing trained or written" in out
    assert "   1. figure1 CartPole-v1 tau=1 " in out
    assert list(bench_env.iterdir()) == []
    assert main([*args, "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["runs_todo"] == 4 == sum(len(t["run_ids"]) for t in plan["tasks"])
    # A task whose checkpoint cannot be read still goes first, and says so.
    from ckil.bench.config import load_profile
    from ckil.bench.runner import checkpoint_folder, group_runs, task_checkpoint

    last = group_runs(expand_runs(load_profile("quick"), []))[-1]
    garbage = task_checkpoint(last, checkpoint_folder("q.jsonl"))
    garbage.parent.mkdir()
    garbage.write_bytes(b"not a checkpoint")
    assert main(args) == 0
    first = capsys.readouterr().out.splitlines()[1]
    assert first.startswith("   1. ") and "resumes at an unreadable checkpoint" in first
    garbage.unlink()
    garbage.parent.rmdir()
    assert main(["bench", "--profile", "quick", "--results", "q.jsonl", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(args) == 0
    assert "4 already in q.jsonl, 0 to do in 0 task(s)" in capsys.readouterr().out
