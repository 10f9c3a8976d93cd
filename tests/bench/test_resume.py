"""Kill a sweep part-way with SIGKILL, rerun it, and check no run is lost or duplicated."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ckil.bench.config import expand_runs, load_config
from ckil.bench.store import read_rows

HERE = Path(__file__).parent
SRC = Path(__file__).resolve().parents[2] / "src"


def _cmd(results):
    return [
        sys.executable,
        "-m",
        "ckil",
        "bench",
        "--config",
        str(HERE / "resume.toml"),
        "--results",
        str(results),
        "--no-progress",
        # One run per task: batched, the four repeats of this single cell are one task whose
        # rows land together, and the kill could never fall between them.
        "--no-batch",
    ]


def _run_ids(path):
    return [r["run_id"] for r in read_rows(path) if r["type"] == "run"]


def test_killed_sweep_resumes_without_loss_or_duplicates(bench_env):
    env = {
        **os.environ,
        "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OMP_NUM_THREADS": "1",
    }
    results = bench_env / "r.jsonl"
    expected = [s.run_id for s in expand_runs(load_config(HERE / "resume.toml"))]
    proc = subprocess.Popen(
        _cmd(results),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if results.exists() and _run_ids(results):
                break
            time.sleep(0.02)
        assert proc.poll() is None, (
            f"the sweep ended before it could be killed: {proc.stderr.read()!r}"
        )
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    before = _run_ids(results)
    assert 1 <= len(before) < len(expected), "kill must land part-way"
    done = subprocess.run(_cmd(results), env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (
        f"{len(expected) - len(before)} runs done (0 failed), {len(before)} already finished"
        in done.stdout
    )
    after = _run_ids(results)
    assert sorted(after) == sorted(expected)  # none missing, none twice
    assert after[: len(before)] == before  # the finished rows were kept as they were
    rows = read_rows(results)
    assert [r["interrupted"] for r in rows if r["type"] == "sweep"] == [
        False
    ]  # SIGKILL writes nothing
    for r in rows:
        if r["type"] == "run":
            assert (results.parent / r["policy_path"]).exists()
