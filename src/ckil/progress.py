"""One place that decides how progress bars look (tqdm, on stderr)."""

from __future__ import annotations

import os
import sys
from typing import Any


def progress_bar(
    total: int | None = None, desc: str = "", disable: bool = False, **kwargs: Any
) -> Any:
    """A tqdm bar on stderr; ``CKIL_NO_PROGRESS=1`` switches every bar off."""
    from tqdm.auto import tqdm

    if os.environ.get("CKIL_NO_PROGRESS"):
        disable = True
    return tqdm(
        total=total,
        desc=desc,
        disable=disable,
        file=sys.stderr,
        dynamic_ncols=True,
        leave=False,
        **kwargs,
    )
