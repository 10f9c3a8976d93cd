"""Property tests: every generated input to ``from_arrays``, ``load_dataset``, ``load_policy``
and the sweep-config parser either loads or raises a ``CkilError`` subclass -- never a
numpy, torch, zipfile or safetensors exception, and never a crash. The files are built here."""

from __future__ import annotations

import copy
import json
import tomllib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from ckil.errors import CkilError  # noqa: E402

SETTINGS = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,  # the same examples on every run: a failure is reproducible
)

_DTYPES = st.sampled_from(
    [np.float64, np.float32, np.int64, np.int8, np.uint64, np.bool_, np.complex128, "U3", "S2"]
)


def _arrays(max_dims: int = 3, max_side: int = 5) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(
        _DTYPES, hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=max_side)
    )


_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
_anything = _arrays() | _json | st.lists(st.lists(st.floats(), max_size=3), max_size=4)


# ------------------------------------------------------------------------- from_arrays
@SETTINGS
@given(
    obs=_anything,
    acts=_anything,
    term=st.none() | _anything,
    trunc=st.none() | _anything,
    lengths=st.none() | _anything,
    nxt=st.none() | _anything,
    rew=st.none() | _anything,
    n_actions=st.none() | st.integers(-5, 10**13) | st.floats() | st.text(max_size=3),
)
def test_from_arrays_loads_or_raises_ckil_error(
    obs, acts, term, trunc, lengths, nxt, rew, n_actions
):
    from ckil.data import Dataset, from_arrays

    try:
        ds = from_arrays(
            obs,
            acts,
            terminated=term,
            truncated=trunc,
            episode_lengths=lengths,
            next_observations=nxt,
            rewards=rew,
            n_actions=n_actions,
        )
    except CkilError:
        return
    assert isinstance(ds, Dataset) and ds.n_steps == len(np.asarray(acts))


@SETTINGS
@given(
    n=st.integers(1, 12),
    d=st.integers(1, 3),
    ends=st.lists(st.booleans(), min_size=12, max_size=12),
    n_actions=st.integers(1, 4),
)
def test_from_arrays_round_trips_valid_flat_data(n, d, ends, n_actions):
    from ckil.data import from_arrays

    rng = np.random.default_rng(n)
    acts = rng.integers(0, n_actions, n)
    obs, nxt = rng.normal(size=(n, d)), rng.normal(size=(n, d))
    term = np.array(ends[:n])
    ds = from_arrays(obs, acts, terminated=term, next_observations=nxt, n_actions=n_actions)
    s, a = ds.all_states_actions()
    assert np.array_equal(s, obs) and np.array_equal(a, acts)
    assert sum(ep.terminated for ep in ds.episodes) == int(term.sum())


# ------------------------------------------------------------------------ load_dataset
def _valid_arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "format": np.array("ckil-dataset"),
        "format_version": np.array(1, np.int64),
        "observations": rng.normal(size=(7, 2)),
        "actions": np.array([0, 1, 2, 0, 1], np.int64),
        "episode_lengths": np.array([3, 2], np.int64),
        "terminated": np.array([True, False]),
        "truncated": np.array([False, True]),
        "rewards": np.ones(5),
        "metadata": np.array(json.dumps({"n_actions": 3, "env_id": None})),
    }


_KEYS = sorted(_valid_arrays())
_mutation = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from(_KEYS)),
    st.tuples(st.just("replace"), st.sampled_from(_KEYS), _arrays(max_dims=2, max_side=8)),
    st.tuples(st.just("metadata"), _json.map(lambda j: json.dumps(j)) | st.text(max_size=20)),
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(1, 255)),
)


