"""The command line: user errors are one line on stderr with exit code 2; collect -> train ->
evaluate end to end."""

import json

import numpy as np
import pytest

from ckil.cli import main
from ckil.data import Dataset, Episode, save_dataset


def run_ok(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


def run_error(capsys, *argv):
    code = main(list(argv))
    _, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ckil: error: ")
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "cp.npz"
    assert main(["collect", "--env", "cartpole", "--episodes", "2", "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def policy_file(demo_file):
    path = demo_file.with_name("bc.safetensors")
    args = ["train", "--algo", "bc", "--data", str(demo_file), "--out", str(path), "--steps", "5"]
    assert main(args) == 0
    return path


def test_end_to_end_collect_train_evaluate_beats_random(tmp_path, capsys):
    data, pol, log = tmp_path / "d.npz", tmp_path / "p.safetensors", tmp_path / "log.json"
    out = run_ok(
        capsys,
        "collect",
        "--env",
        "CartPole-v1",
        "--episodes",
        "3",
        "--seed",
        "0",
        "--out",
        str(data),
        "--json",
    )
    summary = json.loads(out)
    assert summary["episodes"] == 3 and summary["env_id"] == "CartPole-v1"
    run_ok(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(data),
        "--out",
        str(pol),
        "--steps",
        "800",
        "--log",
        str(log),
    )
    assert json.loads(log.read_text())["records"]
    res = json.loads(
        run_ok(
            capsys,
            "evaluate",
            "--policy",
            str(pol),
            "--env",
            "CartPole-v1",
            "--episodes",
            "10",
            "--json",
        )
    )
    rand = json.loads(
        run_ok(
            capsys,
            "evaluate",
            "--expert",
            "random",
            "--env",
            "CartPole-v1",
            "--episodes",
            "10",
            "--json",
        )
    )
    assert res["n_episodes"] == 10 and len(res["returns"]) == 10
    assert res["mean"] > rand["mean"] + 100


def test_collect_same_seed_same_file(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for p in (a, b):
        assert (
            main(
                [
                    "collect",
                    "--env",
                    "acrobot",
                    "--episodes",
                    "2",
                    "--seed",
                    "4",
                    "--n-envs",
                    "1" if p == a else "2",
                    "--out",
                    str(p),
                ]
            )
            == 0
        )
    with np.load(a) as za, np.load(b) as zb:
        assert za.files == zb.files
        for k in za.files:
            np.testing.assert_array_equal(za[k], zb[k])


def test_human_readable_output(capsys, demo_file, policy_file):
    out = run_ok(
        capsys, "evaluate", "--policy", str(policy_file), "--env", "cartpole", "--episodes", "2"
    )
    assert "mean return" in out and "over 2 episodes" in out
    out = run_ok(capsys, "info")
    assert "algorithms: " in out and "bc" in out
    assert json.loads(run_ok(capsys, "info", str(demo_file), "--json"))["episodes"] == 2
    assert json.loads(run_ok(capsys, "info", str(policy_file), "--json"))["algo"] == "bc"


def test_train_options_from_config_file_and_stride(tmp_path, capsys, demo_file):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"steps": 3, "hidden": [8]}))
    out = run_ok(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(demo_file),
        "--out",
        str(tmp_path / "p.safetensors"),
        "--config",
        str(cfg),
        "--stride",
        "5",
        "--offset",
        "random",
        "--steps",
        "4",
        "--json",
    )
    res = json.loads(out)
    assert res["config"]["steps"] == 4 and res["config"]["hidden"] == [8]  # flags win


def test_help_lists_algorithm_options_with_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--algo", "bc", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--steps V" in out and "(default: 10000)" in out and "presets: paper" in out


# ------------------------------------------------------------------- user errors
def test_missing_dataset_file(capsys, tmp_path):
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(tmp_path / "nope.npz"),
        "--out",
        str(tmp_path / "p.safetensors"),
    )
    assert "dataset file not found" in line


def test_missing_policy_file(capsys, tmp_path):
    line = run_error(
        capsys, "evaluate", "--policy", str(tmp_path / "nope.safetensors"), "--env", "cartpole"
    )
    assert "policy file not found" in line
    assert "file not found" in run_error(capsys, "info", str(tmp_path / "nope.npz"))


