"""What every ``ckil`` subcommand prints: one JSON object (``--json``) or plain text, and
the aligned text tables. Shared by :mod:`ckil.cli`, :mod:`ckil.experts.cli` and
:mod:`ckil.bench.cli`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from ckil.fileio import json_default

__all__ = ["configure_logging", "emit", "subcommand", "text_table"]


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    """Print ``payload`` as one JSON object when the command got ``--json``, else ``text``."""
    if getattr(args, "json", False):
        print(json.dumps(payload, default=json_default))
    else:
        print(text)


def text_table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> str:
    """Left-aligned columns separated by two spaces, a dashed rule under the header."""
    cells = [list(map(str, header))] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


class _CliHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """The handler the ``ckil`` command puts on the ``ckil`` logger: plain lines on whatever
    ``sys.stderr`` is when a message is emitted."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def configure_logging(quiet: bool = False) -> None:
    """Send the ``ckil`` logger's messages (``logging.getLogger("ckil")`` and its children,
    e.g. ``ckil.bench``) to stderr as plain lines: INFO and above, or only warnings when
    ``quiet`` (``--json``). Library code only logs; the command line decides where it goes.
    Calling it again replaces the previous handler. Records still propagate to the root
    logger, so an application's own logging configuration sees them too."""
    logger = logging.getLogger("ckil")
    for h in [h for h in logger.handlers if isinstance(h, _CliHandler)]:
        logger.removeHandler(h)
    handler = _CliHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING if quiet else logging.INFO)


@contextmanager
def subcommand(
    sub: Any,
    name: str,
    help: str,
    func: Callable[[argparse.Namespace], int],
    formatter: type[argparse.HelpFormatter],
    common: Callable[[argparse.ArgumentParser], None],
) -> Iterator[argparse.ArgumentParser]:
    """``with subcommand(sub, "train", "help", cmd_train, fmt, common) as p:`` adds a
    subcommand, lets the block add its arguments, then adds the options every command has
    (``common``: ``--json``, ``--no-progress``) and makes ``func`` its handler."""
    p = sub.add_parser(name, help=help, formatter_class=formatter)
    yield p
    common(p)
    p.set_defaults(func=func)
