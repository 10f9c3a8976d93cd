"""Checkpoints of a training in progress: save every N updates, resume after a kill.

``Learner.fit(data, checkpoint=PATH, checkpoint_every=N)`` (and ``fit_many``) writes the
whole training state to ``PATH`` every N updates of a stage and once when training ends. If
``PATH`` exists when the fit starts, the fit resumes from it: the learner's state is built
again from the data and config (``init_state``, which is deterministic), every mutable part
of it is overwritten with the saved values, and training continues at the saved stage and
update, so that the result equals an uninterrupted run's (the tests check it bitwise).

What is saved
-------------
* the position: stage index and name, the next update, the stage's length, and the
  training time so far;
* the runs: each run's numpy generator state, its torch generator state and its training
  log (records and info);
* the learner's state, walked field by field (dataclasses and plain objects): every tensor
  (stacked parameters, target networks, buffers, permutations), every optimiser's
  ``state_dict``, every ``nn.Module``'s ``state_dict``, numpy arrays and JSON values
  (counters, flags). Data-derived constants of known types (:class:`RunData`,
  :class:`~ckil.data.transitions.Transitions`, the CKDE statistics, configs) are skipped:
  ``init_state`` rebuilds them from the data.

A checkpoint records a fingerprint of what it belongs to (algorithm, validated config,
seeds, and the SHA-256 of every data array); resuming from a checkpoint of other data,
config or seeds is refused with a one-line :class:`~ckil.errors.CheckpointError`, and so is
a checkpoint whose saved state does not fit the state this ckil builds.

Format: one ``.safetensors`` file (format ``ckil-checkpoint``, version 1). The tensors are
the state's tensors; the header's metadata holds one JSON string with everything else and
the SHA-256 of the tensor bytes. Written atomically (:mod:`ckil.fileio`); loading parses
JSON and reads tensors, and never executes code from the file.

A learner whose stages compute between them from what the previous stage trained (DSFN's
max-margin loop) cannot be resumed this way and says so (``checkpointable = False``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ckil.errors import CheckpointError, FormatError, IntegrityError, first_line

__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "Position", "checkpoint_progress", "fingerprint"]

CHECKPOINT_FORMAT = "ckil-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class Position:
    """Where a training stands: stage ``stage`` (its name ``name``) has run ``step`` of its
    ``steps`` updates (``steps`` is ``None`` in checkpoints written before ckil recorded it;
    resuming never reads it, it only says how far along a saved training is)."""

    stage: int = 0
    name: str = ""
    step: int = 0
    steps: int | None = None


def fingerprint(algo: str, config: dict[str, Any], seeds: Any, data: Any) -> str:
    """SHA-256 of what a checkpoint belongs to: the algorithm, its validated config, the
    runs' seeds and every array of every run's data."""
    h = hashlib.sha256()
    from ckil.fileio import json_default

    h.update(
        json.dumps(
            {"algo": algo, "config": config, "seeds": [int(s) for s in seeds]},
            sort_keys=True,
            default=json_default,
        ).encode()
    )
    for d in data:
        for f in dataclasses.fields(d):
            v = getattr(d, f.name)
            h.update(f.name.encode())
            if isinstance(v, np.ndarray):
                h.update(str(v.dtype).encode() + str(v.shape).encode())
                h.update(np.ascontiguousarray(v).tobytes())
            else:
                h.update(repr(v).encode())
    return h.hexdigest()


# ---------------------------------------------------------------- the state tree
def _skipped(obj: Any) -> bool:
    """Data-derived constants that ``init_state`` rebuilds (never saved)."""
    from ckil.algorithms.engine import RunData, Runs
    from ckil.data.transitions import Transitions
    from ckil.density.ckde import BalanceStatistics

    if isinstance(obj, RunData | Transitions | BalanceStatistics | Runs):
        return True
    if isinstance(obj, types.FunctionType | types.MethodType | functools.partial):
        return True
    return dataclasses.is_dataclass(obj) and bool(obj.__dataclass_params__.frozen)  # type: ignore[union-attr]


class _Encoder:
    """Turns a state into a JSON tree and a dict of tensors (keys are the tree paths)."""

    def __init__(self) -> None:
        self.tensors: dict[str, torch.Tensor] = {}
        self.seen: dict[int, str] = {}
        self.keep: list[Any] = []  # keeps encoded objects alive so that ids stay unique

    def tensor(self, t: torch.Tensor, path: str) -> dict[str, Any]:
        self.tensors[path] = t.detach().clone().contiguous()
        return {"t": path}

    def __call__(self, obj: Any, path: str) -> Any:
        if obj is None or isinstance(obj, bool | int | float | str):
            return obj
        if isinstance(obj, np.generic):
            return obj.item()
        if id(obj) in self.seen:
            return {"ref": self.seen[id(obj)]}
        self.seen[id(obj)] = path
        self.keep.append(obj)
        if isinstance(obj, torch.Tensor):
            return self.tensor(obj, path)
        if isinstance(obj, np.ndarray):
            if obj.dtype == object:
                raise CheckpointError(f"cannot checkpoint an object array at {path}")
            self.tensors[path] = torch.from_numpy(np.ascontiguousarray(obj).copy())
            return {"a": path}
        if isinstance(obj, torch.Generator):
            return {"g": self.tensor(obj.get_state(), path)["t"]}
        if isinstance(obj, np.random.Generator):
            return {"r": obj.bit_generator.state}
        if isinstance(obj, torch.optim.Optimizer):
            return {"opt": self.plain(obj.state_dict(), path)}
        if isinstance(obj, nn.Module):
            return {"m": self.plain(obj.state_dict(), path)}
        if isinstance(obj, list | tuple):
            return {"l": [self(v, f"{path}.{i}") for i, v in enumerate(obj)]}
        if isinstance(obj, dict):
            if all(isinstance(k, str) for k in obj):
                return {"d": {k: self(v, f"{path}.{k}") for k, v in obj.items()}}
            raise CheckpointError(f"cannot checkpoint a dict with non-string keys at {path}")
        if _skipped(obj):
            return {"skip": type(obj).__name__}
        if dataclasses.is_dataclass(obj):
            names = [f.name for f in dataclasses.fields(obj)]
        elif hasattr(obj, "__dict__"):
            names = list(vars(obj))
        else:
            raise CheckpointError(f"cannot checkpoint a {type(obj).__name__} at {path}")
        return {
            "o": type(obj).__name__,
            "f": {n: self(getattr(obj, n), f"{path}.{n}") for n in names},
        }

    def plain(self, obj: Any, path: str) -> Any:
        """A state_dict (nested dicts, lists, tensors, numbers; int keys allowed)."""
        if isinstance(obj, torch.Tensor):
            return self.tensor(obj, path)
        if isinstance(obj, dict):
            return {"dk": [[k, self.plain(v, f"{path}.{k}")] for k, v in obj.items()]}
        if isinstance(obj, list | tuple):
            return {
                "l": [self.plain(v, f"{path}.{i}") for i, v in enumerate(obj)],
                "tuple": isinstance(obj, tuple),
            }
        if obj is None or isinstance(obj, bool | int | float | str):
            return obj
        raise CheckpointError(f"cannot checkpoint a {type(obj).__name__} at {path}")


class _Decoder:
    """Writes a saved tree back into a freshly built state (in place where it can)."""

    def __init__(self, path: Path, tensors: dict[str, torch.Tensor]) -> None:
        self.path = path
        self.tensors = tensors

    def fail(self, where: str, what: str) -> CheckpointError:
        return CheckpointError(
            f"{self.path}: the checkpoint does not fit this training's state ({what} at "
            f"{where}); it was written by another ckil version or another learner"
        )

    def tensor(self, key: Any, where: str) -> torch.Tensor:
        if not isinstance(key, str) or key not in self.tensors:
            raise self.fail(where, "a missing tensor")
        return self.tensors[key]

    def __call__(self, cur: Any, enc: Any, where: str) -> Any:
        """The restored value of ``cur`` (the same object where it is mutable)."""
        if not isinstance(enc, dict):
            if enc is not None and not isinstance(enc, bool | int | float | str):
                raise self.fail(where, "a malformed value")
            if isinstance(cur, bool | int | float | str | np.generic) or cur is None:
                return enc
            raise self.fail(where, f"a number where the state has a {type(cur).__name__}")
        if "ref" in enc or "skip" in enc:
            return cur
        if "t" in enc:
            t = self.tensor(enc["t"], where)
            if not isinstance(cur, torch.Tensor) or cur.shape != t.shape or cur.dtype != t.dtype:
                raise self.fail(where, "a tensor of another shape or dtype")
            with torch.no_grad():
                cur.copy_(t)
            return cur
        if "a" in enc:
            t = self.tensor(enc["a"], where)
            if not isinstance(cur, np.ndarray) or tuple(cur.shape) != tuple(t.shape):
                raise self.fail(where, "an array of another shape")
            return t.numpy().astype(cur.dtype, copy=True)
        if "g" in enc:
            if not isinstance(cur, torch.Generator):
                raise self.fail(where, "a generator")
            cur.set_state(self.tensor(enc["g"], where))
            return cur
        if "r" in enc:
            if not isinstance(cur, np.random.Generator):
                raise self.fail(where, "a numpy generator")
            try:
                cur.bit_generator.state = enc["r"]
            except (TypeError, ValueError, KeyError) as err:
                raise self.fail(where, f"a bad generator state ({err})") from None
            return cur
        if "opt" in enc or "m" in enc:
            kind = torch.optim.Optimizer if "opt" in enc else nn.Module
            if not isinstance(cur, kind):
                raise self.fail(where, f"a {kind.__name__}")
            try:
                cur.load_state_dict(self.plain(enc["opt" if "opt" in enc else "m"], where))
            except (RuntimeError, ValueError, KeyError, TypeError) as err:
                msg = first_line(err)
                raise self.fail(
                    where, f"a {kind.__name__} state that does not load: {msg}"
                ) from None
            return cur
        if "l" in enc:
            items = enc["l"]
            if not isinstance(cur, list | tuple) or not isinstance(items, list):
                raise self.fail(where, "a list")
            if len(cur) != len(items):
                raise self.fail(where, f"a list of {len(items)} items, not {len(cur)}")
            new = [self(c, e, f"{where}.{i}") for i, (c, e) in enumerate(zip(cur, items))]
            if isinstance(cur, tuple):
                return tuple(new)
            cur[:] = new
            return cur
        if "d" in enc:
            items = enc["d"]
            if not isinstance(cur, dict) or not isinstance(items, dict):
                raise self.fail(where, "a dict")
            if set(cur) != set(items):
                # a dict that training fills (e.g. log info) is replaced by the saved one
                return {k: self.plain(v, f"{where}.{k}") for k, v in items.items()}
            for k, e in items.items():
                cur[k] = self(cur[k], e, f"{where}.{k}")
            return cur
        if "o" in enc:
            fields = enc.get("f")
            if type(cur).__name__ != enc["o"] or not isinstance(fields, dict):
                raise self.fail(where, f"a {enc['o']} where the state has a {type(cur).__name__}")
            for name, e in fields.items():
                if not hasattr(cur, name):
                    raise self.fail(where, f"an unknown field {name!r}")
                value = self(getattr(cur, name), e, f"{where}.{name}")
                if value is not getattr(cur, name):
                    object.__setattr__(cur, name, value)
            return cur
        raise self.fail(where, "a malformed entry")

    def plain(self, enc: Any, where: str) -> Any:
        """A state_dict (or JSON value) from its encoding."""
        if not isinstance(enc, dict):
            return enc
        if "t" in enc:
            return self.tensor(enc["t"], where).clone()
        if "dk" in enc:
            return {k: self.plain(v, f"{where}.{k}") for k, v in enc["dk"]}
        if "d" in enc:
            return {k: self.plain(v, f"{where}.{k}") for k, v in enc["d"].items()}
        if "l" in enc:
            items = [self.plain(v, f"{where}.{i}") for i, v in enumerate(enc["l"])]
            return tuple(items) if enc.get("tuple") else items
        return {k: self.plain(v, f"{where}.{k}") for k, v in enc.items()}


# -------------------------------------------------------------------- the file
def _header(p: Path, raw: bytes) -> dict[str, Any]:
    """The ckil header of a checkpoint file from its safetensors header bytes ``raw``;
    refuses a file that is not a ckil checkpoint of this format version."""
    try:
        meta = json.loads(raw).get("__metadata__") or {}
        header = json.loads(meta["ckil"])
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
        raise FormatError(f"{p} is not a ckil checkpoint file") from None
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        raise FormatError(f"{p} is not a ckil checkpoint file")
    if header.get("format_version") != CHECKPOINT_VERSION:
        raise FormatError(
            f"{p} has checkpoint format version {header.get('format_version')!r}; this ckil "
            f"reads version {CHECKPOINT_VERSION}"
        )
    return header


def checkpoint_progress(path: str | os.PathLike[str]) -> tuple[Position, float]:
    """Where the training saved in the checkpoint at ``path`` stands, and the training time
    in seconds it holds, read from its header alone (not its tensors, nor their checksum:
    :meth:`Checkpoint.load` checks those when the training resumes); raises
    :class:`FormatError` for a file that is not a ckil checkpoint."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            n = int.from_bytes(f.read(8), "little")
            if n > p.stat().st_size - 8:  # not a safetensors file: no header of that length
                raise FormatError(f"{p} is not a ckil checkpoint file")
            raw = f.read(n)
    except OSError:
        raise FormatError(f"{p} is not a ckil checkpoint file") from None
    header = _header(p, raw)
    try:
        return _position(header), float(header["elapsed_s"])
    except (KeyError, TypeError, ValueError):
        raise FormatError(f"{p}: malformed checkpoint (position, elapsed_s)") from None


