"""Policies: the :class:`Policy` protocol, MLP and tabular policies, and save/load.

Every policy maps a batch of observations ``(B, d)`` (or one observation ``(d,)``) to
actions with ``predict(obs, deterministic=True)`` and to ``(B, n_actions)`` probabilities with
``action_probabilities(obs)``. Anything with those two methods can be evaluated.

Save format
-----------
One ``.safetensors`` file. The tensors are the weights; the header's metadata holds one
JSON string under ``"ckil"`` with ``format`` (``"ckil-policy"``), ``format_version``, the
ckil version, the policy kind and architecture, and the training algorithm's name and
config. Loading parses JSON and reads tensors; it never executes code.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ckil.errors import FormatError

POLICY_FORMAT = "ckil-policy"
POLICY_FORMAT_VERSION = 1

__all__ = [
    "EpsilonPerturbed",
    "MLPPolicy",
    "Policy",
    "RandomPolicy",
    "TabularPolicy",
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


def _batch(obs: np.ndarray, obs_dim: int | None = None) -> tuple[np.ndarray, bool]:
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


class _PolicyBase:
    """Shared ``predict`` built on ``action_probabilities`` / ``scores``."""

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
        x, single = _batch(obs, self.obs_dim)
        if deterministic:
            a = np.argmax(self.scores(x), axis=1).astype(np.int64)
        else:
            a = sample_actions(self.action_probabilities(x), rng)
        return a[:1].reshape(()) if single else a


class RandomPolicy(_PolicyBase):
    """Uniformly random actions (the paper's random reference level)."""

    def __init__(self, n_actions: int, seed: int | None = None) -> None:
        self.n_actions = int(n_actions)
        self._rng = np.random.default_rng(seed)

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        x, _ = _batch(obs)
        return np.full((x.shape[0], self.n_actions), 1.0 / self.n_actions)

    def predict(
        self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        # A random policy is random even when asked for its "deterministic" action.
        x, single = _batch(obs)
        a = np.asarray((rng or self._rng).integers(self.n_actions, size=x.shape[0]), dtype=np.int64)
        return a[:1].reshape(()) if single else a


class EpsilonPerturbed(_PolicyBase):
    """``policy`` whose action is replaced by a uniformly random one with probability ``epsilon``:
    probabilities ``(1 - epsilon) p + epsilon / n_actions``. (Rollouts apply the same
    perturbation through their ``epsilon`` argument; this class exposes its probabilities,
    e.g. for the KL metric against an epsilon-perturbed expert.)"""

    def __init__(self, policy: Any, epsilon: float) -> None:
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


class MLPPolicy(_PolicyBase):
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

        x, _ = _batch(obs, self.obs_dim)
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


class TabularPolicy(_PolicyBase):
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
        x, _ = _batch(obs, self.obs_dim)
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


def _save(
    path: str | os.PathLike[str],
    spec: dict[str, Any],
    tensors: dict[str, Any],
    algo: str | None,
    config: dict[str, Any],
) -> Path:
    from safetensors.torch import save_file

    from ckil import __version__

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "ckil_version": __version__,
        "policy": spec,
        "algo": algo,
        "config": config,
    }
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"ckil": json.dumps(header)})
    os.replace(tmp, path)
    return path


_KINDS: dict[str, Any] = {"mlp": MLPPolicy, "tabular": TabularPolicy}


def read_policy_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of a saved policy, validated, without loading weights."""
    from safetensors import safe_open

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as err:  # safetensors raises its own error types
        raise FormatError(
            f"{path} is not a ckil policy file ({type(err).__name__}: {err})"
        ) from None
    if "ckil" not in meta:
        raise FormatError(f"{path} is a safetensors file but not a ckil policy (no 'ckil' header)")
    try:
        header = json.loads(meta["ckil"])
    except json.JSONDecodeError:
        header = None
    if not isinstance(header, dict) or header.get("format") != POLICY_FORMAT:
        raise FormatError(f"{path} is not a ckil policy file")
    if header.get("format_version") != POLICY_FORMAT_VERSION:
        raise FormatError(
            f"{path} has policy format version {header.get('format_version')}; "
            f"this ckil reads version {POLICY_FORMAT_VERSION}"
        )
    return dict(header)


def load_policy(path: str | os.PathLike[str]) -> Any:
    """Load a policy written by ``policy.save(path)``. Executes no code from the file."""
    from safetensors.torch import load_file

    header = read_policy_header(path)
    spec = header["policy"]
    cls = _KINDS.get(spec.get("kind"))
    if cls is None:
        raise FormatError(f"{path}: unknown policy kind {spec.get('kind')!r}")
    tensors = load_file(str(path))
    try:
        pol = cls._from_file(spec, tensors, header.get("algo"), header.get("config") or {})
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        # Missing or mis-shaped tensors, or a header field of the wrong type.
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise FormatError(f"{path}: malformed {spec.get('kind')} policy ({msg})") from None
    pol.ckil_version = header.get("ckil_version")
    return pol
