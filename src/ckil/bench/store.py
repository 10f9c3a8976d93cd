"""The results store: one JSON object per line (JSONL), appended and fsynced row by row.

Row types (``"type"``):

* ``"run"``: one finished (experiment, environment, tau, algorithm, repeat) run, with
  ``status`` ``"ok"`` or ``"failed"`` (then ``error`` holds the one-line reason);
* ``"reference"``: the expert and random levels of an (environment, variant, pool);
* ``"sweep"``: one invocation of ``ckil bench`` (start, end, wall time, workers, runner,
  how many runs it finished, whether it was interrupted).

Resume semantics: a run is finished when a ``run`` row with its ``run_id`` exists. A row is
written (and fsynced) only after its policy file is on disk, so a row never points at a
missing policy. A process killed while writing leaves at most one incomplete last line; it
carries no finished run, and opening the store for writing cuts it off.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ckil.errors import FormatError

__all__ = ["ResultsStore", "read_rows"]

SCHEMA_VERSION = 1


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path | tuple):
        return str(o) if isinstance(o, Path) else list(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _iter_lines(path: Path) -> Iterator[tuple[int, str, bool]]:
    """(line number, text, complete) for every non-empty line."""
    data = path.read_bytes()
    lines = data.split(b"\n")
    for i, raw in enumerate(lines):
        complete = i < len(lines) - 1  # the last piece has no newline after it
        if raw.strip():
            yield i + 1, raw.decode("utf-8", errors="replace"), complete


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """Every complete row of a results file. An incomplete last line (a killed writer) is
    ignored; any other unreadable line is an error naming its line number."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"results file not found: {path}")
    rows = []
    for n, text, complete in _iter_lines(path):
        try:
            row = json.loads(text)
        except json.JSONDecodeError:
            if not complete:
                continue
            raise FormatError(f"{path}: line {n} is not a JSON object") from None
        if not isinstance(row, dict) or "type" not in row:
            raise FormatError(f"{path}: line {n} is not a ckil results row")
        if row.get("schema", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise FormatError(
                f"{path}: line {n} has results schema {row.get('schema')}; this ckil reads {SCHEMA_VERSION}"
            )
        rows.append(row)
    return rows


class ResultsStore:
    """Append-only JSONL results file with the policies in ``<stem>.policies/`` beside it."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.policy_dir = self.path.with_name(self.path.stem + ".policies")
        self.rows: list[dict[str, Any]] = read_rows(self.path) if self.path.exists() else []
        self._run_ids = {r["run_id"] for r in self.rows if r["type"] in ("run", "reference")}

    def finished(self, run_id: str) -> bool:
        return run_id in self._run_ids

    def _repair_tail(self) -> None:
        """Cut an incomplete last line left by a killed writer."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(keep)
                f.flush()
                os.fsync(f.fileno())

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_tail()

    def write_policy(self, run_id: str, data: bytes) -> str:
        """Write a policy file atomically; return its path relative to the results file."""
        self.policy_dir.mkdir(parents=True, exist_ok=True)
        path = self.policy_dir / f"{run_id}.safetensors"
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return os.path.relpath(path, self.path.parent)

    def append(self, row: dict[str, Any]) -> None:
        """Append one row and fsync before returning."""
        row = {"schema": SCHEMA_VERSION, **row}
        line = json.dumps(row, default=_json_default, allow_nan=True) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        self.rows.append(row)
        if row["type"] in ("run", "reference"):
            self._run_ids.add(row["run_id"])
