"""Policies: the :class:`Policy` protocol, MLP and tabular policies, and save/load.

Every policy maps a batch of observations ``(B, d)`` (or one observation ``(d,)``) to
actions with ``predict(obs, deterministic=True)`` and to ``(B, n_actions)`` probabilities with
``action_probabilities(obs)``. Anything with those two methods can be evaluated.

Save format
-----------
One ``.safetensors`` file. The tensors are the weights; the header's metadata holds one
JSON string under ``"ckil"`` with ``format`` (``"ckil-policy"``), ``format_version``, the
ckil version, the policy kind and architecture, the training algorithm's name and config,
and (format version 2) ``tensors_sha256``, the SHA-256 of the file's tensor bytes (the
safetensors data section). Loading parses JSON and reads tensors; it never executes code.

Loading trusts nothing in the file (:func:`load_policy`):

1. the file size is capped (:data:`MAX_POLICY_BYTES`), then the header and the tensors'
   names, shapes and dtypes are read with ``safe_open`` (no tensor data yet);
2. the architecture is *derived from the tensor shapes* (an MLP's layer widths, a table's
   size) and checked against the header and against the caps :data:`MAX_LAYERS`,
   :data:`MAX_WIDTH`, :data:`MAX_PARAMS` and ``ckil.data.MAX_ACTIONS``, before anything is
   allocated;
3. the SHA-256 of the tensor bytes is compared with ``tensors_sha256`` (files of format
   version 1, written before the checksum existed -- the shipped zoo experts among them --
   have none and skip this step only);
4. every weight must be finite, every ``obs_std`` positive, a tabular policy's rows must be
   probability vectors.

Any failure is a :class:`~ckil.errors.FormatError` (:class:`~ckil.errors.IntegrityError`
for a checksum mismatch or impossible values) naming the file and the problem. Saving is
atomic (:mod:`ckil.fileio`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ckil.errors import FormatError, IntegrityError, described, first_line

POLICY_FORMAT = "ckil-policy"
POLICY_FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: before tensors_sha256 existed; still loaded, unchecked hash

MAX_POLICY_BYTES = 2**30
"""Largest policy file :func:`load_policy` reads (1 GiB)."""
MAX_LAYERS = 64
"""Most linear layers an MLP policy may have."""
MAX_WIDTH = 2**16
"""Widest layer (and largest observation dimension) an MLP policy may have."""
MAX_PARAMS = 10**8
"""Most numbers (weights, or table entries) a policy may hold."""

__all__ = [
    "EpsilonPerturbed",
    "MLPPolicy",
    "Policy",
    "PolicyBase",
    "RandomPolicy",
    "TabularPolicy",
    "as_batch",
    "load_policy",
]


@runtime_checkable
class Policy(Protocol):
    """What :func:`ckil.evaluation.evaluate` needs from a policy."""

    n_actions: int

    def predict(
        self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None
    ) -> np.ndarray: ...

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray: ...


def as_batch(obs: np.ndarray, obs_dim: int | None = None) -> tuple[np.ndarray, bool]:
    """``obs`` as a float64 ``(n, obs_dim)`` batch, and whether it was one observation."""
    x = np.asarray(obs, dtype=np.float64)
    single = x.ndim == 1
    if single:
        x = x[None]
    x = x.reshape(x.shape[0], int(np.prod(x.shape[1:])))
    if obs_dim is not None and x.shape[1] != obs_dim:
        raise ValueError(f"policy expects observations of dimension {obs_dim}, got {x.shape[1]}")
    return x, single


def sample_actions(probs: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """One categorical draw per row of ``probs``."""
    rng = rng if rng is not None else np.random.default_rng()
    u = np.asarray(rng.random(probs.shape[0]))[:, None]
    cdf = np.cumsum(probs, axis=1)
    return np.minimum((u > cdf).sum(axis=1), probs.shape[1] - 1).astype(np.int64)


class PolicyBase:
    """Base of the concrete policies: a shared ``predict`` built on
    ``action_probabilities`` / ``scores``."""

    n_actions: int
    obs_dim: int | None = None

    def scores(self, obs: np.ndarray) -> np.ndarray:
        """Per-action scores whose argmax is the deterministic action."""
        return self.action_probabilities(obs)

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must define action_probabilities")

    def predict(
        self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        x, single = as_batch(obs, self.obs_dim)
        if deterministic:
            a = np.argmax(self.scores(x), axis=1).astype(np.int64)
        else:
            a = sample_actions(self.action_probabilities(x), rng)
        return a[:1].reshape(()) if single else a


class RandomPolicy(PolicyBase):
    """Uniformly random actions (the paper's random reference level)."""

    def __init__(self, n_actions: int, seed: int | None = None) -> None:
        self.n_actions = int(n_actions)
        self._rng = np.random.default_rng(seed)

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        x, _ = as_batch(obs)
        return np.full((x.shape[0], self.n_actions), 1.0 / self.n_actions)

    def predict(
        self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        # A random policy is random even when asked for its "deterministic" action.
        x, single = as_batch(obs)
        a = np.asarray((rng or self._rng).integers(self.n_actions, size=x.shape[0]), dtype=np.int64)
        return a[:1].reshape(()) if single else a


class EpsilonPerturbed(PolicyBase):
    """``policy`` whose action is replaced by a uniformly random one with probability ``epsilon``:
    probabilities ``(1 - epsilon) p + epsilon / n_actions``. (Rollouts apply the same
    perturbation through their ``epsilon`` argument; this class exposes its probabilities,
    e.g. for the KL metric against an epsilon-perturbed expert.)"""

    def __init__(self, policy: Policy, epsilon: float) -> None:
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.policy = policy
        self.epsilon = float(epsilon)
        self.n_actions = int(policy.n_actions)
        self.obs_dim = getattr(policy, "obs_dim", None)

    def scores(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy.action_probabilities(obs), np.float64)

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        p = np.asarray(self.policy.action_probabilities(obs), np.float64)
        return (1.0 - self.epsilon) * p + self.epsilon / self.n_actions


_ACTIVATIONS = ("relu", "elu", "tanh")


class MLPPolicy(PolicyBase):
    """A categorical policy from an MLP over (optionally standardised) observations.

    ``logits = net((obs - obs_mean) / obs_std) / temperature``; with ``obs_clip = c`` the
    standardised observation is first clipped to ``[-c, c]`` (as SB3's VecNormalize does;
    ``None``, the default, clips nothing). For policies read out from
    Q-values (IQ-Learn, AVRIL, ...) ``net`` outputs Q and ``temperature`` is the soft-max
    temperature; the deterministic action is ``argmax Q`` either way.
    """

    kind = "mlp"

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "elu",
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        temperature: float = 1.0,
        algo: str | None = None,
        config: dict[str, Any] | None = None,
        net: Any = None,
        obs_clip: float | None = None,
    ) -> None:
        import torch

        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}")
        self.obs_dim = int(obs_dim)
        self.n_actions = int(n_actions)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.temperature = float(temperature)
        self.obs_clip = None if obs_clip is None else float(obs_clip)
        if self.obs_clip is not None and not self.obs_clip > 0:
            raise ValueError(f"obs_clip must be > 0 or None, got {obs_clip}")
        self.algo = algo
        self.config = dict(config or {})
        self.net = (
            net
            if net is not None
            else build_mlp(self.obs_dim, self.n_actions, self.hidden, activation)
        )
        mean = np.zeros(self.obs_dim) if obs_mean is None else np.asarray(obs_mean, np.float64)
        std = np.ones(self.obs_dim) if obs_std is None else np.asarray(obs_std, np.float64)
        self.obs_mean = torch.as_tensor(mean, dtype=torch.float32)
        self.obs_std = torch.as_tensor(std, dtype=torch.float32)

    # -------------------------------------------------------------- torch side
    def normalize(self, x: Any) -> Any:
        z = (x - self.obs_mean) / self.obs_std
        if self.obs_clip is not None:
            z = z.clamp(-self.obs_clip, self.obs_clip)
        return z

    def logits_t(self, x: Any) -> Any:
        """Torch logits of a float32 tensor batch (differentiable)."""
        return self.net(self.normalize(x)) / self.temperature

    # -------------------------------------------------------------- numpy side
    def _forward(self, obs: np.ndarray) -> np.ndarray:
        import torch

        x, _ = as_batch(obs, self.obs_dim)
        with torch.no_grad():
            return (
                self.net(self.normalize(torch.from_numpy(x.astype(np.float32))))
                .numpy()
                .astype(np.float64)
            )

    def scores(self, obs: np.ndarray) -> np.ndarray:
        return self._forward(obs)

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        z = self._forward(obs) / self.temperature
        z = z - z.max(axis=1, keepdims=True)
        p = np.exp(z)
        return p / p.sum(axis=1, keepdims=True)

    # ------------------------------------------------------------------ files
    def _spec(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "hidden": list(self.hidden),
            "activation": self.activation,
            "temperature": self.temperature,
            "obs_clip": self.obs_clip,
        }

    def _tensors(self) -> dict[str, Any]:
        t = {f"net.{k}": v.detach().contiguous() for k, v in self.net.state_dict().items()}
        t["obs_mean"] = self.obs_mean.contiguous()
        t["obs_std"] = self.obs_std.contiguous()
        return t

    def save(self, path: str | os.PathLike[str]) -> Path:
        return _save(path, self._spec(), self._tensors(), self.algo, self.config)

    @classmethod
    def _from_file(
        cls, spec: dict[str, Any], tensors: dict[str, Any], algo: str | None, config: dict[str, Any]
    ) -> MLPPolicy:
        pol = cls(
            spec["obs_dim"],
            spec["n_actions"],
            spec["hidden"],
            spec["activation"],
            tensors["obs_mean"].numpy(),
            tensors["obs_std"].numpy(),
            spec.get("temperature", 1.0),
            algo,
            config,
            obs_clip=spec.get("obs_clip"),
        )
        state = {k[len("net.") :]: v for k, v in tensors.items() if k.startswith("net.")}
        pol.net.load_state_dict(state)
        return pol


