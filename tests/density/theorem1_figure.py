"""Plot the error of P-hat and T-hat against n on the closed-form MDP of the Theorem 1 test.

The figure of what ``test_theorem1.py`` checks (an accuracy measurement, not a speed one,
so it lives beside its test rather than in ``benchmarks/``):

    python tests/density/theorem1_figure.py      # writes docs/theorem1.png, prints the errors
"""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_theorem1 import errors  # noqa: E402


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [100, 300, 1000, 3000, 10000, 30000]
    res = np.array([errors(n, reps=5) for n in ns])
    for n, (et, ep) in zip(ns, res):
        print(f"n={n:6d}  mean |T-hat - T| = {et:.4f}   mean |P-hat - P| = {ep:.4f}")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(ns, res[:, 0], "o-", label="T-hat(s' | s, a)")
    ax.loglog(ns, res[:, 1], "s-", label="P-hat(s', a' | s, a)")
    ax.set_xlabel("number of tuples n")
    ax.set_ylabel("mean absolute error at 36 fixed points")
    ax.set_title("CKDE consistency (Theorem 1), h = 0.3 n^(-1/3)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = ROOT / "docs" / "theorem1.png"
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
