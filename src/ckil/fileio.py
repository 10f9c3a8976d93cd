"""Safe file output, shared by every ckil artifact (datasets, policies, reports, pool
cache, results store, logs).

* :func:`atomic_write` / :func:`atomic_write_bytes` / :func:`atomic_write_text`: the bytes go
  to a temporary file in the destination's own directory, which is flushed and fsynced, then
  renamed over the destination (``os.replace``, atomic on POSIX), and the directory is
  fsynced. A reader sees the old file or the new one, never a mix; a failure at any point
  removes the temporary file, so no half-written file and no ``*.tmp`` is left behind.
* :func:`check_output`: called by every command *before* it does its work (before training,
  collecting or rolling out), so that an output that cannot be written fails in a second
  rather than after an hour. It refuses a path that is a directory, a path that is one of
  the command's inputs (same file after resolving links, or same inode), a read-only
  existing file, and a location whose directory cannot be created or written (probed by
  creating and removing a temporary file there, which also works for root).
* :func:`json_default`: the one ``default=`` hook for ``json.dumps`` of ckil payloads.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from ckil.errors import OutputError

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output",
    "fsync_dir",
    "json_default",
    "same_file",
    "save_figure",
]

PathLike = str | os.PathLike[str]


def json_default(o: Any) -> Any:
    """``json.dumps(..., default=json_default)``: numpy arrays and scalars, paths, sets."""
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, set | frozenset):
        return sorted(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def fsync_dir(directory: PathLike) -> None:
    """fsync a directory so that a rename inside it survives a power cut (no-op where the
    platform cannot open directories)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on directories
        pass
    finally:
        os.close(fd)


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_write(path: PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on a clean exit it is fsynced and
    renamed over ``path``; on an exception it is removed and ``path`` is untouched."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a directory, not a file")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None
    ok = False
    try:
        os.chmod(tmp, _umask_mode())  # mkstemp creates 0600; give the file normal permissions
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        ok = True
    finally:
        if not ok:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    fsync_dir(parent)


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`). Returns the path."""
    try:
        with atomic_write(path, "wb") as f:
            f.write(data)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None
    return Path(path)


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_figure(fig: Any, path: PathLike, dpi: int = 120) -> Path:
    """``fig.savefig(path)``, atomically; the format follows the suffix (default PNG)."""
    path = Path(path)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    return path


def same_file(a: PathLike, b: PathLike) -> bool:
    """Whether ``a`` and ``b`` name the same file: equal resolved paths, or (both existing)
    the same device and inode (hard links, bind mounts)."""
    pa, pb = Path(a), Path(b)
    try:
        if pa.resolve() == pb.resolve():
            return True
    except OSError:  # pragma: no cover - resolve loops
        pass
    try:
        return os.path.samefile(pa, pb)
    except OSError:
        return False


def _probe_dir(directory: Path) -> str | None:
    """None if a file can be created in ``directory`` (created and removed at once), else
    the reason."""
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".ckil-probe.", suffix=".tmp")
    except OSError as err:
        return err.strerror or str(err)
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)
    return None


def check_output(
    path: PathLike,
    *,
    inputs: Iterable[PathLike | None] = (),
    what: str = "output",
    directory: bool = False,
) -> Path:
    """Raise :class:`~ckil.errors.OutputError` unless ``path`` can be written now without
    destroying anything the command reads. ``directory=True`` checks an output folder.

    Nothing is created except, for a moment, a probe file in the nearest existing ancestor.
    """
    path = Path(path)
    for src in inputs:
        if src is not None and same_file(path, src):
            raise OutputError(
                f"{what} {path} is also an input of this command; refusing to overwrite it"
            )
    if directory:
        if path.exists() and not path.is_dir():
            raise OutputError(f"{what} folder {path} exists and is not a folder")
    else:
        if path.is_dir():
            raise OutputError(f"{what} {path} is a directory, not a file")
        if path.exists() and not os.access(path, os.W_OK):
            raise OutputError(f"{what} {path} exists and is read-only; refusing to replace it")
    # The nearest existing ancestor must be a folder in which files can be created.
    probe = path if directory else path.parent
    probe = probe if str(probe) else Path(".")
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"cannot write {what} {path}: {probe} is not a folder")
    reason = _probe_dir(probe)
    if reason is not None:
        raise OutputError(f"cannot write {what} {path}: {probe} is not writable ({reason})")
    return path