def build_mlp(in_dim: int, out_dim: int, hidden: Sequence[int], activation: str = "elu") -> Any:
    """``Linear -> act -> ... -> Linear`` with PyTorch's default initialisation."""
    from torch import nn

    act = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}[activation]
    layers: list[Any] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, int(h)), act()]
        d = int(h)
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class TabularPolicy(PolicyBase):
    """A table of action probabilities per discrete state, behind a grid discretiser."""

    kind = "tabular"

    def __init__(
        self,
        probs: np.ndarray,
        discretizer: Any,
        algo: str | None = None,
        config: dict[str, Any] | None = None,
    ) -> None:
        probs = np.asarray(probs, dtype=np.float64)
        self.table = probs
        self.n_actions = int(probs.shape[1])
        self.discretizer = discretizer
        self.obs_dim = len(discretizer.bins)
        self.algo = algo
        self.config = dict(config or {})

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        x, _ = as_batch(obs, self.obs_dim)
        return self.table[self.discretizer.index(x)]

    def save(self, path: str | os.PathLike[str]) -> Path:
        import torch

        spec = {"kind": self.kind, "n_actions": self.n_actions, "grid": self.discretizer.to_dict()}
        return _save(path, spec, {"table": torch.as_tensor(self.table)}, self.algo, self.config)

    @classmethod
    def _from_file(
        cls, spec: dict[str, Any], tensors: dict[str, Any], algo: str | None, config: dict[str, Any]
    ) -> TabularPolicy:
        from ckil.envs.grid import GridDiscretizer

        g = spec["grid"]
        disc = GridDiscretizer(tuple(g["low"]), tuple(g["high"]), tuple(g["bins"]))
        return cls(tensors["table"].numpy(), disc, algo, config)


