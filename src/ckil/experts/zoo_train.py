"""Train the shipped experts with Stable-Baselines3 and RL-Zoo hyperparameters (``[sb3]``).

``ckil experts train ENV`` runs :func:`train_expert`:

1. read the environment's entry of ``zoo/hyperparams.toml`` (the RL Baselines3 Zoo's tuned
   values, cited there);
2. build the SB3 algorithm on ``make_vec_env(ENV, n_envs)`` (Monitor-wrapped, as the zoo
   does), wrapped in ``VecNormalize`` with default arguments where the zoo says
   ``normalize: true``;
3. train for the zoo's ``n_timesteps`` with a progress bar, writing a checkpoint every
   ``checkpoint_every`` steps and at the end; a later call with the same work folder resumes
   from the last checkpoint;
4. convert the trained network to ckil's own :class:`~ckil.policies.MLPPolicy` (no SB3, no
   pickle needed to load it), check that it takes the SB3 model's deterministic action on
   many states, evaluate it on 300 episodes (seeds 10,000-10,299) and write the expert file
   ``ENV.safetensors`` and its card ``ENV.json``.

Choices where the zoo is silent
-------------------------------
* Seed: 0 (in the TOML file; ``--seed`` overrides). SB3 seeds Python, NumPy and torch
  globally from it inside the training process; ckil's own code never does.
* Checkpoints are ckil's own, not SB3's zip files (SB3's zip and replay-buffer files may
  unpickle objects): one ``torch.save`` dict of tensors and plain values -- the policy's and
  optimiser's ``state_dict``, the step and update counters, the VecNormalize statistics and,
  for DQN, the filled part of the replay buffer -- read back with
  ``torch.load(weights_only=True)``. Checkpoints are written at the start of a rollout, i.e.
  right after a gradient update, so no collected experience is lost except the partial
  episodes running in the environments at that moment.
* A resumed run is not bit-identical to an uninterrupted one: the environments restart
  their episodes (reseeded with ``seed + num_timesteps``) and the random generators are
  reseeded. It continues the same schedules (learning rate, exploration) to the same total.

Conversion to :class:`~ckil.policies.MLPPolicy`
-----------------------------------------------
* DQN: the online Q network ``policy.q_net.q_net`` (Linear-ReLU-...-Linear); the
  deterministic action is ``argmax Q``, the MLPPolicy's probabilities are ``softmax(Q)``.
* PPO / A2C: ``mlp_extractor.policy_net`` followed by ``action_net``; the deterministic
  action is ``argmax logits`` and the probabilities are the policy's own ``softmax(logits)``.
* VecNormalize: ``obs_mean = obs_rms.mean``, ``obs_std = sqrt(obs_rms.var + epsilon)``,
  ``obs_clip = clip_obs`` (SB3 clips standardised observations to +-10). The expert reads
  raw environment observations; demonstrations record raw observations.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ckil.envs.registry import resolve_env_id
from ckil.errors import CkilError

logger = logging.getLogger("ckil.experts")

__all__ = [
    "CHECKPOINT_FORMAT",
    "convert_sb3_policy",
    "train_expert",
    "zoo_config",
]

CHECKPOINT_FORMAT = "ckil-sb3-checkpoint"
CHECKPOINT_VERSION = 1
EVAL_EPISODES = 300
EVAL_SEED = 10_000
ZOO_SOURCE = "RL Baselines3 Zoo (DLR-RM/rl-baselines3-zoo), hyperparams/{algo}.yml, entry {entry}"


def zoo_config(env_id: str) -> dict[str, Any]:
    """The entry of ``zoo/hyperparams.toml`` for ``env_id`` (a fresh dict)."""
    env_id = resolve_env_id(env_id)
    text = resources.files("ckil.experts").joinpath("zoo/hyperparams.toml").read_text()
    table = tomllib.loads(text)
    if env_id not in table:
        raise CkilError(
            f"no zoo hyperparameters for {env_id}; trained experts exist for {', '.join(table)}"
        )
    cfg = dict(table[env_id])
    cfg["hyperparams"] = dict(cfg.get("hyperparams", {}))
    cfg["policy_kwargs"] = dict(cfg.get("policy_kwargs", {}))
    cfg["env_id"] = env_id
    return cfg


def _import_sb3() -> Any:
    try:
        import stable_baselines3 as sb3
    except ImportError:
        raise CkilError("training experts needs the [sb3] extra: pip install 'ckil[sb3]'") from None
    return sb3


def _make_model(cfg: dict[str, Any], seed: int) -> tuple[Any, Any]:
    """The SB3 model and its (possibly VecNormalize-wrapped) training VecEnv."""
    sb3 = _import_sb3()
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    env = make_vec_env(cfg["env_id"], n_envs=int(cfg["n_envs"]), seed=seed)
    if cfg.get("normalize"):
        # The zoo passes the algorithm's gamma to VecNormalize (both default to 0.99 here).
        env = VecNormalize(env, gamma=float(cfg["hyperparams"].get("gamma", 0.99)))
    cls = getattr(sb3, cfg["algo"].upper())
    model = cls(
        "MlpPolicy",
        env,
        seed=seed,
        device="cpu",
        verbose=0,
        policy_kwargs=dict(cfg["policy_kwargs"]) or None,
        **cfg["hyperparams"],
    )
    return model, env


# ------------------------------------------------------------------ checkpoints
def _t(a: Any) -> Any:
    return torch.as_tensor(np.asarray(a))


def _rms(env: Any) -> tuple[Any, Any]:
    """VecNormalize's observation and return running statistics (untyped for mypy)."""
    return env.obs_rms, env.ret_rms


