"""Apply each mutation that issue 14 lists (and its close relatives) to a scratch copy of
src/, run the tests that should catch it, and report which tests killed it.

    nice -n 10 python benchmarks/mutation/listed_mutations.py [NAME ...]

Each mutation is one exact text replacement; a replacement that no longer matches the source
(the code moved) is reported as "stale", never as killed. Not part of the test suite.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONF = "tests/algorithms/test_conformance.py"

# name: (file under src/ckil, old text, new text, tests to run)
MUTATIONS: dict[str, tuple[str, str, str, list[str]]] = {
    "ckil_entropy_sign_sum": (
        "algorithms/ckil.py",
        "return quad.sum(-1), lam * plogp.sum(-1)",
        "return quad.sum(-1), -lam * plogp.sum(-1)",
        [
            "tests/algorithms/test_ckil.py::test_balance_loss_by_hand",
            "tests/algorithms/test_ckil.py::test_entropy_term_pulls_towards_uniform",
        ],
    ),
    "ckil_entropy_sign_mean": (
        "algorithms/ckil.py",
        "return quad.sum(-1) / (n_j * n_cond), lam * plogp.sum(-1) / n_s",
        "return quad.sum(-1) / (n_j * n_cond), -lam * plogp.sum(-1) / n_s",
        [
            "tests/algorithms/test_ckil.py::test_balance_loss_by_hand",
            "tests/algorithms/test_ckil.py::test_entropy_term_pulls_towards_uniform",
        ],
    ),
    "ckil_entropy_sign_normalized": (
        "algorithms/ckil.py",
        "return (w * quad).sum(-1) / n_j, lam * plogp.sum(-1) / n_s",
        "return (w * quad).sum(-1) / n_j, -lam * plogp.sum(-1) / n_s",
        [
            "tests/algorithms/test_ckil.py::test_balance_loss_by_hand",
            "tests/algorithms/test_ckil.py::test_entropy_term_pulls_towards_uniform",
        ],
    ),
    "iq_learn_no_terminal_mask": (
        "algorithms/iq_learn.py",
        "y = gamma * (1.0 - terminated) * soft_value(q_next, alpha)",
        "y = gamma * soft_value(q_next, alpha)",
        [
            CONF + "::test_the_state_after_a_terminal_step_is_never_used[iq_learn]",
            CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[iq_learn-0]",
        ],
    ),
    "iq_learn_reward_sign": (
        "algorithms/iq_learn.py",
        "softq_loss = -r_hat.mean(dim=-1)",
        "softq_loss = r_hat.mean(dim=-1)",
        [CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[iq_learn-0]"],
    ),
    "rcal_no_terminal_mask": (
        "algorithms/rcal.py",
        "r_hat = f_a - gamma * (1.0 - terminated) * v_next",
        "r_hat = f_a - gamma * v_next",
        [
            CONF + "::test_the_state_after_a_terminal_step_is_never_used[rcal]",
            CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[rcal-0]",
        ],
    ),
    "rcal_reward_reg_sign": (
        "algorithms/rcal.py",
        "ce + reward_reg * sparsity",
        "ce - reward_reg * sparsity",
        [
            "tests/algorithms/test_rcal.py",
            CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[rcal-0]",
        ],
    ),
    "dsfn_no_terminal_mask": (
        "algorithms/dsfn.py",
        '"done": torch.as_tensor(t.terminated, dtype=torch.float32),',
        '"done": torch.zeros(len(t.terminated)),',
        [
            CONF + "::test_the_state_after_a_terminal_step_is_never_used[dsfn]",
            CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[dsfn-0]",
        ],
    ),
    "dsfn_reward_sign": (
        "algorithms/dsfn.py",
        "state.td.reward = (1.0 - cfg.gamma) * torch.stack(",
        "state.td.reward = -(1.0 - cfg.gamma) * torch.stack(",
        [CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[dsfn-0]"],
    ),
    "valuedice_no_absorbing_rows": (
        "algorithms/valuedice.py",
        "n_term = int(data.terminated.sum())",
        "n_term = 0",
        [
            "tests/algorithms/test_valuedice.py::test_the_sample_set_holds_one_absorbing_row_per_terminal",
            CONF + "::test_the_state_after_a_terminal_step_is_never_used[valuedice]",
            CONF + "::test_learns_a_nonlinear_expert_with_terminal_states[valuedice-0]",
        ],
    ),
    "transitions_terminal_from_truncated": (
        "data/transitions.py",
        "(t == T - 1) & ep.terminated)",
        "(t == T - 1) & ep.truncated)",
        ["tests/data", CONF + "::test_learns_a_nonlinear_expert_with_terminal_states"],
    ),
}


def run(name: str) -> str:
    rel, old, new, tests = MUTATIONS[name]
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        shutil.copytree(ROOT / "src", src)
        path = src / "ckil" / rel
        text = path.read_text()
        if text.count(old) != 1:
            return f"{name}: stale (the text to mutate occurs {text.count(old)} times)"
        path.write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": str(src), "CKIL_NO_PROGRESS": "1"}
        cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider"]
        proc = subprocess.run(
            [*cmd, *tests], cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600
        )
        failed = re.findall(r"^FAILED (\S+)", proc.stdout, re.M)
        if proc.returncode == 0:
            return f"{name}: SURVIVED ({' '.join(tests)})"
        if not failed:
            return f"{name}: error (exit {proc.returncode}): {proc.stdout[-300:]}"
        return f"{name}: killed by {', '.join(failed)}"


if __name__ == "__main__":
    for n in sys.argv[1:] or list(MUTATIONS):
        print(run(n), flush=True)