def test_wrong_format_version(capsys, tmp_path, demo_file):
    with np.load(demo_file) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(7)
    bad = tmp_path / "v7.npz"
    np.savez(bad, **arrays)
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(bad),
        "--out",
        str(tmp_path / "p.safetensors"),
    )
    assert "dataset format version 7; this ckil reads version 1" in line
    assert "format version 7" in run_error(capsys, "info", str(bad))


def test_not_a_policy_file(capsys, tmp_path, demo_file):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    line = run_error(capsys, "evaluate", "--policy", str(junk), "--env", "cartpole")
    assert "is not a ckil policy file" in line


def test_unknown_environment(capsys, tmp_path):
    line = run_error(capsys, "collect", "--env", "NoSuchEnv-v0", "--out", str(tmp_path / "x.npz"))
    assert "unknown environment 'NoSuchEnv-v0'" in line
    line = run_error(capsys, "evaluate", "--expert", "random", "--env", "NoSuchEnv-v0")
    assert "unknown environment" in line
    line = run_error(
        capsys, "evaluate", "--expert", "heuristic", "--env", "cartpole", "--variant", "start_shift"
    )
    assert "exists only for LunarLander" in line


def test_unknown_algorithm(capsys, tmp_path, demo_file):
    line = run_error(
        capsys,
        "train",
        "--algo",
        "nope",
        "--data",
        str(demo_file),
        "--out",
        str(tmp_path / "p.safetensors"),
    )
    assert "unknown algorithm 'nope'; available: " in line and "bc" in line


def test_data_not_matching_the_environment(capsys, tmp_path):
    # a dataset that claims to be CartPole but has 3-dimensional observations
    ds = Dataset((Episode(np.zeros((4, 3)), [0, 1, 0]),), 2, env_id="CartPole-v1")
    path = save_dataset(ds, tmp_path / "bad.npz")
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(path),
        "--out",
        str(tmp_path / "p.safetensors"),
    )
    assert "dataset observations have dimension 3 but environment CartPole-v1 has 4" in line


def test_policy_not_matching_the_environment(capsys, policy_file):
    line = run_error(capsys, "evaluate", "--policy", str(policy_file), "--env", "lunarlander")
    assert "has 2 actions but environment LunarLander-v3 has 4" in line
    line = run_error(
        capsys,
        "evaluate",
        "--expert",
        "heuristic",
        "--env",
        "acrobot",
        "--policy",
        str(policy_file),
    )
    assert "either --policy or --expert" in line


def test_bad_option_values(capsys, tmp_path, demo_file):
    out = str(tmp_path / "p.safetensors")
    line = run_error(
        capsys, "train", "--algo", "bc", "--data", str(demo_file), "--out", out, "--steps", "-1"
    )
    assert "option 'steps' must be >= 1, got -1" in line
    line = run_error(
        capsys, "train", "--algo", "bc", "--data", str(demo_file), "--out", out, "--steps", "many"
    )
    assert "invalid int value: 'many'" in line
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"bogus": 1}))
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(demo_file),
        "--out",
        out,
        "--config",
        str(cfg),
    )
    assert "unknown option(s) bogus" in line
    cfg.write_text("{not json")
    run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(demo_file),
        "--out",
        out,
        "--config",
        str(cfg),
    )
    line = run_error(capsys, "collect", "--env", "cartpole", "--epsilon", "2", "--out", out)
    assert "epsilon must be in [0, 1]" in line
    line = run_error(capsys, "collect", "--env", "cartpole", "--episodes", "0", "--out", out)
    assert "--episodes: must be >= 1" in line
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(demo_file),
        "--out",
        out,
        "--stride",
        "3",
        "--offset",
        "5",
    )
    assert "offset must be an int in [0, 3)" in line
    line = run_error(
        capsys,
        "train",
        "--algo",
        "bc",
        "--data",
        str(demo_file),
        "--out",
        out,
        "--stride",
        "3",
        "--offset",
        "abc",
    )
    assert "--offset must be an integer or 'random', got 'abc'" in line


