"""The Ray runner on a local Ray instance (slow to start: excluded from the default suite)."""

import pytest

ray = pytest.importorskip("ray")


@pytest.mark.ray
@pytest.mark.slow
def test_quick_profile_on_local_ray(bench_env, capsys):
    from ckil.bench.store import read_rows
    from ckil.cli import main

    assert (
        main(
            [
                "bench",
                "--profile",
                "quick",
                "--ray",
                "--workers",
                "2",
                "--results",
                "q.jsonl",
                "--no-progress",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "4 runs done (0 failed)" in out and "[ray," in out
    rows = read_rows("q.jsonl")
    runs = [r for r in rows if r["type"] == "run"]
    assert len(runs) == 4 and all(r["status"] == "ok" and r["torch_threads"] == 1 for r in runs)
    assert [r["runner"] for r in rows if r["type"] == "sweep"] == ["ray"]
