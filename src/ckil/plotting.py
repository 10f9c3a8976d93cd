"""The one place ckil's figures are drawn from and saved (report, statistics, quickstart)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ckil.fileio import save_figure

__all__ = ["pyplot", "save_and_close"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_and_close(fig: Any, path: str | Path, dpi: int = 120) -> None:
    """Lay ``fig`` out, write it atomically to ``path`` and close it, even if writing fails."""
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=dpi)
    finally:
        pyplot().close(fig)