def _position(header: dict[str, Any]) -> Position:
    """The header's position; raises ``TypeError`` for a malformed one."""
    pos = Position(**header["position"])
    counts = (pos.stage, pos.step, 0 if pos.steps is None else pos.steps)
    if not isinstance(pos.name, str) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in counts
    ):
        raise TypeError("position")
    return pos


@dataclass
class Saved:
    """A loaded checkpoint."""

    position: Position
    elapsed_s: float
    header: dict[str, Any]
    tensors: dict[str, torch.Tensor]
    path: Path

    def restore_logs(self, runs: Any) -> None:
        """The runs' training logs (before ``init_state``, which may read them)."""
        from ckil.algorithms.base import TrainingLog

        logs = self.header["runs"]["logs"]
        if not isinstance(logs, list) or len(logs) != len(runs.logs):
            raise CheckpointError(f"{self.path}: the checkpoint holds another number of runs")
        runs.logs[:] = [
            TrainingLog(list(x.get("records", [])), dict(x.get("info", {}))) for x in logs
        ]

    def restore_state(self, state: Any, runs: Any) -> None:
        """Every saved value into the freshly built ``state`` and the runs' generators."""
        dec = _Decoder(self.path, self.tensors)
        r = self.header["runs"]
        dec(runs.rngs, r["numpy"], "runs.numpy")
        dec(runs.generators, r["torch"], "runs.torch")
        self.restore_logs(runs)
        dec(state, self.header["state"], "state")


