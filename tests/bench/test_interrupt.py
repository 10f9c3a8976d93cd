"""Ctrl-C on ``ckil bench --workers 2`` stops the sweep and its workers now, not when the
workers' tasks end."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ckil.bench.store import read_rows

HERE = Path(__file__).parent
SRC = Path(__file__).resolve().parents[2] / "src"


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_sigint_stops_the_sweep_and_its_workers(bench_env):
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
            workers = [c for c in _children(proc.pid) if _alive(c)]
            if len(workers) >= 2 and (bench_env / "r.jsonl.checkpoints").is_dir():
                break
            time.sleep(0.2)
        assert proc.poll() is None and len(workers) >= 2, "the sweep never started its workers"
        time.sleep(2.0)  # let the workers get into their (100-million-update) tasks
        os.kill(proc.pid, signal.SIGINT)  # the driver only, as `kill -INT` would
        rc = proc.wait(timeout=120)  # before the fix: blocked until the tasks ended
        err = proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        proc.stderr.close()
    assert rc == 130 and "ckil: interrupted" in err
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "workers outlived the interrupted sweep"
    sweep = [r for r in read_rows(results) if r["type"] == "sweep"]
    assert sweep and sweep[-1]["interrupted"] is True
