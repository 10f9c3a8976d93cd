"""The report's per-experiment wall-time table (issue 13: wall time of each experiment)."""

from ckil.bench.report import _experiment_times


def _row(exp: str, run_s: float, eval_s: float, at: str, algo: str = "bc") -> dict:
    return {
        "experiment": exp,
        "algorithm": algo,
        "run_wall_s": run_s,
        "eval_wall_s": eval_s,
        "finished_at": at,
    }


def test_experiment_times_sum_worker_seconds_and_order_by_first_row():
    rows = [
        _row("b", 10.0, 4.0, "2026-12-13T10:00:05+0000"),
        _row("a", 2.0, 1.0, "2026-12-13T10:00:09+0000"),
        _row("b", 30.0, 6.0, "2026-12-13T10:00:07+0000"),
        {"experiment": "c", "status": "failed"},  # a row without timings is not counted
    ]
    lines = _experiment_times(rows)
    split = lines.index("### Wall time per algorithm")
    table = [
        ln for ln in lines[:split] if ln.startswith("| ") and not ln.startswith("| experiment")
    ]
    assert table == [
        "| b | 2 | 40 | 10 | 20.0 | 2026-12-13T10:00:05+0000 | 2026-12-13T10:00:07+0000 |",
        "| a | 1 | 2 | 1 | 2.0 | 2026-12-13T10:00:09+0000 | 2026-12-13T10:00:09+0000 |",
    ]
    assert _experiment_times([{"experiment": "c"}]) == []


def test_algorithm_times_split_training_from_evaluation_over_experiments():
    rows = [
        _row("figure1", 10.0, 4.0, "2026-12-13T10:00:05+0000", algo="edm"),
        _row("table2", 30.0, 6.0, "2026-12-13T10:00:07+0000", algo="edm"),
        _row("figure1", 3.0, 1.0, "2026-12-13T10:00:09+0000", algo="bc"),
    ]
    lines = _experiment_times(rows)
    split = lines.index("### Wall time per algorithm")
    table = [ln for ln in lines[split:] if ln.startswith("| ") and not ln.startswith("| algorithm")]
    # edm: 40 s over 2 runs, of which 10 s evaluation -> 15.0 training and 5.0 evaluation per run.
    assert table == ["| bc | 1 | 3 | 2.0 | 1.0 |", "| edm | 2 | 40 | 15.0 | 5.0 |"]


def test_source_hash_is_stable_and_follows_the_source(tmp_path, monkeypatch):
    import ckil
    from ckil.bench import runner

    h = runner.source_hash()
    assert len(h) == 12 and h == runner.source_hash()
    assert runner.versions()["ckil_source"] == h
    # A copy of the package with one byte changed hashes differently.
    import shutil
    from pathlib import Path

    src = Path(ckil.__file__).parent
    dst = tmp_path / "ckil"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(ckil, "__file__", str(dst / "__init__.py"))
    runner.source_hash.cache_clear()
    try:
        assert runner.source_hash() == h
        f = dst / "bench" / "stats.py"
        f.write_text(f.read_text() + "\n# edited\n")
        runner.source_hash.cache_clear()
        assert runner.source_hash() != h
    finally:
        runner.source_hash.cache_clear()


def _cell_row(tau: int, train_s: float, at: str, n: int = 500, steps: int = 1000, **kw) -> dict:
    row = {
        "experiment": "figure1",
        "env_id": "CartPole-v1",
        "variant": "normal",
        "tau": tau,
        "label": "valuedice",
        "status": "ok",
        "train_wall_s": train_s,
        "n_transitions": n,
        "algo_config": {"steps": steps},
        "finished_at": at,
    }
    row.update(kw)
    return row


def test_longest_cells_sum_training_over_a_cells_runs_and_keep_only_long_ones():
    from ckil.bench.report import LONG_CELL_S, _longest_cells

    half = LONG_CELL_S / 2
    rows = [
        # tau=3: two runs whose shares sum to exactly the threshold -> listed; it landed last.
        _cell_row(3, half, "2026-12-13T12:00:00+0000", n=1400),
        _cell_row(3, half, "2026-12-13T12:00:01+0000", n=1600),
        # tau=1: one long run, landed first.
        _cell_row(1, 3000.0, "2026-12-13T11:00:00+0000", steps=2000),
        # tau=7: just short of the threshold -> left out.
        _cell_row(7, LONG_CELL_S - 1.0, "2026-12-13T10:00:00+0000"),
        # a failed row does not count towards its cell.
        _cell_row(7, 10.0, "2026-12-13T10:00:00+0000", status="failed"),
    ]
    table = [ln for ln in _longest_cells(rows) if ln.startswith("| 2026")]
    assert table == [
        "| 2026-12-13T11:00:00+0000 | figure1 | CartPole-v1 | 1 | valuedice | 1 | 500 | 2,000 "
        "| 3000 | 1500.0 |",
        "| 2026-12-13T12:00:01+0000 | figure1 | CartPole-v1 | 3 | valuedice | 2 | 1,400–1,600 "
        f"| 1,000 | {LONG_CELL_S:.0f} | {LONG_CELL_S:.1f} |",
    ]
    assert _longest_cells(rows[3:]) == []