def _checkpoint_state(
    model: Any, cfg: dict[str, Any], seed: int, segments: list[list[float]]
) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import VecNormalize

    state: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "config": json.dumps(cfg, sort_keys=True),
        "seed": int(seed),
        "segments": [[float(x) for x in seg] for seg in segments],
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "episode_num": int(getattr(model, "_episode_num", 0)),
        "n_calls": int(getattr(model, "_n_calls", 0)),
        "policy": model.policy.state_dict(),
        "optimizer": model.policy.optimizer.state_dict(),
    }
    env: Any = model.get_env()
    if isinstance(env, VecNormalize):
        obs_rms, ret_rms = _rms(env)
        state["vecnorm"] = {
            "obs_mean": _t(obs_rms.mean),
            "obs_var": _t(obs_rms.var),
            "obs_count": float(obs_rms.count),
            "ret_mean": _t(ret_rms.mean),
            "ret_var": _t(ret_rms.var),
            "ret_count": float(ret_rms.count),
        }
    rb = getattr(model, "replay_buffer", None)
    if rb is not None:
        n = rb.buffer_size if rb.full else rb.pos
        state["replay"] = {
            "observations": _t(rb.observations[:n]),
            "next_observations": _t(rb.next_observations[:n]),
            "actions": _t(rb.actions[:n]),
            "rewards": _t(rb.rewards[:n]),
            "dones": _t(rb.dones[:n]),
            "timeouts": _t(rb.timeouts[:n]),
            "pos": int(rb.pos),
            "full": bool(rb.full),
        }
    return state


