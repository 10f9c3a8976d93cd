"""Ctrl-C (SIGINT) or ``kill`` (SIGTERM) on ``ckil bench --workers 2`` stops the sweep and its
workers now, not when the workers' tasks end, and records the stop in the results file."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tests.procs import HAS_PROC, alive, children

from ckil.bench.store import read_rows

HERE = Path(__file__).parent
SRC = Path(__file__).resolve().parents[2] / "src"


@pytest.mark.slow
@pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")
@pytest.mark.parametrize(
    ("signum", "rc_expected", "message"),
    [(signal.SIGINT, 130, "ckil: interrupted"), (signal.SIGTERM, 143, "ckil: terminated")],
    ids=["sigint", "sigterm"],
)
def test_a_signal_stops_the_sweep_and_its_workers(bench_env, signum, rc_expected, message):
    env = {
        **os.environ,
        "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OMP_NUM_THREADS": "1",
    }
    results = bench_env / "r.jsonl"
    cmd = [sys.executable, "-m", "ckil", "bench", "--config", str(HERE / "interrupt.toml")]
    cmd += ["--results", str(results), "--no-progress", "--workers", "2"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers: list[int] = []
    try:
        # wait until both tasks are training: their checkpoint folder exists and the
        # driver has its worker processes
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            workers = [c for c in children(proc.pid) if alive(c)]
            if len(workers) >= 2 and (bench_env / "r.jsonl.checkpoints").is_dir():
                break
            time.sleep(0.2)
        assert proc.poll() is None and len(workers) >= 2, "the sweep never started its workers"
        time.sleep(2.0)  # let the workers get into their (100-million-update) tasks
        os.kill(proc.pid, signum)  # the driver only, as `kill -INT` / `kill` would
        rc = proc.wait(timeout=120)  # before the fix: blocked until the tasks ended
        err = proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in workers:
            if alive(w):
                os.kill(w, signal.SIGKILL)
        proc.stderr.close()
    assert rc == rc_expected and message in err, err
    deadline = time.time() + 30
    while time.time() < deadline and any(alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(alive(w) for w in workers), "workers outlived the interrupted sweep"
    sweep = [r for r in read_rows(results) if r["type"] == "sweep"]
    assert sweep and sweep[-1]["interrupted"] is True
