"""The results store: one JSON object per line (JSONL), appended and fsynced row by row.

Row types (``"type"``):

* ``"header"``: the first line of every results file this ckil creates,
  ``{"type": "header", "format": "ckil-results", "schema": 1, ...}``. It marks the file as
  ckil's own: ckil refuses to write to (and never modifies) a non-empty file without it,
  so ``--results notes.txt`` cannot destroy someone's notes.
* ``"run"``: one finished (experiment, environment, tau, algorithm, repeat) run, with
  ``status`` ``"ok"`` or ``"failed"`` (then ``error`` holds the one-line reason);
* ``"reference"``: the expert and random levels of an (environment, variant, pool);
* ``"sweep"``: one invocation of ``ckil bench`` (start, end, wall time, workers, runner,
  how many runs it finished, whether it was interrupted).

Files written before the header existed (for example the committed ``docs/results/*.jsonl``)
are still read and resumed: a header-less file is accepted as a ckil results file when every
one of its lines is a valid ckil row (it stays header-less; rows are appended to it).

Every row is checked on reading: a JSON object of a known type, the results schema this ckil
reads, and the fields the report needs (a ``run`` row with ``status = "ok"`` needs its
``eval``). A bad line is an error naming the file and the line.

Resume semantics: a run is finished when a ``run`` row with its ``run_id`` exists. A row is
written (and fsynced) only after its policy file is on disk, so a row never points at a
missing policy. A process killed while writing leaves at most one incomplete last line:

* if that last line is nevertheless a complete, valid row (only its newline is missing), it
  is kept, and opening the store for writing adds the newline;
* otherwise it carries no finished run: readers skip it, and opening the store for writing
  cuts it off and reports the number of bytes dropped (one notice line).

Writers hold an exclusive lock (:mod:`filelock`, ``<results>.lock``) from :meth:`open` to
:meth:`close`; a second writer fails at once with :class:`~ckil.errors.LockError` naming the
holder's PID and host (``<results>.lock.pid``), so two sweeps never duplicate runs.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ckil.errors import FormatError, LockError, NotResultsFileError, OutputError
from ckil.fileio import atomic_write_bytes, atomic_write_text, fsync_dir, json_default

__all__ = ["FORMAT_NAME", "SCHEMA_VERSION", "ResultsStore", "read_rows", "scan_results"]

FORMAT_NAME = "ckil-results"
SCHEMA_VERSION = 1

# Fields every row of a type must have, with their JSON types.
_REQUIRED: dict[str, dict[str, type | tuple[type, ...]]] = {
    "header": {"format": str},
    "run": {
        "run_id": str,
        "status": str,
        "experiment": str,
        "env_id": str,
        "variant": str,
        "tau": int,
        "repeat": int,
        "label": str,
        "algorithm": str,
        "pool": dict,
        "subsample": dict,
    },
    "reference": {"run_id": str, "env_id": str, "variant": str, "pool": dict},
    "sweep": {"config_hash": str},
}
_NUMBER = (int, float)


def _check_row(row: Any) -> str | None:
    """None if ``row`` is a valid results row, else what is wrong with it."""
    if not isinstance(row, dict):
        return "is not a JSON object"
    kind = row.get("type")
    if kind not in _REQUIRED:
        return f"has no known row type (type = {kind!r})"
    schema = row.get("schema", SCHEMA_VERSION)
    if schema != SCHEMA_VERSION:
        return f"has results schema {schema!r}; this ckil reads {SCHEMA_VERSION}"
    missing = [k for k in _REQUIRED[kind] if k not in row]
    if missing:
        return f"is a {kind} row without field(s) {', '.join(missing)}"
    for k, t in _REQUIRED[kind].items():
        v = row[k]
        if not isinstance(v, t) or (t is int and isinstance(v, bool)):
            return f"is a {kind} row whose field {k!r} has the wrong type ({type(v).__name__})"
    if kind == "header" and row["format"] != FORMAT_NAME:
        return f"is a header of format {row['format']!r}, not {FORMAT_NAME!r}"
    if kind == "run":
        if row["status"] not in ("ok", "failed"):
            return f"is a run row with status {row['status']!r} (expected 'ok' or 'failed')"
        if row["status"] == "ok":
            ev = row.get("eval")
            if (
                not isinstance(ev, dict)
                or not isinstance(ev.get("mean"), _NUMBER)
                or not isinstance(ev.get("n_episodes"), int)
            ):
                return "is an ok run row without a valid 'eval' (mean, n_episodes)"
    if kind == "reference":
        for k in ("expert", "random"):
            if not isinstance(row.get(k), dict) or "mean" not in row[k]:
                return f"is a reference row without a valid {k!r} level"
    return None


class _Scan:
    """What :func:`scan_results` found in a results file."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.has_header = False
        self.partial_tail: bytes = b""  # a genuinely incomplete last line (dropped)
        self.tail_without_newline = False  # a complete last row lacks its newline (kept)
        self.size = 0


