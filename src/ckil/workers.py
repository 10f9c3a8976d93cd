"""Worker-process helpers shared by the bench runner and the parallel evaluation.

:func:`exit_with_parent` is the one way a ckil worker process (a ``ProcessPoolExecutor``
worker, forked or spawned) makes sure it never outlives the process that started it: a daemon
thread polls the parent PID and ends the worker with ``os._exit`` as soon as the parent is
gone (killed with SIGKILL, crashed), so orphans disappear within about
:data:`POLL_S` seconds instead of sleeping forever under PID 1. Only the parent writes
results, so a worker that stops this way loses nothing that was finished.

(``prctl(PR_SET_PDEATHSIG)`` would be immediate, but it fires when the *thread* that
created the worker ends, which for an executor's worker-management thread is not the death
of the parent process; polling has no such trap and works on every POSIX system.)
"""

from __future__ import annotations

import os
import threading
import time

__all__ = ["POLL_S", "exit_with_parent"]

POLL_S = 1.0


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    os._exit(1)


def exit_with_parent(parent: int | None = None) -> None:
    """Call in a worker (e.g. as or inside its pool initializer): the worker exits within
    :data:`POLL_S` seconds once ``parent`` (default: the current parent) is gone."""
    pid = os.getppid() if parent is None else int(parent)
    threading.Thread(target=_watch, args=(pid,), name="ckil-exit-with-parent", daemon=True).start()