def save_checkpoint(
    model: Any, cfg: dict[str, Any], seed: int, path: Path, segments: list[list[float]]
) -> None:
    """Write the checkpoint atomically. ``segments`` lists ``[start_step, end_step,
    wall_seconds]`` of every training call so far (the card reports them)."""
    from ckil.fileio import atomic_write

    with atomic_write(path, "wb") as f:
        torch.save(_checkpoint_state(model, cfg, seed, segments), f)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (tensors and plain values only)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several error types for a bad file
        raise CkilError(
            f"{path} is not a readable ckil checkpoint ({type(err).__name__})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CkilError(f"{path} is not a ckil expert-training checkpoint")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise CkilError(f"{path} has checkpoint version {state.get('format_version')}")
    return dict(state)


def _restore(model: Any, state: dict[str, Any]) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    model.policy.load_state_dict(state["policy"])
    model.policy.optimizer.load_state_dict(state["optimizer"])
    model.num_timesteps = int(state["num_timesteps"])
    model._n_updates = int(state["n_updates"])
    model._episode_num = int(state["episode_num"])
    if hasattr(model, "_n_calls"):
        model._n_calls = int(state["n_calls"])
    env: Any = model.get_env()
    if "vecnorm" in state:
        if not isinstance(env, VecNormalize):
            raise CkilError("checkpoint has VecNormalize statistics but the config has none")
        v = state["vecnorm"]
        obs_rms, ret_rms = _rms(env)
        obs_rms.mean = v["obs_mean"].numpy().astype(np.float64)
        obs_rms.var = v["obs_var"].numpy().astype(np.float64)
        obs_rms.count = float(v["obs_count"])
        ret_rms.mean = v["ret_mean"].numpy().astype(np.float64)
        ret_rms.var = v["ret_var"].numpy().astype(np.float64)
        ret_rms.count = float(v["ret_count"])
    if "replay" in state:
        rb, r = model.replay_buffer, state["replay"]
        n = r["observations"].shape[0]
        for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            getattr(rb, key)[:n] = r[key].numpy()
        rb.pos, rb.full = int(r["pos"]), bool(r["full"])


def _callback(total: int, every: int, save: Any, progress: bool) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    from ckil.progress import progress_bar

    class _Checkpoints(BaseCallback):
        """Progress bar; a checkpoint whenever ``every`` steps passed since the last one."""

        def _on_training_start(self) -> None:
            self.last = self.model.num_timesteps
            self.bar = progress_bar(
                total=total, desc="train expert", disable=not progress, unit="step"
            )
            self.bar.update(self.model.num_timesteps)

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps - self.last >= every:
                save()
                self.last = self.model.num_timesteps
                ep = [e["r"] for e in (self.model.ep_info_buffer or ())]
                msg = (
                    f"mean return of the last {len(ep)} training episodes {np.mean(ep):.1f}"
                    if ep
                    else ""
                )
                logger.info(f"checkpoint at step {self.model.num_timesteps}/{total}; {msg}")

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return _Checkpoints()


# ------------------------------------------------------------------ conversion
def _linear_layers(seq: Any) -> tuple[list[Any], str | None]:
    from torch import nn

    linears, acts = [], set()
    for m in seq:
        if isinstance(m, nn.Linear):
            linears.append(m)
        elif isinstance(m, nn.ReLU):
            acts.add("relu")
        elif isinstance(m, nn.Tanh):
            acts.add("tanh")
        elif isinstance(m, nn.ELU):
            acts.add("elu")
        else:
            raise CkilError(f"cannot convert an SB3 network with a {type(m).__name__} layer")
    if len(acts) > 1:
        raise CkilError(f"cannot convert an SB3 network with mixed activations {sorted(acts)}")
    return linears, (acts.pop() if acts else None)


def convert_sb3_policy(model: Any, env_id: str, config: dict[str, Any] | None = None) -> Any:
    """ckil's :class:`~ckil.policies.MLPPolicy` with the weights of an SB3 DQN/PPO/A2C model
    (and its VecNormalize statistics, if the model's env has them). See the module doc."""
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.common.vec_env import VecNormalize

    from ckil.policies import MLPPolicy

    pol = model.policy
    if hasattr(pol, "q_net"):
        extractor = pol.q_net.features_extractor
        linears, act = _linear_layers(pol.q_net.q_net)
    elif hasattr(pol, "mlp_extractor") and hasattr(pol, "action_net"):
        extractor = pol.pi_features_extractor
        body, act = _linear_layers(pol.mlp_extractor.policy_net)
        linears = [*body, pol.action_net]
    else:
        raise CkilError(f"cannot convert an SB3 policy of type {type(pol).__name__}")
    if not isinstance(extractor, FlattenExtractor):
        raise CkilError(f"cannot convert an SB3 feature extractor {type(extractor).__name__}")
    hidden = [lin.out_features for lin in linears[:-1]]
    obs_dim, n_actions = linears[0].in_features, linears[-1].out_features
    mean = std = clip = None
    env: Any = model.get_env()
    if isinstance(env, VecNormalize) and env.norm_obs:
        obs_rms, _ = _rms(env)
        mean = np.asarray(obs_rms.mean, np.float64)
        std = np.sqrt(np.asarray(obs_rms.var, np.float64) + env.epsilon)
        clip = float(env.clip_obs)
    out = MLPPolicy(
        obs_dim,
        n_actions,
        hidden,
        act or "relu",
        mean,
        std,
        algo=f"sb3-{type(model).__name__.lower()}",
        config=config,
        obs_clip=clip,
    )
    with torch.no_grad():
        mine = [m for m in out.net if isinstance(m, torch.nn.Linear)]
        for dst, src in zip(mine, linears, strict=True):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
    return out


def check_conversion(
    model: Any, policy: Any, env_id: str, n_episodes: int = 20, seed: int = 50_000
) -> dict[str, Any]:
    """Compare the SB3 model's deterministic actions with the converted policy's on the
    states of ``n_episodes`` epsilon-0.2 rollouts of the converted policy, and on four
    Gaussian perturbations of each (noise: half the per-dimension std of the visited
    states). ckil gets raw states, SB3 VecNormalize-d ones."""
    from stable_baselines3.common.vec_env import VecNormalize

    from ckil.experts.collect import collect

    ds = collect(env_id, policy, n_episodes, seed, epsilon=0.2)
    obs = np.concatenate([ep.observations for ep in ds.episodes])
    env: Any = model.get_env()
    rng = np.random.default_rng(seed)
    noisy = np.concatenate([obs] * 4) + rng.normal(size=(4 * len(obs), obs.shape[1])) * (
        0.5 * obs.std(axis=0)
    )

    def agreement(raw: np.ndarray) -> float:
        x: Any = env.normalize_obs(raw) if isinstance(env, VecNormalize) else raw
        ref, _ = model.predict(np.asarray(x, np.float32), deterministic=True)
        return float(np.mean(np.asarray(ref).reshape(-1) == policy.predict(raw)))

    return {
        "episodes": n_episodes,
        "states": int(obs.shape[0]),
        "agreement": agreement(obs),
        "perturbed_states": int(noisy.shape[0]),
        "perturbed_agreement": agreement(noisy),
    }


# ------------------------------------------------------------------ training
def train_expert(
    env_id: str,
    workdir: str | os.PathLike[str],
    *,
    out_dir: str | os.PathLike[str] | None = None,
    seed: int | None = None,
    total_steps: int | None = None,
    checkpoint_every: int | None = None,
    resume: bool = True,
    progress: bool = True,
    eval_episodes: int = EVAL_EPISODES,
) -> dict[str, Any]:
    """Train (or resume) the zoo expert of ``env_id``; write expert + card; return the card.

    ``eval_episodes`` (default 300, the card's standard) exists so that tests can keep the
    final evaluation short."""
    cfg = zoo_config(env_id)
    env_id = cfg["env_id"]
    seed = int(cfg["seed"] if seed is None else seed)
    total = int(cfg["n_timesteps"] if total_steps is None else total_steps)
    if total < 1:
        raise CkilError(f"total_steps must be >= 1, got {total}")
    every = int(checkpoint_every or max(total // 20, 1000))
    work = Path(workdir) / env_id
    ckpt = work / "checkpoint.pt"
    out = Path(out_dir) if out_dir is not None else work
    cfg_key = {k: cfg[k] for k in ("algo", "n_envs", "normalize", "hyperparams", "policy_kwargs")}

    state = load_checkpoint(ckpt) if (resume and ckpt.exists()) else None
    start = int(state["num_timesteps"]) if state else 0
    if state is not None:
        if json.loads(state["config"]) != cfg_key or int(state["seed"]) != seed:
            raise CkilError(
                f"{ckpt} was written with other hyperparameters or seed; "
                "use another work folder or --no-resume"
            )
        logger.info(f"resuming {env_id} from {ckpt} at step {start}/{total}")
    model, _ = _make_model(cfg, seed + start)
    if state is not None:
        _restore(model, state)

    segments: list[list[float]] = [list(seg) for seg in state["segments"]] if state else []
    t0 = time.perf_counter()

    def save() -> None:
        seg = [float(start), float(model.num_timesteps), time.perf_counter() - t0]
        save_checkpoint(model, cfg_key, seed, ckpt, [*segments, seg])

    if model.num_timesteps < total:
        cb = _callback(total, every, save, progress)
        model.learn(
            total_timesteps=total - model.num_timesteps,
            callback=cb,
            reset_num_timesteps=False,
        )
        save()
        segments.append([float(start), float(model.num_timesteps), time.perf_counter() - t0])
    train_s = time.perf_counter() - t0
    logger.info(f"trained {env_id} to step {model.num_timesteps} in {train_s:.0f}s; converting")

    policy = convert_sb3_policy(model, env_id, {"source": "ckil experts train", **cfg_key})
    check = check_conversion(model, policy, env_id)
    logger.info(
        f"conversion check: {check['agreement']:.4%} of {check['states']} visited states and "
        f"{check['perturbed_agreement']:.4%} of {check['perturbed_states']} perturbed states agree"
    )
    if min(check["agreement"], check["perturbed_agreement"]) < 0.999:
        raise CkilError(
            f"the converted {env_id} policy disagrees with SB3 on "
            f"{1 - check['agreement']:.2%} of states"
        )
    from ckil.evaluation import evaluate

    with torch.no_grad():
        ev = evaluate(policy, env_id, eval_episodes, EVAL_SEED, progress=progress)
    import gymnasium
    import stable_baselines3

    import ckil

    card = {
        "env_id": env_id,
        "expert": "zoo",
        "algorithm": cfg["algo"].upper(),
        "source": ZOO_SOURCE.format(
            algo=cfg["algo"], entry="LunarLander-v2" if env_id == "LunarLander-v3" else env_id
        ),
        "hyperparameters": cfg["hyperparams"],
        "policy_kwargs": cfg["policy_kwargs"],
        "n_envs": cfg["n_envs"],
        "normalize": bool(cfg["normalize"]),
        "training_steps": int(model.num_timesteps),
        "seed": seed,
        "training_segments": [
            {"from_step": int(a), "to_step": int(b), "wall_s": round(w, 1)} for a, b, w in segments
        ],
        "network": {
            "hidden": list(policy.hidden),
            "activation": policy.activation,
            "obs_clip": policy.obs_clip,
        },
        "evaluation": {
            "episodes": ev.n_episodes,
            "seeds": f"{EVAL_SEED}..{EVAL_SEED + eval_episodes - 1}",
            "deterministic": True,
            "mean_return": ev.mean,
            "std_return": ev.std,
            "mean_length": float(np.mean(ev.lengths)),
        },
        "conversion_check": check,
        "versions": {
            "ckil": ckil.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / f"{env_id}.safetensors")
    from ckil.fileio import atomic_write_text

    atomic_write_text(out / f"{env_id}.json", json.dumps(card, indent=2) + "\n")
    logger.info(
        f"{env_id}: {ev.mean:.2f} ± {ev.std:.2f} over {ev.n_episodes} episodes, mean length "
        f"{np.mean(ev.lengths):.1f} -> {out / (env_id + '.safetensors')}"
    )
    return card