class Checkpoint:
    """Where a training saves itself, how often, and what it belongs to."""

    def __init__(self, path: str | os.PathLike[str], every: int, fingerprint: str, algo: str):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise CheckpointError(f"checkpoint_every must be a positive integer, got {every!r}")
        self.path = Path(path)
        self.every = every
        self.fingerprint = fingerprint
        self.algo = algo

    def save(self, position: Position, state: Any, runs: Any, elapsed_s: float) -> Path:
        from safetensors.torch import save

        from ckil import __version__
        from ckil.fileio import atomic_write_bytes, json_default

        enc = _Encoder()
        runs_tree = {
            "seeds": list(runs.seeds),
            "numpy": enc(runs.rngs, "runs.numpy"),
            "torch": enc(runs.generators, "runs.torch"),
            "logs": [log.to_dict() for log in runs.logs],
        }
        tree = enc(state, "state")
        tensors = enc.tensors
        body = save(tensors)
        n = int.from_bytes(body[:8], "little")
        header = {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "ckil_version": __version__,
            "algo": self.algo,
            "fingerprint": self.fingerprint,
            "position": dataclasses.asdict(position),
            "elapsed_s": float(elapsed_s),
            "runs": runs_tree,
            "state": tree,
            "tensors_sha256": hashlib.sha256(body[8 + n :]).hexdigest(),
        }
        blob = save(tensors, metadata={"ckil": json.dumps(header, default=json_default)})
        return atomic_write_bytes(self.path, blob)

    def load(self) -> Saved | None:
        """The saved checkpoint, ``None`` when there is none yet; refuses another
        training's checkpoint and any file that is not a sound ckil checkpoint."""
        from safetensors.torch import load

        p = self.path
        if not p.exists():
            return None
        if p.is_dir():
            raise FormatError(f"{p} is a directory, not a checkpoint file")
        try:
            blob = p.read_bytes()
        except OSError:
            raise FormatError(f"{p} is not a ckil checkpoint file") from None
        n = int.from_bytes(blob[:8], "little")
        header = _header(p, blob[8 : 8 + n])
        if header.get("algo") != self.algo or header.get("fingerprint") != self.fingerprint:
            raise CheckpointError(
                f"{p} is the checkpoint of another training (algorithm {header.get('algo')!r}, "
                "or other data, config or seeds); delete it or choose another checkpoint path"
            )
        if hashlib.sha256(blob[8 + n :]).hexdigest() != header.get("tensors_sha256"):
            raise IntegrityError(f"{p}: the tensor bytes do not match the checkpoint's checksum")
        try:
            tensors = load(blob)
            pos = _position(header)
            elapsed = float(header["elapsed_s"])
            if not isinstance(header["runs"]["logs"], list) or "state" not in header:
                raise KeyError("runs")
        except Exception as err:  # safetensors' own error types, malformed header fields
            raise FormatError(f"{p}: malformed checkpoint ({type(err).__name__})") from None
        return Saved(pos, elapsed, header, tensors, p)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