def _write(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in arrays.items():
            with zf.open(f"{k}.npy", "w") as f:
                np.lib.format.write_array(f, v, allow_pickle=False)


@SETTINGS
@given(mutations=st.lists(_mutation, min_size=0, max_size=3))
def test_load_dataset_loads_or_raises_ckil_error(tmp_path, mutations):
    from ckil.data import Dataset, load_dataset

    arrays = _valid_arrays()
    byte_ops = []
    for m in mutations:
        if m[0] == "drop":
            arrays.pop(m[1], None)
        elif m[0] == "replace":
            arrays[m[1]] = m[2]
        elif m[0] == "metadata":
            arrays["metadata"] = np.array(m[1])
        else:
            byte_ops.append(m)
    path = tmp_path / "d.npz"
    _write(path, arrays)
    blob = bytearray(path.read_bytes())
    for op in byte_ops:
        if op[0] == "truncate":
            blob = blob[: int(op[1] * len(blob))]
        elif blob:
            blob[min(int(op[1] * len(blob)), len(blob) - 1)] ^= op[2]
    path.write_bytes(bytes(blob))
    try:
        ds = load_dataset(path)
    except CkilError:
        return
    assert isinstance(ds, Dataset)


def test_the_unmutated_file_loads(tmp_path):
    from ckil.data import load_dataset

    path = tmp_path / "d.npz"
    _write(path, _valid_arrays())
    assert load_dataset(path).n_steps == 5


# ------------------------------------------------------------------------- load_policy
_TENSOR_NAMES = [
    "net.0.weight",
    "net.0.bias",
    "net.2.weight",
    "net.2.bias",
    "net.1.weight",
    "obs_mean",
    "obs_std",
    "table",
    "w",
]


def _valid_policy_file(path: Path) -> Path:
    from ckil.policies import MLPPolicy

    return MLPPolicy(3, 2, (4,), obs_mean=np.zeros(3), obs_std=np.ones(3)).save(path)


_header_edit = st.one_of(
    st.tuples(
        st.just("set"),
        st.sampled_from(
            [
                "format",
                "format_version",
                "policy",
                "algo",
                "config",
                "tensors_sha256",
                "ckil_version",
            ]
        ),
        _json,
    ),
    st.tuples(
        st.just("spec"),
        st.sampled_from(
            [
                "kind",
                "obs_dim",
                "n_actions",
                "hidden",
                "activation",
                "temperature",
                "obs_clip",
                "grid",
            ]
        ),
        _json | st.sampled_from(["mlp", "tabular", "relu", "tanh"]),
    ),
    st.tuples(st.just("drop"), st.sampled_from(["format", "policy", "tensors_sha256"])),
)
_tensor_edit = st.tuples(
    st.sampled_from(_TENSOR_NAMES),
    st.none()
    | hnp.arrays(
        st.sampled_from([np.float32, np.float64, np.int64, np.float16]),
        hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
    ),
)


@SETTINGS
@given(
    header_edits=st.lists(_header_edit, max_size=3),
    tensor_edits=st.lists(_tensor_edit, max_size=3),
    byte_op=st.none() | st.tuples(st.sampled_from(["truncate", "flip"]), st.floats(0, 1)),
)
def test_load_policy_loads_or_raises_ckil_error(tmp_path, header_edits, tensor_edits, byte_op):
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from ckil.policies import load_policy

    src = _valid_policy_file(tmp_path / "ok.safetensors")
    tensors = load_file(str(src))
    with safe_open(str(src), framework="pt") as f:
        header: Any = json.loads(f.metadata()["ckil"])
    for e in header_edits:
        if e[0] == "set":
            header[e[1]] = e[2]
        elif e[0] == "spec" and isinstance(header.get("policy"), dict):
            header["policy"][e[1]] = e[2]
        elif e[0] == "drop":
            header.pop(e[1], None)
    for name, arr in tensor_edits:
        if arr is None:
            tensors.pop(name, None)
        else:
            tensors[name] = torch.from_numpy(np.ascontiguousarray(arr))
    path = tmp_path / "p.safetensors"
    if tensors:
        save_file(tensors, str(path), metadata={"ckil": json.dumps(header)})
    else:
        path.write_bytes(b"")
    if byte_op is not None:
        blob = bytearray(path.read_bytes())
        if blob and byte_op[0] == "truncate":
            blob = blob[: int(byte_op[1] * len(blob))]
        elif blob:
            blob[min(int(byte_op[1] * len(blob)), len(blob) - 1)] ^= 0x10
        path.write_bytes(bytes(blob))
    try:
        pol = load_policy(path)
    except CkilError:
        return
    probs = pol.action_probabilities(np.zeros((2, pol.obs_dim)))
    assert probs.shape == (2, pol.n_actions) and np.all(np.isfinite(probs))


# --------------------------------------------------------------------- sweep configs
_VALID_CONFIG: dict[str, Any] = {
    "name": "p",
    "seed": 0,
    "repeats": 2,
    "taus": [1, 3],
    "eval_episodes": 5,
    "algorithms": ["bc", {"algo": "ckil", "preset": "paper", "label": "ckil[paper]"}],
    "pool": {"expert": "heuristic", "size": 10, "seed": 0, "epsilon": 0.0},
    "subsample": {"stride": 2, "offset": 1},
    "override_tables": {"t": {"CartPole-v1": {"1": {"lam": 0.1}}}},
    "experiments": [
        {"name": "a", "envs": ["CartPole-v1", "acrobot"]},
        {
            "name": "b",
            "envs": ["LunarLander-v3"],
            "variant": "start_shift",
            "algorithms": [{"algo": "bc", "env_tau_overrides": "t"}],
        },
        {
            "name": "c",
            "envs": ["MountainCar-v0"],
            "ablation": {"algo": "ckil", "param": "lam", "values": [0.1, 1.0]},
        },
    ],
}


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


_CONFIG_PATHS = _paths(_VALID_CONFIG)[1:]


@SETTINGS
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(_CONFIG_PATHS), _json | st.sampled_from(["full", "random"])),
        max_size=3,
    ),
    extra=st.none() | st.tuples(st.text(max_size=6), _json),
)
def test_sweep_config_parser_loads_or_raises_ckil_error(edits, extra):
    from ckil.bench.config import SweepConfig, parse_config

    raw = copy.deepcopy(_VALID_CONFIG)
    for path, value in edits:
        node: Any = raw
        try:
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit replaced a parent
    if extra is not None:
        raw[extra[0]] = extra[1]
    try:
        cfg = parse_config(raw, "generated")
    except CkilError:
        return
    assert isinstance(cfg, SweepConfig)


def test_the_unedited_config_parses():
    from ckil.bench.config import parse_config

    assert len(parse_config(copy.deepcopy(_VALID_CONFIG)).experiments) == 3


@SETTINGS
@given(text=st.text(max_size=200) | st.binary(max_size=100).map(lambda b: b.decode("latin-1")))
def test_load_config_of_any_text_loads_or_raises_ckil_error(tmp_path, text):
    from ckil.bench.config import load_config

    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8")
    try:
        load_config(path)
    except CkilError:
        return
    tomllib.loads(text)  # only a valid TOML document can have parsed


@SETTINGS
@given(blob=st.binary(max_size=64))
def test_load_config_of_any_bytes_loads_or_raises_ckil_error(tmp_path, blob):
    from ckil.bench.config import load_config

    path = tmp_path / "c.toml"
    path.write_bytes(blob)
    try:
        load_config(path)
    except CkilError:
        return


def test_load_config_of_a_directory_is_a_config_error(tmp_path):
    from ckil.bench.config import load_config
    from ckil.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path)