def scan_results(path: str | Path) -> _Scan:
    """Read and check every line of a results file; see the module docstring.

    Raises :class:`FormatError` (naming the line) for a file that is not a ckil results file
    or has a bad line anywhere but at the end."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"results file not found: {path}")
    if path.is_dir():
        raise FormatError(f"{path} is a directory, not a results file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise FormatError(f"cannot read results file {path}: {err.strerror or err}") from None
    scan = _Scan()
    scan.size = len(data)
    pieces = data.split(b"\n")
    last = len(pieces) - 1  # the piece after the final newline ("" when the file ends in one)
    first_content = True
    for i, raw in enumerate(pieces):
        if not raw.strip():
            continue
        n = i + 1
        complete = i < last
        problem: str | None
        try:
            row = json.loads(raw.decode("utf-8"))
            problem = _check_row(row)
            parsed = True
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            row, problem, parsed = None, "is not a JSON object", False
        if problem is not None:
            if not complete and not parsed and not first_content:
                # Cut JSON at the very end after ckil's own rows: a killed writer's line.
                scan.partial_tail = raw
                break
            if first_content:
                raise NotResultsFileError(
                    f"{path} is not a ckil results file (line {n} {problem}); "
                    "ckil will not read or modify it"
                )
            raise FormatError(f"{path}: line {n} {problem}")
        assert isinstance(row, dict)
        if row["type"] == "header":
            if not first_content:
                raise FormatError(f"{path}: line {n} is a second header row")
            scan.has_header = True
        else:
            scan.rows.append(row)
        if not complete:
            scan.tail_without_newline = True
        first_content = False
    return scan


def read_rows(path: str | Path, notices: list[str] | None = None) -> list[dict[str, Any]]:
    """Every complete row of a results file (the header excluded). An incomplete last line
    (a killed writer) is skipped, with a notice appended to ``notices``; any other bad line is
    a :class:`FormatError` naming its line number."""
    scan = scan_results(path)
    if scan.partial_tail and notices is not None:
        notices.append(
            f"{path}: skipped an incomplete last line ({len(scan.partial_tail)} bytes) "
            "left by an interrupted writer"
        )
    return scan.rows


def _header() -> dict[str, Any]:
    from ckil import __version__

    return {
        "type": "header",
        "format": FORMAT_NAME,
        "schema": SCHEMA_VERSION,
        "ckil_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


class ResultsStore:
    """Append-only JSONL results file with the policies in ``<stem>.policies/`` beside it.

    Reading (the constructor) never modifies anything. Writing needs :meth:`open`, which
    takes the lock, repairs the tail (see the module docstring) and writes the header of a
    new file; :meth:`close` releases the lock. It is also a context manager.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.policy_dir = self.path.with_name(self.path.stem + ".policies")
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._lock: Any = None
        self.rows: list[dict[str, Any]] = []
        self._run_ids: set[str] = set()
        if self.path.exists():
            self._load(scan_results(self.path))

    def _load(self, scan: _Scan) -> None:
        self.rows = scan.rows
        self._run_ids = {r["run_id"] for r in self.rows if r["type"] in ("run", "reference")}

    def finished(self, run_id: str) -> bool:
        return run_id in self._run_ids

    # ------------------------------------------------------------------ locking
    def _acquire(self) -> None:
        from filelock import FileLock, Timeout

        pid_file = self.lock_path.with_name(self.lock_path.name + ".pid")
        lock = FileLock(str(self.lock_path), timeout=0)
        try:
            lock.acquire()
        except Timeout:
            try:
                holder = json.loads(pid_file.read_text())
                who = f"PID {holder['pid']} on {holder['host']} (since {holder['since']})"
            except (OSError, ValueError, KeyError, TypeError):
                who = "another process"
            raise LockError(
                f"{self.path} is in use by {who}; wait for that sweep to finish, or give "
                "another --results file"
            ) from None
        except OSError as err:
            raise OutputError(
                f"cannot lock {self.path}: {err.strerror or err} ({self.lock_path})"
            ) from None
        self._lock = lock
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        atomic_write_text(pid_file, json.dumps(holder) + "\n")

    def close(self) -> None:
        """Release the lock (idempotent)."""
        if self._lock is not None:
            pid_file = self.lock_path.with_name(self.lock_path.name + ".pid")
            try:
                pid_file.unlink()
            except OSError:
                pass
            self._lock.release()
            self._lock = None

    def __enter__(self) -> ResultsStore:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ writing
    def open(self, log: Callable[[str], None] | None = None) -> ResultsStore:
        """Take the lock, re-read the file under it, repair the tail, write a new file's
        header. Refuses (and leaves untouched) a non-empty file that is not ckil's."""
        if self._lock is not None:
            return self
        if self.path.is_dir():
            raise OutputError(f"results file {self.path} is a directory")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"cannot create {self.path.parent}: {err.strerror or err}") from None
        if self.path.exists():
            scan_results(self.path)  # refuse a foreign file before creating a lock beside it
        self._acquire()
        try:
            self._open_locked(log)
        except BaseException:
            self.close()
            raise
        return self

    def _open_locked(self, log: Callable[[str], None] | None) -> None:
        if not self.path.exists() or self.path.stat().st_size == 0:
            atomic_write_text(self.path, json.dumps(_header()) + "\n")
            self._load(scan_results(self.path))
            return
        scan = scan_results(self.path)
        if scan.partial_tail or scan.tail_without_newline:
            with open(self.path, "r+b") as f:
                if scan.partial_tail:
                    keep = scan.size - len(scan.partial_tail)
                    f.truncate(keep)
                    if log is not None:
                        log(
                            f"notice: {self.path}: dropped an incomplete last line "
                            f"({len(scan.partial_tail)} bytes) left by an interrupted writer"
                        )
                else:
                    f.seek(0, os.SEEK_END)
                    f.write(b"\n")
                f.flush()
                os.fsync(f.fileno())
            scan = scan_results(self.path)
        self._load(scan)

    def write_policy(self, run_id: str, data: bytes) -> str:
        """Write a policy file atomically; return its path relative to the results file."""
        path = self.policy_dir / f"{run_id}.safetensors"
        atomic_write_bytes(path, data)
        return os.path.relpath(path, self.path.parent)

    def append(self, row: dict[str, Any]) -> None:
        """Append one row and fsync before returning."""
        if self._lock is None:
            raise RuntimeError("ResultsStore.append needs open() first (it takes the lock)")
        row = {"schema": SCHEMA_VERSION, **row}
        problem = _check_row(row)
        if problem is not None:  # a bug in the caller, not a user error
            raise ValueError(f"refusing to write a results row that {problem}")
        line = json.dumps(row, default=json_default, allow_nan=True) + "\n"
        new = not self.path.exists()
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        if new:  # pragma: no cover - open() always creates the file
            fsync_dir(self.path.parent)
        self.rows.append(row)
        if row["type"] in ("run", "reference"):
            self._run_ids.add(row["run_id"])