def _data_section(blob: bytes) -> bytes:
    """The tensor bytes of a serialised safetensors file (everything after its header)."""
    n = int.from_bytes(blob[:8], "little")
    return blob[8 + n :]


def _save(
    path: str | os.PathLike[str],
    spec: dict[str, Any],
    tensors: dict[str, Any],
    algo: str | None,
    config: dict[str, Any],
) -> Path:
    from safetensors.torch import save

    from ckil import __version__
    from ckil.fileio import atomic_write_bytes, json_default

    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    body = _data_section(save(tensors))  # the data section does not depend on the header
    header = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "ckil_version": __version__,
        "policy": spec,
        "algo": algo,
        "config": config,
        "tensors_sha256": hashlib.sha256(body).hexdigest(),
    }
    blob = save(tensors, metadata={"ckil": json.dumps(header, default=json_default)})
    if _data_section(blob) != body:  # pragma: no cover - would be a safetensors change
        raise RuntimeError("safetensors data section changed with its header")
    return atomic_write_bytes(path, blob)


_KINDS: dict[str, Any] = {"mlp": MLPPolicy, "tabular": TabularPolicy}
_DTYPES = {"F32": 4, "F64": 8}


def _inspect(path: Path) -> tuple[dict[str, str], dict[str, tuple[tuple[int, ...], str]]]:
    """(metadata, {tensor name: (shape, dtype)}) read with ``safe_open``: no tensor data."""
    from safetensors import safe_open

    if not path.exists():
        raise FileNotFoundError(f"policy file not found: {path}")
    if path.is_dir():
        raise FormatError(f"{path} is a directory, not a policy file")
    size = path.stat().st_size
    if size > MAX_POLICY_BYTES:
        raise FormatError(f"{path} is {size} bytes, over the {MAX_POLICY_BYTES} byte policy limit")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {}
            for k in f.keys():
                sl = f.get_slice(k)
                shapes[k] = (tuple(int(n) for n in sl.get_shape()), str(sl.get_dtype()))
    except Exception as err:  # safetensors raises its own error types for any bad file
        raise FormatError(f"{path} is not a ckil policy file ({described(err)})") from None
    return meta, shapes


