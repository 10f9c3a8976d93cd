"""The results store never loses a finished row, never touches a file that is not its own,
and is locked against a second writer (issue: reliability, items 1 and 3)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ckil.bench.store import ResultsStore, read_rows, scan_results
from ckil.cli import main
from ckil.errors import FormatError, LockError

HERE = Path(__file__).parent
SRC = Path(__file__).resolve().parents[2] / "src"


def _run(run_id: str, **extra) -> dict:
    row = {
        "schema": 1,
        "type": "run",
        "run_id": run_id,
        "status": "failed",
        "error": "x",
        "experiment": "e",
        "env_id": "CartPole-v1",
        "variant": "normal",
        "tau": 1,
        "repeat": 0,
        "label": "bc",
        "algorithm": "bc",
        "pool": {},
        "subsample": {"stride": 1, "offset": 0},
    }
    row.update(extra)
    return row


def _lines(*rows: dict) -> str:
    return "".join(json.dumps(r) + "\n" for r in rows)


def test_new_file_gets_a_header_and_rows_round_trip(tmp_path):
    p = tmp_path / "r.jsonl"
    with ResultsStore(p) as store:
        store.append(_run("a"))
    first = json.loads(p.read_text().splitlines()[0])
    assert first["type"] == "header" and first["format"] == "ckil-results"
    assert [r["run_id"] for r in read_rows(p)] == ["a"]
    assert ResultsStore(p).finished("a")


def test_complete_last_row_without_newline_is_kept_and_completed(tmp_path):
    # The reported defect: such a row was counted as finished and then cut off.
    p = tmp_path / "r.jsonl"
    p.write_text(_lines(_run("a")) + json.dumps(_run("b")))
    assert [r["run_id"] for r in read_rows(p)] == ["a", "b"]
    store = ResultsStore(p)
    assert store.finished("b")
    store.open()
    store.append(_run("c"))
    store.close()
    assert [r["run_id"] for r in read_rows(p)] == ["a", "b", "c"]
    assert p.read_text().endswith("\n") and p.read_text().count("\n") == 3


def test_partial_last_line_is_dropped_and_reported(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text(_lines(_run("a")) + '{"schema": 1, "type": "run", "run_')
    notices: list[str] = []
    assert [r["run_id"] for r in read_rows(p, notices)] == ["a"]
    assert len(notices) == 1 and "incomplete last line" in notices[0]
    logged: list[str] = []
    with ResultsStore(p).open(log=logged.append) as store:
        assert not store.finished("b")
        store.append(_run("b"))
    assert len(logged) == 1 and "dropped an incomplete last line" in logged[0]
    assert [r["run_id"] for r in read_rows(p)] == ["a", "b"]


@pytest.mark.parametrize(
    "content",
    [b"my notes", b"my notes\nmore notes\n", b'{"a": 1}\n', b"[1, 2]", b"\xff\xfe\x00"],
)
def test_foreign_file_is_refused_and_left_untouched(tmp_path, content):
    p = tmp_path / "notes.txt"
    p.write_bytes(content)
    with pytest.raises(FormatError, match="is not a ckil results file"):
        ResultsStore(p).open()
    with pytest.raises(FormatError, match="is not a ckil results file"):
        read_rows(p)
    assert p.read_bytes() == content
    assert not (tmp_path / "notes.txt.lock").exists()


def test_bench_cli_refuses_notes_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    code = main(
        ["bench", "--config", str(HERE / "resume.toml"), "--results", str(notes), "--no-progress"]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("ckil: error: ") and err.count("\n") == 1
    assert "not a ckil results file" in err
    assert notes.read_text() == "my notes"


def test_bench_cli_refuses_results_equal_to_config(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text((HERE / "resume.toml").read_text())
    before = cfg.read_bytes()
    assert main(["bench", "--config", str(cfg), "--results", str(cfg), "--no-progress"]) == 2
    assert "ckil: error:" in capsys.readouterr().err
    assert cfg.read_bytes() == before


def test_header_less_files_of_ckil_rows_still_load(tmp_path):
    # Results written before the header existed (docs/results/*.jsonl).
    p = tmp_path / "old.jsonl"
    p.write_text(_lines(_run("a"), _run("b")))
    assert not scan_results(p).has_header
    with ResultsStore(p) as store:
        assert store.finished("a")
        store.append(_run("c"))
    assert [r["run_id"] for r in read_rows(p)] == ["a", "b", "c"]
    committed = Path(__file__).resolve().parents[2] / "docs" / "results" / "paper_reduced.jsonl"
    if committed.exists():
        assert any(r["type"] == "run" for r in read_rows(committed))


@pytest.mark.parametrize(
    ("row", "problem"),
    [
        ({k: v for k, v in _run("a").items() if k != "env_id"}, "without field"),
        (_run("a", tau="1"), "wrong type"),
        (_run("a", status="ok"), "without a valid 'eval'"),
        (_run("a", status="maybe"), "status"),
        (_run("a", schema=99), "schema"),
        (
            {"type": "reference", "run_id": "r", "env_id": "x", "variant": "normal", "pool": {}},
            "level",
        ),
    ],
)
def test_rows_with_missing_or_wrong_fields_are_one_line_errors(tmp_path, row, problem):
    p = tmp_path / "r.jsonl"
    p.write_text(_lines(_run("ok")) + _lines(row) + _lines(_run("ok2")))
    with pytest.raises(FormatError, match=f"line 2 .*{problem}"):
        read_rows(p)


def test_report_of_a_row_with_missing_fields_is_a_cli_error(tmp_path, capsys):
    p = tmp_path / "r.jsonl"
    p.write_text(_lines(_run("ok"), {"schema": 1, "type": "run", "run_id": "x"}))
    assert main(["report", str(p), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ckil: error:") and "line 2" in err and err.count("\n") == 1


def test_second_writer_is_refused_with_the_holders_pid(tmp_path):
    p = tmp_path / "r.jsonl"
    code = (
        "import sys, time\n"
        "from ckil.bench.store import ResultsStore\n"
        "s = ResultsStore(sys.argv[1]).open()\n"
        "print('locked', flush=True)\n"
        "time.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(p)], env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
        with pytest.raises(LockError, match=f"in use by PID {proc.pid} on "):
            ResultsStore(p).open()
    finally:
        proc.kill()
        proc.wait(timeout=30)
    # The holder died: the lock went with it, and the next writer gets the file.
    deadline = time.time() + 30
    while True:
        try:
            ResultsStore(p).open().close()
            break
        except LockError:
            assert time.time() < deadline, "the lock of a dead process was not released"
            time.sleep(0.1)


def test_lock_is_released_when_the_sweep_fails(tmp_path):
    from ckil.bench.config import parse_config
    from ckil.bench.runner import run_sweep
    from ckil.errors import CkilError

    cfg = parse_config(
        {
            "name": "t",
            "repeats": 1,
            "taus": [1],
            "algorithms": ["bc"],
            "pool": {"expert": "no-such-expert", "size": 2},
            "experiments": [{"name": "e", "envs": ["CartPole-v1"]}],
        }
    )
    p = tmp_path / "r.jsonl"
    for _ in range(2):  # the second call would hit our own lock if the first leaked it
        with pytest.raises(CkilError) as info:
            run_sweep(cfg, p, progress=False, cache=str(tmp_path / "c"))
        assert not isinstance(info.value, LockError)


def test_two_concurrent_sweeps_never_duplicate_runs(bench_env):
    """Two `ckil bench` processes on one results file: while the first runs, the second
    refuses with one line naming the holder's PID and runs nothing; every row in the file
    comes from the first; the first's death releases the lock."""
    env = {
        **os.environ,
        "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OMP_NUM_THREADS": "1",
    }
    results = bench_env / "r.jsonl"
    # The resume test's sweep with long runs, so that the first sweep is surely still running
    # (and holding the lock) when the second one starts; it is killed afterwards.
    cfg = bench_env / "long.toml"
    cfg.write_text((HERE / "resume.toml").read_text().replace("steps = 300", "steps = 200000"))
    assert "steps = 200000" in cfg.read_text()
    cmd = [
        sys.executable,
        "-m",
        "ckil",
        "bench",
        "--config",
        str(cfg),
        "--results",
        str(results),
        "--no-progress",
    ]
    first = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        deadline = time.time() + 120
        while not (bench_env / "r.jsonl.lock.pid").exists():
            assert first.poll() is None, first.stderr.read() if first.stderr else ""
            assert time.time() < deadline
            time.sleep(0.05)
        second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert first.poll() is None, "the first sweep ended early; the test proves nothing"
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
        first.wait(timeout=60)
        if first.stderr:
            first.stderr.close()
    assert second.returncode == 2, second.stdout + second.stderr
    assert second.stderr.count("\n") == 1 and f"in use by PID {first.pid}" in second.stderr
    rows = read_rows(results)
    assert all(r.get("pid", first.pid) == first.pid for r in rows if r["type"] == "run")
    ids = [r["run_id"] for r in rows if r["type"] == "run"]
    assert len(ids) == len(set(ids))
    ResultsStore(results).open().close()  # the killed holder's lock is gone
