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