def _header(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    if "ckil" not in meta:
        raise FormatError(f"{path} is a safetensors file but not a ckil policy (no 'ckil' header)")
    try:
        header = json.loads(meta["ckil"])
    except (json.JSONDecodeError, RecursionError):
        header = None
    if not isinstance(header, dict) or header.get("format") != POLICY_FORMAT:
        raise FormatError(f"{path} is not a ckil policy file")
    version = header.get("format_version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise FormatError(
            f"{path} has policy format version {version!r}; this ckil reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    spec = header.get("policy")
    if not isinstance(spec, dict):
        raise FormatError(f"{path}: the header has no 'policy' object describing the policy")
    if not isinstance(spec.get("kind"), str) or spec["kind"] not in _KINDS:
        raise FormatError(f"{path}: unknown policy kind {spec.get('kind')!r}")
    if header.get("algo") is not None and not isinstance(header["algo"], str):
        raise FormatError(f"{path}: header 'algo' must be a string or null")
    if header.get("config") is not None and not isinstance(header["config"], dict):
        raise FormatError(f"{path}: header 'config' must be an object or null")
    sha = header.get("tensors_sha256")
    if version >= 2 and not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
        raise FormatError(f"{path}: format version {version} needs a 'tensors_sha256' checksum")
    return dict(header)


def read_policy_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of a saved policy, validated, without loading weights."""
    path = Path(path)
    meta, _ = _inspect(path)
    return _header(path, meta)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_pos_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _check_mlp(path: Path, spec: dict[str, Any], shapes: dict[str, Any]) -> None:
    """Derive the MLP architecture from the tensor shapes; check it and the header."""
    from ckil.data.episodes import MAX_ACTIONS

    def bad(msg: str) -> FormatError:
        return FormatError(f"{path}: malformed mlp policy ({msg})")

    layers = sorted(
        {int(m.group(1)) for k in shapes if (m := re.fullmatch(r"net\.(\d+)\.(weight|bias)", k))}
    )
    expected = {"obs_mean", "obs_std"} | {
        f"net.{i}.{w}" for i in layers for w in ("weight", "bias")
    }
    if set(shapes) != expected:
        extra = sorted(set(shapes) - expected) or sorted(expected - set(shapes))
        raise bad(f"unexpected or missing tensor {extra[0]!r}")
    if not layers or len(layers) > MAX_LAYERS:
        raise bad(f"{len(layers)} linear layers; between 1 and {MAX_LAYERS} allowed")
    if layers != list(range(0, 2 * len(layers), 2)):
        raise bad(f"linear layers at positions {layers}; expected 0, 2, 4, ...")
    widths: list[int] = []
    params = 0
    for i in layers:
        w, b = shapes[f"net.{i}.weight"][0], shapes[f"net.{i}.bias"][0]
        if len(w) != 2 or b != (w[0],):
            raise bad(f"layer {i} has weight shape {w} and bias shape {b}")
        if widths and w[1] != widths[-1]:
            raise bad(f"layer {i} takes {w[1]} inputs but the layer before gives {widths[-1]}")
        if not widths:
            widths.append(w[1])
        widths.append(w[0])
        params += w[0] * (w[1] + 1)
    if any(not 1 <= x <= MAX_WIDTH for x in widths):
        raise bad(f"layer widths {widths} outside [1, {MAX_WIDTH}]")
    if params > MAX_PARAMS:
        raise bad(f"{params} weights, over the limit of {MAX_PARAMS}")
    obs_dim, n_actions, hidden = widths[0], widths[-1], widths[1:-1]
    if n_actions > MAX_ACTIONS:
        raise bad(f"{n_actions} actions, over the limit of {MAX_ACTIONS}")
    for k in ("obs_mean", "obs_std"):
        if shapes[k][0] != (obs_dim,):
            raise bad(f"{k} has shape {shapes[k][0]}, expected ({obs_dim},)")
    for k, v in (("obs_dim", obs_dim), ("n_actions", n_actions), ("hidden", hidden)):
        if k in spec and spec[k] != v:
            raise bad(f"header says {k} = {spec[k]!r} but the tensors give {v!r}")
    if spec.get("activation", "elu") not in _ACTIVATIONS:
        raise bad(f"activation {spec.get('activation')!r} is not one of {', '.join(_ACTIVATIONS)}")
    if not _is_pos_number(spec.get("temperature", 1.0)):
        raise bad(f"temperature must be a positive number, got {spec.get('temperature')!r}")
    if spec.get("obs_clip") is not None and not _is_pos_number(spec["obs_clip"]):
        raise bad(f"obs_clip must be a positive number or null, got {spec['obs_clip']!r}")
    spec.update(obs_dim=obs_dim, n_actions=n_actions, hidden=hidden)
    spec.setdefault("activation", "elu")


def _check_tabular(path: Path, spec: dict[str, Any], shapes: dict[str, Any]) -> None:
    from ckil.data.episodes import MAX_ACTIONS

    def bad(msg: str) -> FormatError:
        return FormatError(f"{path}: malformed tabular policy ({msg})")

    if set(shapes) != {"table"}:
        raise bad(f"expected one tensor 'table', got {sorted(shapes)}")
    shape = shapes["table"][0]
    if len(shape) != 2 or not 1 <= shape[1] <= MAX_ACTIONS or shape[0] < 1:
        raise bad(f"table shape {shape}; expected (states, actions <= {MAX_ACTIONS})")
    if shape[0] * shape[1] > MAX_PARAMS:
        raise bad(f"{shape[0] * shape[1]} table entries, over the limit of {MAX_PARAMS}")
    g = spec.get("grid")
    if not isinstance(g, dict) or not all(
        isinstance(g.get(k), list) for k in ("low", "high", "bins")
    ):
        raise bad("the header's 'grid' needs lists 'low', 'high' and 'bins'")
    if not all(_is_int(b) and b >= 1 for b in g["bins"]) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
        for x in g["low"] + g["high"]
    ):
        raise bad("grid 'bins' must be positive integers and 'low'/'high' finite numbers")
    if math.prod(g["bins"]) != shape[0]:
        raise bad(f"grid of {math.prod(g['bins'])} cells but the table has {shape[0]} rows")
    if "n_actions" in spec and spec["n_actions"] != shape[1]:
        raise bad(f"header says n_actions = {spec['n_actions']!r} but the table has {shape[1]}")


def _check_values(path: Path, spec: dict[str, Any], tensors: dict[str, Any]) -> None:
    import torch

    for k, t in sorted(tensors.items()):
        if not bool(torch.isfinite(t).all()):
            raise IntegrityError(f"{path}: tensor {k!r} holds NaN or infinite values")
    if spec["kind"] == "mlp" and not bool((tensors["obs_std"] > 0).all()):
        raise IntegrityError(
            f"{path}: obs_std must be positive, got {tensors['obs_std'].min():.3g}"
        )
    if spec["kind"] == "tabular":
        t = tensors["table"].double()
        if bool((t < 0).any()) or not bool(
            torch.allclose(t.sum(1), torch.ones(t.shape[0], dtype=t.dtype), atol=1e-6)
        ):
            raise IntegrityError(f"{path}: the table's rows are not probability vectors")


def load_policy(path: str | os.PathLike[str]) -> Any:
    """Load a policy written by ``policy.save(path)``. Executes no code from the file, and
    checks the file before building anything (see the module docstring)."""
    from safetensors.torch import load

    path = Path(path)
    meta, shapes = _inspect(path)
    header = _header(path, meta)
    spec = dict(header["policy"])
    for name, (_, dtype) in shapes.items():
        if dtype not in _DTYPES:
            raise FormatError(f"{path}: tensor {name!r} has dtype {dtype}; expected F32 or F64")
    if spec["kind"] == "mlp":
        _check_mlp(path, spec, shapes)
    else:
        _check_tabular(path, spec, shapes)
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise FormatError(f"cannot read policy file {path}: {err.strerror or err}") from None
    sha = header.get("tensors_sha256")
    if sha is not None and hashlib.sha256(_data_section(blob)).hexdigest() != sha:
        raise IntegrityError(
            f"{path}: the tensor bytes do not match the file's SHA-256 checksum; it is corrupt "
            "or was altered"
        )
    try:
        tensors = load(blob)
    except Exception as err:  # safetensors' own error types
        raise FormatError(f"{path}: unreadable tensors ({type(err).__name__})") from None
    _check_values(path, spec, tensors)
    try:
        pol = _KINDS[spec["kind"]]._from_file(
            spec, tensors, header.get("algo"), header.get("config") or {}
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        # A header field of the wrong type the checks above do not know about.
        msg = first_line(err)
        raise FormatError(f"{path}: malformed {spec.get('kind')} policy ({msg})") from None
    pol.ckil_version = header.get("ckil_version")
    return pol
