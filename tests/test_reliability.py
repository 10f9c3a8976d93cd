"""Regression tests of the reliability issue: every hostile or broken input is one line
(``ckil: error: ...``, exit 2), outputs never destroy inputs and are written atomically,
policies and pool caches are checked before they are trusted, and evaluation workers never
outlive their parent. Every hostile file is built here, by the test."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ckil.cli import main
from ckil.data import Dataset, Episode, load_dataset, save_dataset
from ckil.errors import CkilError, DataError, FormatError, IntegrityError, OutputError
from ckil.policies import MLPPolicy, TabularPolicy, load_policy
from tests.procs import HAS_PROC, alive, children

SRC = Path(__file__).resolve().parents[1] / "src"


def cli_error(capsys, *argv: str) -> str:
    """Run the CLI; it must fail with exactly one ``ckil: error:`` line and exit code 2."""
    code = main(list(argv))
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("ckil: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def demo(tmp_path, toy_dataset):
    return save_dataset(toy_dataset, tmp_path / "d.npz")


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, arrays: dict, allow_pickle: bool = False) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in arrays.items():
            with zf.open(f"{k}.npy", "w") as f:
                np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=allow_pickle)
    return path


def _with(path: Path, out: Path, **changes) -> Path:
    a = _arrays(path)
    for k, v in changes.items():
        if v is None:
            a.pop(k)
        else:
            a[k] = v
    return _write_npz(out, a)


def _meta(path: Path, **changes) -> np.ndarray:
    m = json.loads(str(_arrays(path)["metadata"]))
    m.update(changes)
    for k, v in list(m.items()):
        if v is ...:
            del m[k]
    return np.array(json.dumps(m))


# ---------------------------------------------------------------------- bad datasets
def test_empty_and_truncated_npz(tmp_path, demo, capsys):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(demo.read_bytes()[: demo.stat().st_size // 2])
    for f in (empty, cut):
        with pytest.raises(FormatError):
            load_dataset(f)
        assert str(f) in cli_error(capsys, "info", str(f))


@pytest.mark.parametrize("flag", [0x01, 0x20])  # "encrypted", "compressed patched data"
def test_corrupt_zip_flags_are_format_errors(tmp_path, demo, flag):
    blob = bytearray(demo.read_bytes())
    assert blob[:4] == b"PK\x03\x04"
    blob[6] |= flag  # general-purpose flags of the first member's local header
    for i in range(len(blob) - 4):  # ... and of its central-directory entry
        if blob[i : i + 4] == b"PK\x01\x02":
            blob[i + 8] |= flag
            break
    bad = tmp_path / "flags.npz"
    bad.write_bytes(bytes(blob))
    with pytest.raises(FormatError):
        load_dataset(bad)


def test_garbage_file_is_not_a_ckil_dataset_and_no_allow_pickle_advice(tmp_path, capsys):
    g = tmp_path / "g.npz"
    g.write_bytes(b"\x80\x04garbage that numpy would take for a pickle")
    line = cli_error(capsys, "info", str(g))
    assert "is not a ckil" in line and "allow_pickle" not in line
    with pytest.raises(FormatError, match="not a ckil"):
        load_dataset(g)


def test_pickled_object_array_is_refused_without_unpickling(tmp_path, demo, capsys):
    obj = np.empty(1, dtype=object)
    obj[0] = {"evil": True}
    bad = _write_npz(tmp_path / "p.npz", {**_arrays(demo), "actions": obj}, allow_pickle=True)
    line = cli_error(capsys, "info", str(bad))
    assert "object (pickled) array" in line and "allow_pickle" not in line


def test_flags_shorter_than_the_episodes(tmp_path, demo, capsys):
    for key in ("terminated", "truncated"):
        bad = _with(demo, tmp_path / f"{key}.npz", **{key: np.array([True])})
        assert f"'{key}' has shape (1,); expected (3,)" in cli_error(capsys, "info", str(bad))


@pytest.mark.parametrize(
    ("meta", "message"),
    [
        ({"n_actions": ...}, "'n_actions' must be an integer"),
        ({"n_actions": "3"}, "'n_actions' must be an integer"),
        ({"n_actions": 2.5}, "'n_actions' must be an integer"),
        ({"n_actions": True}, "'n_actions' must be an integer"),
        ({"n_actions": 10**12}, "outside [1, 65536]"),
        ({"env_id": 5}, "'env_id' must be a string"),
    ],
)
def test_bad_metadata(tmp_path, demo, capsys, meta, message):
    bad = _with(demo, tmp_path / "m.npz", metadata=_meta(demo, **meta))
    assert message in cli_error(capsys, "info", str(bad))


def test_metadata_that_is_not_a_json_object(tmp_path, demo, capsys):
    for i, m in enumerate(("[1, 2]", "{not json", "3")):
        bad = _with(demo, tmp_path / f"m{i}.npz", metadata=np.array(m))
        assert "'metadata'" in cli_error(capsys, "info", str(bad))


def test_npy_header_claiming_2_to_the_33_rows_allocates_nothing(tmp_path, demo, capsys):
    bad = tmp_path / "huge.npz"
    a = _arrays(demo)
    with zipfile.ZipFile(bad, "w") as zf:
        for k, v in a.items():
            with zf.open(f"{k}.npy", "w") as f:
                if k == "observations":
                    hdr = {"descr": "<f8", "fortran_order": False, "shape": (2**33, 2)}
                    np.lib.format.write_array_header_1_0(f, hdr)
                    f.write(v.tobytes())
                else:
                    np.lib.format.write_array(f, v)
    line = cli_error(capsys, "info", str(bad))
    assert "claims shape (8589934592, 2)" in line


def test_n_actions_of_10_to_the_12_in_the_api():
    ep = Episode(np.zeros((3, 2)), np.zeros(2, np.int64))
    with pytest.raises(DataError, match="n_actions must be >= 1 and <= 65536"):
        Dataset((ep,), 10**12)


# ---------------------------------------------------------------------- bad policies
@pytest.fixture
def mlp_file(tmp_path):
    pol = MLPPolicy(4, 2, (8,), obs_mean=np.zeros(4), obs_std=np.ones(4))
    return pol.save(tmp_path / "p.safetensors")


def _rewrite_header(path: Path, out: Path, edit) -> Path:
    from safetensors.torch import load_file, save_file

    from ckil.policies import _data_section

    tensors = load_file(str(path))
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()["ckil"])
    edit(header)
    save_file(tensors, str(out), metadata={"ckil": json.dumps(header)})
    assert _data_section(out.read_bytes()) == _data_section(path.read_bytes())
    return out


def test_policy_header_without_policy(tmp_path, mlp_file, capsys):
    bad = _rewrite_header(mlp_file, tmp_path / "b.safetensors", lambda h: h.pop("policy"))
    line = cli_error(capsys, "evaluate", "--policy", str(bad), "--env", "cartpole")
    assert "no 'policy' object" in line


def test_header_claiming_a_huge_hidden_layer_is_refused_from_the_shapes(tmp_path, mlp_file, capsys):
    def edit(h):
        h["policy"]["hidden"] = [200_000_000]

    bad = _rewrite_header(mlp_file, tmp_path / "big.safetensors", edit)
    assert bad.stat().st_size < 20_000
    line = cli_error(capsys, "evaluate", "--policy", str(bad), "--env", "cartpole")
    assert "header says hidden = [200000000] but the tensors give [8]" in line


def test_architecture_caps(tmp_path):
    from ckil.policies import MAX_WIDTH

    wide = MLPPolicy(1, 2, (MAX_WIDTH + 1,)).save(tmp_path / "w.safetensors")
    with pytest.raises(FormatError, match="outside"):
        load_policy(wide)


def test_flipped_weight_bytes_fail_the_checksum(tmp_path, mlp_file, capsys):
    blob = bytearray(mlp_file.read_bytes())
    blob[-5] ^= 0x01  # a bit of the last tensor's data
    bad = tmp_path / "flip.safetensors"
    bad.write_bytes(bytes(blob))
    with pytest.raises(IntegrityError, match="SHA-256"):
        load_policy(bad)
    assert "checksum" in cli_error(capsys, "evaluate", "--policy", str(bad), "--env", "cartpole")


def test_nan_weights_and_non_positive_std_are_refused(tmp_path):
    import torch

    pol = MLPPolicy(4, 2, (8,))
    with torch.no_grad():
        pol.net[0].weight[0, 0] = float("nan")
    with pytest.raises(IntegrityError, match="NaN or infinite"):
        load_policy(pol.save(tmp_path / "nan.safetensors"))
    for std in (0.0, -1.0):
        p = MLPPolicy(4, 2, (8,), obs_std=np.array([1.0, std, 1.0, 1.0]))
        with pytest.raises(IntegrityError, match="obs_std must be positive"):
            load_policy(p.save(tmp_path / "std.safetensors"))


def test_tabular_rows_must_be_probabilities(tmp_path):
    from ckil.envs.grid import GridDiscretizer

    grid = GridDiscretizer((0.0,), (1.0,), (2,))
    ok = TabularPolicy(np.array([[0.5, 0.5], [1.0, 0.0]]), grid)
    back = load_policy(ok.save(tmp_path / "t.safetensors"))
    assert np.allclose(back.table, ok.table)
    bad = TabularPolicy(np.array([[0.7, 0.7], [1.0, 0.0]]), grid)
    with pytest.raises(IntegrityError, match="probability vectors"):
        load_policy(bad.save(tmp_path / "b.safetensors"))


def test_version_1_files_without_a_checksum_still_load_but_are_checked(tmp_path, mlp_file):
    def v1(h):
        h["format_version"] = 1
        h.pop("tensors_sha256")

    old = _rewrite_header(mlp_file, tmp_path / "v1.safetensors", v1)
    x = np.zeros((3, 4))
    assert np.array_equal(load_policy(old).predict(x), load_policy(mlp_file).predict(x))

    def v2_without_hash(h):
        h.pop("tensors_sha256")

    bad = _rewrite_header(mlp_file, tmp_path / "v2.safetensors", v2_without_hash)
    with pytest.raises(FormatError, match="needs a 'tensors_sha256'"):
        load_policy(bad)


def test_shipped_zoo_experts_load_with_their_checks():
    from ckil.experts.zoo import zoo_file
    from ckil.policies import read_policy_header

    for env in ("CartPole-v1", "Acrobot-v1", "LunarLander-v3"):
        assert load_policy(zoo_file(env)).n_actions >= 2
        assert len(read_policy_header(zoo_file(env))["tensors_sha256"]) == 64


# ------------------------------------------------------------------------ arguments
def test_negative_seeds_and_zero_workers(tmp_path, capsys):
    out = str(tmp_path / "d.npz")
    line = cli_error(capsys, "collect", "--env", "cartpole", "--seed", "-1", "--out", out)
    assert "--seed: must be >= 0, got -1" in line
    line = cli_error(
        capsys, "evaluate", "--expert", "heuristic", "--env", "cartpole", "--seed", "-1"
    )
    assert "--seed: must be >= 0" in line
    line = cli_error(
        capsys, "evaluate", "--expert", "heuristic", "--env", "cartpole", "--workers", "0"
    )
    assert "--workers: must be >= 1, got 0" in line
    from ckil.evaluation import evaluate
    from ckil.experts import get_expert

    with pytest.raises(CkilError, match="n_workers must be >= 1"):
        evaluate(get_expert("heuristic", "CartPole-v1"), "CartPole-v1", 2, n_workers=0)
    with pytest.raises(CkilError, match="seed must be >= 0"):
        evaluate(get_expert("heuristic", "CartPole-v1"), "CartPole-v1", 2, seed=-1)


@pytest.mark.parametrize("content", ["[1, 2]", '"steps"', "{not json", "3"])
def test_train_config_that_is_not_a_json_object(tmp_path, demo, capsys, content):
    cfg = tmp_path / "c.json"
    cfg.write_text(content)
    out = str(tmp_path / "p.safetensors")
    line = cli_error(
        capsys, "train", "--algo", "bc", "--data", str(demo), "--out", out, "--config", str(cfg)
    )
    assert str(cfg) in line


# -------------------------------------------------------------------------- outputs
def test_train_refuses_to_write_over_its_input(tmp_path, demo, capsys):
    before = demo.read_bytes()
    line = cli_error(capsys, "train", "--algo", "bc", "--data", str(demo), "--out", str(demo))
    assert "is also an input" in line
    link = tmp_path / "link.npz"
    os.link(demo, link)  # the same inode under another name
    cli_error(capsys, "train", "--algo", "bc", "--data", str(demo), "--out", str(link))
    out = str(tmp_path / "p.safetensors")
    args = ["train", "--algo", "bc", "--data", str(demo), "--out", out]
    assert "is also an input" in cli_error(capsys, *args, "--log", str(demo))
    assert demo.read_bytes() == before


def test_collect_refuses_to_write_over_its_expert(tmp_path, capsys):
    pol = MLPPolicy(4, 2, (8,)).save(tmp_path / "e.npz")  # a policy file with a .npz name
    before = pol.read_bytes()
    line = cli_error(
        capsys, "collect", "--env", "cartpole", "--expert", f"policy:{pol}", "--out", str(pol)
    )
    assert "is also an input" in line and pol.read_bytes() == before


def test_out_and_log_pointing_at_a_directory_fail_before_training(
    tmp_path, demo, capsys, monkeypatch
):
    import ckil.data

    def no_training(*a, **k):
        raise AssertionError("the outputs must be checked before loading and training")

    monkeypatch.setattr(ckil.data, "load_dataset", no_training)
    d = tmp_path / "dir"
    d.mkdir()
    args = ["train", "--algo", "bc", "--data", str(demo)]
    assert "is a directory" in cli_error(capsys, *args, "--out", str(d))
    out = str(tmp_path / "p.safetensors")
    assert "is a directory" in cli_error(capsys, *args, "--out", out, "--log", str(d))
    blocked = tmp_path / "file"
    blocked.write_text("x")
    assert "not a folder" in cli_error(capsys, *args, "--out", str(blocked / "p.safetensors"))
    d_npz = tmp_path / "dir.npz"
    d_npz.mkdir()
    line = cli_error(capsys, "collect", "--env", "cartpole", "--out", str(d_npz))
    assert "is a directory" in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_read_only_out_folder_fails_before_training(tmp_path, demo, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        line = cli_error(
            capsys, "train", "--algo", "bc", "--data", str(demo), "--out", str(ro / "p.st")
        )
        assert "not writable" in line
    finally:
        ro.chmod(0o700)


def test_report_out_pointing_at_an_existing_file(tmp_path, capsys):
    f = tmp_path / "rep"
    f.write_text("keep me")
    results = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper_reduced.jsonl"
    line = cli_error(capsys, "report", str(results), "--out", str(f))
    assert "exists and is not a folder" in line and f.read_text() == "keep me"


def test_atomic_write_leaves_the_old_file_and_no_tmp_on_failure(tmp_path, toy_dataset, monkeypatch):
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        save_dataset(toy_dataset, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_policy_save_is_atomic(tmp_path, monkeypatch):
    import ckil.fileio as fileio

    path = MLPPolicy(4, 2, (8,)).save(tmp_path / "p.safetensors")
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(fileio.os, "replace", boom)
    with pytest.raises(OutputError):
        MLPPolicy(4, 2, (16,)).save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.safetensors"]


# ------------------------------------------------------------------------ pool cache
def test_read_only_cache_dir_is_one_line(tmp_path, capsys, monkeypatch):
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("x")
    monkeypatch.setenv("CKIL_CACHE_DIR", str(blocked))
    line = cli_error(capsys, "pool", "cartpole", "--expert", "heuristic", "--episodes", "2")
    assert "pool cache" in line and "not a folder" in line


def test_corrupt_or_swapped_pool_cache_is_rebuilt_with_a_notice(tmp_path, capsys, caplog):
    from ckil.experts.pools import get_pool, pool_path

    kw = dict(expert="heuristic", n_episodes=2, seed=0, cache_dir=tmp_path)
    cart = get_pool("CartPole-v1", **kw)
    path = pool_path("CartPole-v1", **kw)
    # 1. truncated
    path.write_bytes(path.read_bytes()[:100])
    with caplog.at_level("WARNING", logger="ckil"):
        again, info = get_pool("CartPole-v1", return_info=True, **kw)
    assert not info["cached"] and "does not load" in caplog.text and "rebuilding" in caplog.text
    assert np.array_equal(again.episodes[0].observations, cart.episodes[0].observations)
    # 2. replaced by another environment's (valid) pool
    acro_path = pool_path("Acrobot-v1", **kw)
    get_pool("Acrobot-v1", **kw)
    path.write_bytes(acro_path.read_bytes())
    caplog.clear()
    with caplog.at_level("WARNING", logger="ckil"):
        again, info = get_pool("CartPole-v1", return_info=True, **kw)
    assert "holds a pool of Acrobot-v1, not CartPole-v1" in caplog.text
    assert again.env_id == "CartPole-v1" and not info["cached"]
    # 3. episodes altered but spec kept: the checksum catches it
    d = load_dataset(path)
    ep0 = d.episodes[0]
    obs = ep0.observations.copy()
    obs[0, 0] += 1e-3
    forged = Dataset(
        (Episode(obs, ep0.actions, ep0.rewards, ep0.terminated, ep0.truncated), *d.episodes[1:]),
        d.n_actions,
        -1,
        d.env_id,
        d.metadata,
    )
    save_dataset(forged, path)
    caplog.clear()
    with caplog.at_level("WARNING", logger="ckil"):
        again, info = get_pool("CartPole-v1", return_info=True, **kw)
    assert "checksum" in caplog.text and not info["cached"]
    assert np.array_equal(again.episodes[0].observations, cart.episodes[0].observations)
    # 4. intact: read from the cache, and the CLI says so
    _, info = get_pool("CartPole-v1", return_info=True, **kw)
    assert info["cached"]


def test_pool_cli_never_reports_another_envs_pool(tmp_path, capsys):
    from ckil.experts.pools import get_pool, pool_path

    kw = dict(expert="heuristic", n_episodes=2, seed=0, cache_dir=tmp_path)
    get_pool("Acrobot-v1", **kw)
    pool_path("CartPole-v1", **kw).parent.mkdir(parents=True, exist_ok=True)
    pool_path("CartPole-v1", **kw).write_bytes(pool_path("Acrobot-v1", **kw).read_bytes())
    args = ["pool", "cartpole", "--expert", "heuristic", "--episodes", "2", "--cache-dir"]
    assert main([*args, str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("pool CartPole-v1") and "built in" in out


def test_one_pool_cache_serves_bench(tmp_path):
    from ckil.bench.pools import get_pool as bench_pool
    from ckil.experts.pools import get_pool

    a = bench_pool("CartPole-v1", "heuristic", 2, 0, 0.0, cache=tmp_path)
    b, info = get_pool(
        "CartPole-v1", "heuristic", 2, 0, cache_dir=tmp_path, epsilon=0.0, return_info=True
    )
    assert info["cached"] and a.metadata["pool_sha256"] == b.metadata["pool_sha256"]
    assert len(list((tmp_path / "pools").iterdir())) == 1


# -------------------------------------------------------------- orphaned workers
@pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")
def test_evaluation_workers_exit_when_the_parent_is_killed():
    env = {
        **os.environ,
        "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OMP_NUM_THREADS": "1",
    }
    cmd = [
        sys.executable,
        "-m",
        "ckil",
        "evaluate",
        "--expert",
        "heuristic",
        "--env",
        "cartpole",
        "--episodes",
        "100000",
        "--workers",
        "2",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.time() + 120
        while len(workers) < 2:
            assert proc.poll() is None, "evaluate ended before its workers started"
            assert time.time() < deadline, "the workers never started"
            workers = children(proc.pid)
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.time() + 30
        while any(alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.2)
        assert not any(alive(w) for w in workers), "orphaned evaluation workers kept running"
    finally:
        for w in workers:
            if alive(w):
                os.kill(w, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()


def test_one_line_of_an_error_names_its_type_when_it_has_no_message():
    from ckil.errors import described, first_line

    err = ValueError("bad value\n  deep detail from numpy\n")
    assert first_line(err) == "bad value"
    assert described(err) == "ValueError: bad value"
    for empty in (KeyError(), RuntimeError(""), OSError("  \n")):
        assert first_line(empty) == type(empty).__name__
        assert described(empty) == type(empty).__name__
    assert first_line(KeyError("steps")) == "'steps'"
    opens_blank = RuntimeError("\n\n  shape mismatch: 3 vs 4  \nTraceback detail")
    assert first_line(opens_blank) == "shape mismatch: 3 vs 4"
    assert described(opens_blank) == "RuntimeError: shape mismatch: 3 vs 4"