def test_longest_cells_say_so_when_a_cells_runs_had_different_budgets():
    from ckil.bench.report import _longest_cells

    rows = [
        _cell_row(1, 1000.0, "2026-12-13T11:00:00+0000", steps=1000),
        _cell_row(1, 1000.0, "2026-12-13T11:00:01+0000", steps=2000, variant="start_shift"),
        _cell_row(1, 1000.0, "2026-12-13T11:00:02+0000", steps=3000, variant="start_shift"),
    ]
    table = [ln for ln in _longest_cells(rows) if ln.startswith("| 2026")]
    # The normal cell (1000 s) is short; the start_shift one mixes budgets: no per-update cost.
    assert table == [
        "| 2026-12-13T11:00:02+0000 | figure1 | CartPole-v1 (start_shift) | 1 | valuedice | 2 "
        "| 500 | - | 2000 | - |"
    ]


def test_sweep_log_lists_every_invocation_in_start_order_with_its_filters():
    from ckil.bench.report import _sweep_log

    sweeps = [
        {
            "started": "2026-12-14T19:18:00+0000",
            "wall_s": 8535.4,
            "runner": "processes",
            "workers": 2,
            "runs_done": 20,
            "interrupted": True,
            "only": {"experiment": ["figure1"], "algorithm": ["valuedice"], "tau": ["1", "3"]},
        },
        {
            "started": "2026-12-13T10:00:00+0000",
            "wall_s": 12.0,
            "runner": "inline",
            "workers": 1,
            "runs_done": 3,
            "interrupted": False,
            "only": None,
        },
    ]
    table = [ln for ln in _sweep_log(sweeps) if ln.startswith("| 2026")]
    assert table == [
        "| 2026-12-13T10:00:00+0000 | 12 | inline × 1 | 3 | no | - |",
        "| 2026-12-14T19:18:00+0000 | 8535 | processes × 2 | 20 | yes "
        "| algorithm=valuedice experiment=figure1 tau=1,3 |",
    ]
    assert _sweep_log([]) == []


def test_a_resumed_cell_is_charged_its_training_in_every_invocation():
    from ckil.bench.report import cells_cost

    def run(tau: int, run_s: float, train_s: float, eval_s: float, algo: str = "valuedice") -> dict:
        return {
            **_row("figure1", run_s, eval_s, "2026-12-13T10:00:05+0000", algo=algo),
            "env_id": "CartPole-v1",
            "variant": "normal",
            "label": algo,
            "tau": tau,
            "train_wall_s": train_s,
        }

    # Trained in one invocation: run_wall_s covers training, evaluation and bookkeeping.
    assert cells_cost([run(1, 12.0, 8.0, 3.0)]) == 12.0
    # Resumed: 2 s of training in the finishing invocation, 100 s recorded by the checkpoint.
    resumed = [run(3, 5.0, 102.0, 3.0), run(3, 5.0, 102.0, 3.0)]
    assert cells_cost(resumed) == 210.0
    # A batch split into two sub-models: the runs' mean share (6 s each) against their own
    # fits plus evaluation (2 s and 10 s). Per run the larger would charge 6 + 10 = 16; the
    # cell costs 12.
    split = [run(7, 6.0, 1.0, 1.0), run(7, 6.0, 9.0, 1.0)]
    assert cells_cost(split) == 12.0
    assert cells_cost([{"run_wall_s": 4.0}]) == 4.0  # rows without train_wall_s
    rows = [*resumed, run(1, 12.0, 8.0, 3.0, algo="bc")]
    lines = _experiment_times(rows)
    cut = lines.index("### Wall time per algorithm")
    assert [ln for ln in lines[:cut] if ln.startswith("| figure1")] == [
        "| figure1 | 3 | 222 | 9 | 74.0 | 2026-12-13T10:00:05+0000 | 2026-12-13T10:00:05+0000 |"
    ]
    assert [ln for ln in lines[cut:] if ln.startswith("| valuedice")] == [
        "| valuedice | 2 | 210 | 102.0 | 3.0 |"
    ]