def test_usage_errors(capsys):
    assert "the following arguments are required: --env" in run_error(
        capsys, "collect", "--out", "x"
    )
    assert "invalid choice" in run_error(capsys, "frobnicate")
    assert "unrecognized arguments: --bogus" in run_error(capsys, "info", "--bogus")
    assert "evaluate needs --policy FILE or --expert NAME" in run_error(
        capsys, "evaluate", "--env", "cartpole"
    )


def test_train_paper_preset_takes_table1_h1_from_the_data(tmp_path, capsys, demo_file):
    # demo_file: 2 CartPole-v1 episodes, so tau = 2 -> Table 1's tau = 1 row; an explicit
    # --h1 wins over the table.
    from ckil.density.bandwidth import paper_h1

    args = ["train", "--algo", "ckil", "--preset", "paper", "--data", str(demo_file)]
    args += ["--steps", "2", "--json"]
    res = json.loads(run_ok(capsys, *args, "--out", str(tmp_path / "a.safetensors")))
    assert res["config"]["h1"] == paper_h1("CartPole-v1", 2)
    res = json.loads(run_ok(capsys, *args, "--h1", "0.3", "--out", str(tmp_path / "b.safetensors")))
    assert res["config"]["h1"] == 0.3


def test_train_checkpoint_resumes_and_refuses_another_training(tmp_path, capsys, demo_file):
    from ckil.algorithms import make_learner
    from ckil.data import load_dataset
    from ckil.policies import load_policy

    def killed(event):  # stands for the process being killed after its checkpoint at 20
        if event.step >= 20:
            raise KeyboardInterrupt

    ckpt = tmp_path / "bc.ckpt"
    plain, resumed = tmp_path / "plain.safetensors", tmp_path / "resumed.safetensors"
    base = ["train", "--algo", "bc", "--data", str(demo_file), "--steps", "40", "--seed", "3"]
    run_ok(capsys, *base, "--out", str(plain))
    # a checkpoint left by a killed `ckil train` (after 20 of its 40 updates)
    with pytest.raises(KeyboardInterrupt):
        make_learner("bc", steps=40, seed=3).fit(
            load_dataset(demo_file),
            checkpoint=ckpt,
            checkpoint_every=20,
            callbacks=[killed],
        )
    assert ckpt.exists()
    other = run_error(
        capsys, *base, "--lr", "0.01", "--out", str(resumed), "--checkpoint", str(ckpt)
    )
    assert "checkpoint of another training" in other
    run_ok(capsys, *base, "--out", str(resumed), "--checkpoint", str(ckpt))
    assert not ckpt.exists()  # removed once the policy is written
    s = load_dataset(demo_file).all_states_actions()[0]
    np.testing.assert_array_equal(
        load_policy(resumed).action_probabilities(s), load_policy(plain).action_probabilities(s)
    )


def _self_terminating_parser(argv):
    """A parser whose one command sends this process SIGTERM, as `kill PID` would."""
    import argparse
    import os
    import signal

    def command(args):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the command")

    p = argparse.ArgumentParser()
    p.set_defaults(func=command)
    return p


def test_sigterm_stops_a_command_like_ctrl_c_and_the_handler_is_restored(capsys, monkeypatch):
    import signal

    import ckil.cli

    monkeypatch.setattr(ckil.cli, "build_parser", _self_terminating_parser)

    def before(signum, frame):
        raise AssertionError("the caller's handler ran inside main")

    old = signal.signal(signal.SIGTERM, before)
    try:
        code = main([])
        _, err = capsys.readouterr()
        assert code == 143
        assert err.strip().splitlines() == ["ckil: terminated"]
        assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back
    finally:
        signal.signal(signal.SIGTERM, old)


def test_an_inherited_ignored_sigterm_stays_ignored(capsys, monkeypatch):
    import signal

    import ckil.cli

    seen = []

    def parser(argv):
        p = _self_terminating_parser(argv)
        p.set_defaults(func=lambda args: seen.append(signal.getsignal(signal.SIGTERM)) or 0)
        return p

    monkeypatch.setattr(ckil.cli, "build_parser", parser)
    old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        assert main([]) == 0
        assert seen == [signal.SIG_IGN]
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old)
