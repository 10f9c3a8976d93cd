"""Import and export of Minari datasets through Minari's own local API (the ``[minari]`` extra).

* :func:`from_minari` reads a dataset that is already on this machine with
  ``minari.load_dataset(id)`` (which never downloads: its ``download`` flag stays false) and
  returns a ckil :class:`~ckil.data.Dataset`. Minari looks for datasets under
  ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``).
* :func:`to_minari` writes a ckil dataset with ``minari.create_dataset_from_buffers``, one
  ``EpisodeBuffer`` per episode. This avoids Minari's recording path (``DataCollector`` /
  ``EpisodeBuffer.add_step_data``), which needs jax.

How the two formats map
-----------------------
Minari stores, per episode, ``T + 1`` observations (the final one included, as ckil does),
``T`` actions, rewards, and per-step ``terminations`` and ``truncations``. ckil keeps the two
flags of the *last* step: ``terminated = terminations[-1]``, ``truncated = truncations[-1]``.
Choices where neither format says:

* An episode whose last step carries neither flag (the recording stopped) is imported as
  truncated, as :func:`~ckil.data.from_arrays` treats an unfinished tail.
* A ``terminations``/``truncations`` flag on a step other than the last is refused: the episode
  would continue past its own end.
* Only flat ``Box`` observation spaces and ``Discrete(n)`` action spaces with ``start = 0``
  are imported; anything else is refused with a :class:`~ckil.errors.DataError`.
* On export, the spaces come from the Gymnasium environment named by ``Dataset.env_id`` when
  Gymnasium knows it (and the dataset's spaces are checked against it); otherwise an
  unbounded float64 ``Box(d)`` and ``Discrete(n_actions)`` are written. Rewards are
  required by Minari; a dataset without rewards is refused unless ``fill_rewards`` gives a
  constant to store (never done silently).
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from ckil.data.episodes import Dataset, Episode
from ckil.errors import CkilError, DataError

__all__ = ["from_minari", "to_minari"]

_HINT = "pip install 'ckil[minari]'"


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise CkilError(f"Minari import/export needs the [minari] extra: {_HINT}") from None
    return minari


def _backend_error(err: ImportError) -> CkilError:
    return CkilError(
        f"Minari cannot open its storage backend ({err}); install it with {_HINT} "
        "(which pulls in h5py)"
    )


def from_minari(dataset: str | Any, *, env_id: str | None = None) -> Dataset:
    """A ckil :class:`Dataset` from a local Minari dataset id (or an open ``MinariDataset``).

    ``env_id`` overrides the environment id recorded in the Minari dataset's spec.
    """
    import gymnasium as gym

    minari = _minari()
    if isinstance(dataset, str):
        name = dataset
        try:
            mds = minari.load_dataset(dataset, download=False)
        except FileNotFoundError:
            from minari.storage import get_dataset_path

            raise FileNotFoundError(
                f"Minari dataset {dataset!r} not found locally under {get_dataset_path()} "
                "(set MINARI_DATASETS_PATH; ckil never downloads)"
            ) from None
        except ImportError as err:
            raise _backend_error(err) from None
    else:
        mds = dataset
        name = str(getattr(getattr(mds, "spec", None), "dataset_id", "minari dataset"))
    obs_space, act_space = mds.observation_space, mds.action_space
    if not isinstance(act_space, gym.spaces.Discrete):
        raise DataError(
            f"Minari dataset {name!r} has action space {act_space}; ckil needs Discrete"
        )
    if int(act_space.start) != 0:
        raise DataError(
            f"Minari dataset {name!r} has Discrete actions starting at {int(act_space.start)}; "
            "ckil needs actions 0..n-1"
        )
    if not isinstance(obs_space, gym.spaces.Box):
        raise DataError(
            f"Minari dataset {name!r} has observation space {type(obs_space).__name__}; "
            "ckil needs a flat Box"
        )
    episodes = []
    ids = []
    for ep in mds.iterate_episodes():
        i = int(ep.id)
        term = np.asarray(ep.terminations, bool).reshape(-1)
        trunc = np.asarray(ep.truncations, bool).reshape(-1)
        early = np.flatnonzero((term | trunc)[:-1])
        if early.size:
            raise DataError(
                f"Minari dataset {name!r}: episode {i}: field 'terminations'/'truncations' is "
                f"set at step {int(early[0])}, before the episode's last step {term.size - 1}"
            )
        is_term = bool(term[-1]) if term.size else False
        is_trunc = (bool(trunc[-1]) if trunc.size else False) or not is_term
        try:
            episodes.append(
                Episode(
                    np.asarray(ep.observations),
                    np.asarray(ep.actions).reshape(-1),
                    np.asarray(ep.rewards, np.float64).reshape(-1),
                    is_term,
                    is_trunc,
                )
            )
        except DataError as err:
            raise DataError(f"Minari dataset {name!r}: episode {i}: {err}") from None
        ids.append(i)
    if not episodes:
        raise DataError(f"Minari dataset {name!r} has no episodes")
    spec_env = getattr(mds, "env_spec", None)
    eid = env_id or (spec_env.id if spec_env is not None else None)
    meta = {"source": "minari", "minari_id": name, "minari_episode_ids": ids}
    try:
        return Dataset(tuple(episodes), int(act_space.n), -1, eid, meta)
    except DataError as err:
        raise DataError(f"Minari dataset {name!r}: {err}") from None


def to_minari(
    dataset: Dataset,
    dataset_id: str,
    *,
    author: str | None = None,
    description: str | None = None,
    algorithm_name: str | None = None,
    fill_rewards: float | None = None,
) -> Any:
    """Write ``dataset`` as the local Minari dataset ``dataset_id``; returns the
    ``MinariDataset``. ``dataset_id`` follows Minari's ``[namespace/]name-vN`` syntax."""
    import gymnasium as gym

    minari = _minari()
    from minari.data_collector import EpisodeBuffer

    if importlib.util.find_spec("h5py") is None:
        # Check before Minari creates the dataset folder, which would block a retry.
        raise _backend_error(ImportError("h5py is not installed"))

    missing = [i for i, ep in enumerate(dataset) if ep.rewards is None]
    if missing and fill_rewards is None:
        raise DataError(
            f"episode {missing[0]}: field 'rewards' is missing, and Minari stores rewards; "
            "pass fill_rewards=VALUE to store a constant instead"
        )
    env_arg: Any = None
    obs_space = act_space = None
    if dataset.env_id is not None:
        from ckil.envs.compat import check_compatible
        from ckil.envs.registry import resolve_env_id

        try:
            env_id = resolve_env_id(dataset.env_id)
        except CkilError:
            env_id = None
        if env_id is not None:
            check_compatible(dataset, env_id, what="dataset", error=DataError)
            env_arg = env_id
    if env_arg is None:
        obs_space = gym.spaces.Box(-np.inf, np.inf, (dataset.obs_dim,), np.float64)
        act_space = gym.spaces.Discrete(dataset.n_actions)
    buffers = []
    for i, ep in enumerate(dataset):
        T = len(ep)
        rew = ep.rewards if ep.rewards is not None else np.full(T, float(fill_rewards or 0.0))
        term = np.zeros(T, bool)
        trunc = np.zeros(T, bool)
        term[-1], trunc[-1] = ep.terminated, ep.truncated
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=np.array(ep.observations),
                actions=np.array(ep.actions),
                rewards=rew.tolist(),
                terminations=term.tolist(),
                truncations=trunc.tolist(),
            )
        )
    if description is None:
        description = f"exported by ckil from {dataset.env_id or 'an unnamed environment'}"
        if missing:
            description += f"; rewards were not recorded and are stored as {fill_rewards}"
    try:
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env_arg,
            eval_env=env_arg,
            observation_space=obs_space,
            action_space=act_space,
            algorithm_name=algorithm_name or str(dataset.metadata.get("expert", "ckil")),
            author=author,
            description=description,
        )
    except ImportError as err:
        raise _backend_error(err) from None
    except ValueError as err:
        # e.g. "A Minari dataset with ID ... already exists", or a malformed id
        raise CkilError(f"cannot write Minari dataset {dataset_id!r}: {err}") from None
