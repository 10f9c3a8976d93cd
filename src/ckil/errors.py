"""Exceptions raised for user errors. The CLI turns each into one line on stderr."""

from __future__ import annotations


class CkilError(Exception):
    """Base class of every error ckil raises on bad input or a failed run."""


class DataError(CkilError, ValueError):
    """A dataset or episode is malformed (NaN, bad action, length mismatch, ...)."""


class FormatError(CkilError, ValueError):
    """A file is not in the expected format or has an unsupported format version."""


class NotResultsFileError(FormatError):
    """A file given as a results file is some other file: its first row is not a ckil
    results row, so ckil neither reads nor modifies it. Readers that accept another format
    too (the CKIL study's rows) catch this class, never the message's text."""


class ConfigError(CkilError, ValueError):
    """A configuration value is invalid (unknown key, wrong type, out of range)."""


class DivergenceError(CkilError, RuntimeError):
    """Training produced a non-finite value; the message names the term that blew up."""


class IntegrityError(FormatError):
    """A file's checksum does not match its contents, or its values are impossible (non-finite
    weights, a non-positive standard deviation): it was corrupted or altered."""


class OutputError(CkilError, OSError):
    """An output path cannot be written (a directory, read-only, one of the command's inputs)."""


class LockError(CkilError, RuntimeError):
    """Another process holds the lock on a results file."""


class CheckpointError(CkilError, ValueError):
    """A training checkpoint belongs to another training (other data, config or seeds), does
    not fit the state being resumed, or the learner cannot be checkpointed."""


def first_line(err: BaseException) -> str:
    """The first non-blank line of an error's message, stripped, or its type's name when it
    has none: what a one-line error built from a library's exception quotes (a message that
    opens with a newline, as some of numpy's and torch's do, still gives its text)."""
    for line in str(err).splitlines():
        if line.strip():
            return line.strip()
    return type(err).__name__


def described(err: BaseException) -> str:
    """``"Type: first line"`` of an error, or ``"Type"`` when its message is empty."""
    name = type(err).__name__
    return f"{name}: {first_line(err)}" if str(err).strip() else name
