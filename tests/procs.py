"""Process helpers for the tests that kill a ckil process and check its workers (Linux /proc)."""

from __future__ import annotations

from pathlib import Path

#: the helpers read /proc; the tests that use them skip without it
HAS_PROC = Path("/proc/self/stat").exists()


def _stat_fields(pid: int | str) -> list[str]:
    # /proc/PID/stat: "pid (comm) state ppid ...", where comm may hold spaces or ")"
    return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()


def children(pid: int) -> list[int]:
    """The ids of the processes whose parent is ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = _stat_fields(d.name)
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except OSError:
        return False
