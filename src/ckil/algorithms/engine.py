"""The training engine: what every gradient-trained learner shares.

A learner (:class:`ckil.algorithms.base.Learner`) describes *what* one gradient step does;
this module does the rest, the same way for every algorithm:

* :class:`Runs`: the R runs trained together (R = 1 for :meth:`Learner.fit`): their seeds,
  one numpy generator and one torch generator per run, and one :class:`TrainingLog` each.
  Networks are initialised per run under that run's torch generator, so a run's initial
  weights, minibatches and noise depend on its own seed only.
* :class:`RunData`: per-run sample sets stacked on a run axis; :meth:`RunData.sample` draws
  each run's minibatch indices from its own generator (uniform, with replacement). Runs
  whose data are smaller than the minibatch draw fewer rows; a stage marked ``ragged``
  trains such runs together, its batches padded to the largest run's size with a
  ``"mask"`` of the real rows (:func:`masked_mean`).
* :class:`StackedMLP`: R independent MLPs whose parameters carry a leading run axis; a
  forward pass is one batched matmul per layer. One Adam over the stacked parameters is R
  independent Adams (Adam is elementwise and nothing couples the runs).
* :class:`Stage`: a named training phase (``steps`` calls of ``update``); multi-stage
  methods are a sequence of stages.
* :func:`run_stage`: the loop. It samples, calls ``update(state, batch, step)``, and reads the
  returned loss terms only every ``log_every`` steps and at the last step (one host read per
  log point, no per-step ``.item()``); there it checks that every term is finite and that the
  bounded terms stay within their limits (:class:`~ckil.errors.DivergenceError` naming the
  run and the term), appends them to each run's log, calls the callbacks and updates the
  progress bar. A non-finite value persists in the parameters, so a divergence between two
  log points is caught at the next one.

Everything here works on a run axis; a learner written once against it trains one run or
many.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ckil.errors import DivergenceError

if TYPE_CHECKING:
    from ckil.algorithms.checkpoint import Checkpoint, Position

__all__ = [
    "Batch",
    "LogEvent",
    "MLPRuns",
    "RunData",
    "Runs",
    "StackedMLP",
    "Stage",
    "adam",
    "masked_mean",
    "run_stage",
    "take_rows",
    "wmean",
]

S = TypeVar("S")
T = TypeVar("T")

Batch = dict[str, Tensor]
"""A minibatch: every tensor has shape ``(R, B, ...)`` (run axis first)."""


# ------------------------------------------------------------------------------ runs
@dataclass
class Runs:
    """The runs trained together: seeds, per-run generators and logs."""

    seeds: tuple[int, ...]
    rngs: list[np.random.Generator] = field(init=False)
    generators: list[torch.Generator] = field(init=False)
    logs: list[Any] = field(init=False)

    def __post_init__(self) -> None:
        from ckil.algorithms.base import TrainingLog

        self.rngs = [np.random.default_rng(int(s)) for s in self.seeds]
        self.generators = [torch.Generator().manual_seed(int(s)) for s in self.seeds]
        self.logs = [TrainingLog() for _ in self.seeds]

    def __len__(self) -> int:
        return len(self.seeds)

    def build(self, fn: Callable[[], T]) -> list[T]:
        """Call ``fn`` once per run with torch's global generator set to that run's generator
        (module initialisation uses the global one), and advance the run's generator by what
        ``fn`` drew; the global state is restored afterwards."""
        out = []
        for g in self.generators:
            with torch.random.fork_rng(devices=[]):
                torch.set_rng_state(g.get_state())
                out.append(fn())
                g.set_state(torch.get_rng_state())
        return out

    def info(self, key: str, values: Sequence[Any]) -> None:
        """Set ``log.info[key]`` of run r to ``values[r]``."""
        for log, v in zip(self.logs, values, strict=True):
            log.info[key] = v

    def randn(self, shape: Sequence[int], rows: Sequence[int] | None = None) -> Tensor:
        """``(R, *shape)`` standard normals, run r from its own generator (``rows``: see
        :meth:`exponential`)."""
        return self._draw(lambda sh, g: torch.randn(*sh, generator=g), shape, rows)

    def rand(self, shape: Sequence[int], rows: Sequence[int] | None = None) -> Tensor:
        """``(R, *shape)`` Uniform(0, 1), run r from its own generator (``rows``: see
        :meth:`exponential`)."""
        return self._draw(lambda sh, g: torch.rand(*sh, generator=g), shape, rows)

    def exponential(self, shape: Sequence[int], rows: Sequence[int] | None = None) -> Tensor:
        """``(R, *shape)`` Exp(1) draws, run r from its own generator.

        ``rows``: run r draws only ``rows[r]`` rows (the first axis of ``shape``), as many as
        its own minibatch has (a ragged batch, :meth:`RunData.sample`), so it draws what it
        would draw trained alone; the rest of its rows are filled with ones, for padding
        rows the loss masks out."""
        return self._draw(lambda sh, g: torch.empty(*sh).exponential_(generator=g), shape, rows)

    def _draw(
        self,
        draw: Callable[[Sequence[int], torch.Generator], Tensor],
        shape: Sequence[int],
        rows: Sequence[int] | None,
    ) -> Tensor:
        if rows is None:
            return torch.stack([draw(shape, g) for g in self.generators])
        shape = tuple(shape)
        out = []
        for g, n in zip(self.generators, rows, strict=True):
            x = draw((int(n), *shape[1:]), g)
            if n < shape[0]:
                x = torch.cat([x, x.new_ones((shape[0] - int(n), *shape[1:]))])
            out.append(x)
        return torch.stack(out)


# -------------------------------------------------------------------------- run data
@dataclass
class RunData:
    """Per-run sample sets stacked on a run axis: tensors ``(R, N_max, ...)`` (shorter runs
    padded with their first row, never drawn) and each run's size."""

    tensors: dict[str, Tensor]
    sizes: tuple[int, ...]

    @classmethod
    def stack(cls, per_run: Sequence[Mapping[str, np.ndarray | Tensor]]) -> RunData:
        sizes = tuple(len(next(iter(d.values()))) for d in per_run)
        n_max = max(sizes)
        out: dict[str, Tensor] = {}
        for key in per_run[0]:
            rows = []
            for d, n in zip(per_run, sizes, strict=True):
                x = torch.as_tensor(d[key])
                if n < n_max:
                    x = torch.cat([x, x[:1].expand(n_max - n, *x.shape[1:])])
                rows.append(x)
            out[key] = torch.stack(rows)
        return cls(out, sizes)

    def batch_size(self, requested: int) -> int:
        """The minibatch size every run uses: ``requested`` capped at the sizes (runs of a
        batch must agree; :meth:`Learner.fit_many` groups them so that they do)."""
        sizes = {min(int(requested), n) for n in self.sizes}
        if len(sizes) != 1:
            raise ValueError(f"runs disagree on the minibatch size: {sorted(sizes)}")
        return sizes.pop()

    def sample(
        self, rngs: Sequence[np.random.Generator], batch_size: int, ragged: bool = False
    ) -> Batch:
        """Each run's ``min(batch_size, n_r)`` indices from its own generator, with
        replacement, and the rows they select.

        Where those sizes differ, ``ragged=True`` pads every run's indices to the largest
        size with row 0 and adds ``"mask"``, ``(R, B)``: 1 for a drawn row, 0 for padding.
        Each run draws exactly the indices it draws trained alone. Without ``ragged`` the
        sizes must agree (:meth:`batch_size`). A batch whose sizes agree has no mask."""
        per_run = [min(int(batch_size), n) for n in self.sizes]
        if not ragged:
            self.batch_size(batch_size)  # the sizes must agree
        b = max(per_run)
        idx = np.zeros((len(per_run), b), dtype=np.int64)
        for r, (rng, n, m) in enumerate(zip(rngs, self.sizes, per_run, strict=True)):
            idx[r, :m] = rng.integers(0, n, size=m)
        batch = {k: take_rows(v, torch.as_tensor(idx)) for k, v in self.tensors.items()}
        if min(per_run) < b:
            batch["mask"] = (torch.arange(b)[None, :] < torch.tensor(per_run)[:, None]).float()
        return batch


def take_rows(x: Tensor, idx: Tensor) -> Tensor:
    """``x[r, idx[r]]`` for every run: ``(R, N, ...)`` rows and ``(R, B)`` indices give
    ``(R, B, ...)`` (one run: a plain index, as an unbatched computation does it)."""
    if idx.shape[0] == 1:
        return x[0][idx[0]][None]
    return x[torch.arange(idx.shape[0])[:, None], idx]


def adam(params: Iterable[Tensor], lr: float) -> torch.optim.Adam:
    """The Adam every learner uses: torch's multi-tensor (``foreach``) implementation, which
    gives bitwise the same parameters as the default per-tensor loop on CPU
    (``tests/algorithms/test_engine.py``) at less Python cost per step."""
    return torch.optim.Adam(params, lr=lr, foreach=True)


def wmean(x: Tensor) -> Tensor:
    """Mean over the batch axis (axis 1) of ``(R, B, ...)`` per-sample values: ``(R, ...)``."""
    return x.mean(dim=1)


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean over the last axis of ``(R, B)`` values, counting only the rows ``mask`` (``(R, B)``,
    1 or 0; a ragged batch's ``"mask"``) marks; ``None``: the plain mean."""
    if mask is None:
        return x.mean(dim=-1)
    return (x * mask).sum(dim=-1) / mask.sum(dim=-1)


# ----------------------------------------------------------------------- stacked MLP
_ACT: dict[str, Callable[[Tensor], Tensor]] = {"relu": F.relu, "elu": F.elu, "tanh": torch.tanh}


class StackedMLP:
    """R MLPs ``Linear -> act -> ... -> Linear`` with parameters stacked on a run axis.

    Weights are ``(R, out, in)`` (``nn.Linear``'s layout), biases ``(R, out)``. Input
    ``(R, B, in)`` gives ``(R, B, out)``; with R = 1 each layer is ``F.linear`` (what
    ``nn.Linear`` computes), otherwise one ``baddbmm`` per layer.
    """

    def __init__(self, weights: list[Tensor], biases: list[Tensor], activation: str) -> None:
        self.weights = weights
        self.biases = biases
        self.activation = activation
        self._act = _ACT[activation]

    @classmethod
    def from_modules(cls, modules: Sequence[nn.Module], activation: str) -> StackedMLP:
        """Stack R ``nn.Sequential`` MLPs of equal shape (e.g. from :func:`build_mlp`)."""
        linears = [[m for m in mod.modules() if isinstance(m, nn.Linear)] for mod in modules]
        ws = [
            torch.stack([ls[i].weight.detach() for ls in linears]).requires_grad_(True)
            for i in range(len(linears[0]))
        ]
        bs = [
            torch.stack([ls[i].bias.detach() for ls in linears]).requires_grad_(True)
            for i in range(len(linears[0]))
        ]
        return cls(ws, bs, activation)

    @classmethod
    def build(
        cls,
        runs: Runs,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        activation: str,
    ) -> StackedMLP:
        """R freshly initialised MLPs (PyTorch's default init), run r from its generator."""
        from ckil.policies import build_mlp

        return cls.from_modules(
            runs.build(lambda: build_mlp(in_dim, out_dim, hidden, activation)), activation
        )

    def parameters(self) -> list[Tensor]:
        return [p for pair in zip(self.weights, self.biases, strict=True) for p in pair]

    @property
    def linear_weights(self) -> list[Tensor]:
        return self.weights

    def __call__(self, x: Tensor) -> Tensor:
        last = len(self.weights) - 1
        if x.shape[0] == 1:
            h = x[0]
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                h = F.linear(h, w.squeeze(0), b.squeeze(0))  # views: no SelectBackward copies
                if i < last:
                    h = self._act(h)
            return h[None]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b[:, None, :], x, w.transpose(1, 2))
            if i < last:
                x = self._act(x)
        return x

    def module(self, r: int) -> nn.Sequential:
        """Run r's network as a plain ``nn.Sequential`` (a copy, for its policy)."""
        from ckil.policies import build_mlp

        sizes = [int(w.shape[1]) for w in self.weights]
        net = build_mlp(int(self.weights[0].shape[2]), sizes[-1], sizes[:-1], self.activation)
        linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for lin, w, b in zip(linears, self.weights, self.biases, strict=True):
                lin.weight.copy_(w[r])
                lin.bias.copy_(b[r])
        return net

    def copy(self) -> StackedMLP:
        """A detached copy (a target network)."""
        return StackedMLP(
            [w.detach().clone() for w in self.weights],
            [b.detach().clone() for b in self.biases],
            self.activation,
        )

    def load(self, other: StackedMLP) -> None:
        """Copy ``other``'s values into these parameters (in place)."""
        with torch.no_grad():
            for p, q in zip(self.parameters(), other.parameters(), strict=True):
                p.copy_(q)


@dataclass
class MLPRuns:
    """R MLP policies being trained: the stacked network and each run's input
    standardisation (what :class:`~ckil.policies.MLPPolicy` applies before its net)."""

    net: StackedMLP
    obs_dim: int
    n_actions: int
    hidden: tuple[int, ...]
    activation: str
    means: list[Tensor]
    stds: list[Tensor]
    temperature: float = 1.0

    @classmethod
    def build(
        cls,
        data: Sequence[Any],
        cfg: Any,
        runs: Runs,
        *,
        temperature: float = 1.0,
    ) -> MLPRuns:
        """The policy MLPs a config describes (``hidden``, ``activation``,
        ``normalize_obs``) for each run's data (``Transitions``), initialised per run."""
        d0 = data[0]
        hidden = tuple(int(h) for h in cfg.hidden)
        net = StackedMLP.build(runs, d0.obs_dim, d0.n_actions, hidden, cfg.activation)
        return cls.from_net(net, data, standardize=cfg.normalize_obs, temperature=temperature)

    @classmethod
    def from_net(
        cls,
        net: StackedMLP,
        data: Sequence[Any],
        *,
        standardize: bool,
        temperature: float = 1.0,
    ) -> MLPRuns:
        """Policies around an existing stacked net; inputs standardised with each run's
        states (``data[r].states``) when ``standardize``."""
        from ckil.algorithms.base import obs_stats

        means, stds = [], []
        for d in data:
            m, s = obs_stats(d.states) if standardize else (np.zeros(d.obs_dim), np.ones(d.obs_dim))
            means.append(torch.as_tensor(m, dtype=torch.float32))
            stds.append(torch.as_tensor(s, dtype=torch.float32))
        hidden = tuple(int(w.shape[1]) for w in net.weights[:-1])
        n_actions = int(net.weights[-1].shape[1])
        return cls(
            net, data[0].obs_dim, n_actions, hidden, net.activation, means, stds, temperature
        )

    def normalized(self, r: int, states: np.ndarray) -> Tensor:
        """Run r's network inputs for ``states`` (float32, as the policy computes them)."""
        return (torch.as_tensor(states, dtype=torch.float32) - self.means[r]) / self.stds[r]

    def policies(self, net: StackedMLP | None = None) -> list[Any]:
        """Each run's :class:`~ckil.policies.MLPPolicy` (of ``net``, default the trained one)."""
        from ckil.policies import MLPPolicy

        net = self.net if net is None else net
        return [
            MLPPolicy(
                self.obs_dim,
                self.n_actions,
                self.hidden,
                self.activation,
                self.means[r].numpy(),
                self.stds[r].numpy(),
                temperature=self.temperature,
                net=net.module(r),
            )
            for r in range(len(self.means))
        ]


def transition_rows(data: Sequence[Any], mlp: MLPRuns) -> RunData:
    """The rows most learners sample: standardised s (``"s"``) and s' (``"s2"``), the action
    (``"a"``) and the terminal flag as a float (``"d"``), per run."""
    return RunData.stack(
        [
            {
                "s": mlp.normalized(r, d.states),
                "s2": mlp.normalized(r, d.next_states),
                "a": torch.as_tensor(d.actions, dtype=torch.long),
                "d": torch.as_tensor(d.terminated, dtype=torch.float32),
            }
            for r, d in enumerate(data)
        ]
    )


# ------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class LogEvent:
    """What a callback receives at every log point: the stage, the update index and each
    run's terms (``terms[r]``)."""

    stage: str
    step: int
    steps: int
    terms: list[dict[str, float]]


Callback = Callable[[LogEvent], None]


@dataclass
class Stage(Generic[S]):
    """A named training phase: ``steps`` calls of ``update(state, batch, step)``.

    ``data`` is the sample set minibatches of ``batch_size`` rows are drawn from (``None``:
    ``update`` gets ``None`` and uses the state as it is, e.g. full-batch descent).
    ``ragged``: runs with less data than ``batch_size`` may draw fewer rows than the others;
    the batch then carries a ``"mask"`` (:meth:`RunData.sample`) that ``update`` honours.
    ``update`` returns its loss terms as ``(R,)`` tensors (detached or not; they are read
    only at log points). ``limits`` maps a term name to the largest ``|value|`` it may
    reach before training stops with a divergence error (for terms that can run away while
    staying finite, such as a critic's Q-values); ``labels`` names such a term in the error
    (e.g. ``"critic max|Q|"`` for ``q_max``).
    """

    name: str
    steps: int
    update: Callable[[S, Batch | None, int], Mapping[str, Tensor]]
    data: RunData | None = None
    batch_size: int = 0
    limits: Mapping[str, float] = field(default_factory=dict)
    labels: Mapping[str, str] = field(default_factory=dict)
    ragged: bool = False


def run_stage(
    algo: str,
    stage: Stage[S],
    state: S,
    runs: Runs,
    *,
    log_every: int,
    progress: bool = False,
    callbacks: Sequence[Callback] = (),
    first: int = 0,
    save: Callable[[int], None] | None = None,
    save_every: int = 0,
) -> None:
    """Train one stage (see the module docstring), from update ``first`` on (a resumed
    stage); ``save(t)`` is called after every ``save_every``-th update, with the number of
    updates done."""
    from ckil.progress import progress_bar

    n = stage.steps
    desc = f"{algo} {stage.name}" + (f" ({len(runs)} runs)" if len(runs) > 1 else "")
    bar = progress_bar(total=n, desc=desc, disable=not progress, unit="upd", initial=first)
    try:
        for t in range(first, n):
            batch = (
                stage.data.sample(runs.rngs, stage.batch_size, stage.ragged)
                if stage.data is not None
                else None
            )
            terms = stage.update(state, batch, t)
            if t % log_every == 0 or t == n - 1:
                rows = _read_terms(algo, stage, t, terms, runs)
                for log, row in zip(runs.logs, rows, strict=True):
                    log.append(t, row)
                event = LogEvent(stage.name, t, n, rows)
                for cb in callbacks:
                    cb(event)
                bar.set_postfix(
                    {k: f"{v:.4g}" for k, v in list(rows[0].items())[:3]}, refresh=False
                )
            bar.update(1)
            if save is not None and (t + 1) % save_every == 0 and t + 1 < n:
                save(t + 1)
    finally:
        bar.close()


def _read_terms(
    algo: str, stage: Stage[Any], t: int, terms: Mapping[str, Tensor], runs: Runs
) -> list[dict[str, float]]:
    """One host read of every term of every run; the divergence checks."""
    names = list(terms)
    r = len(runs)
    values = torch.stack([terms[k].detach().reshape(r).double() for k in names], dim=1).numpy()
    where = (lambda i: f" (run {i}, seed {runs.seeds[i]})") if r > 1 else (lambda i: "")
    # Bounded terms first: a run that has blown up names the quantity that ran away (a
    # non-finite bounded term counts as beyond its limit), then every other term.
    order = sorted(range(len(names)), key=lambda j: names[j] not in stage.limits)
    for i in range(r):
        for j in order:
            k, v = names[j], float(values[i, j])
            limit = stage.limits.get(k)
            if limit is not None and not abs(v) <= limit:
                label = stage.labels.get(k, k)
                raise DivergenceError(
                    f"{algo}: training diverged at update {t}{where(i)}: term '{label}' reached "
                    f"{v:.4g} (limit {limit:g}); lower the learning rate or check the data"
                )
            if not math.isfinite(v):
                raise DivergenceError(
                    f"{algo}: training diverged at update {t}{where(i)}: term '{k}' became {v}"
                )
    return [{k: float(values[i, j]) for j, k in enumerate(names)} for i in range(r)]


def run_stages(
    algo: str,
    stages: Iterator[Stage[S]],
    state: S,
    runs: Runs,
    *,
    log_every: int,
    progress: bool = False,
    callbacks: Sequence[Callback] = (),
    checkpoint: Checkpoint | None = None,
    start: Position | None = None,
    clock: Callable[[], float] | None = None,
) -> None:
    """Run a learner's stages in order (the learner's generator may compute between them).

    With a ``checkpoint`` (:mod:`ckil.algorithms.checkpoint`) the training state is saved
    every ``checkpoint.every`` updates of a stage and once at the end (``clock()``: the
    training time so far, recorded in it). ``start``: the position a resumed training
    continues from (stages before it are not trained again)."""
    from ckil.algorithms.checkpoint import Position
    from ckil.errors import CheckpointError

    start = start or Position()
    last = start
    for i, stage in enumerate(stages):
        if i < start.stage:
            continue
        if i == start.stage and start.name and stage.name != start.name:
            raise CheckpointError(
                f"{algo}: the checkpoint stopped in stage {start.name!r}, but stage {i} of this "
                f"training is {stage.name!r}"
            )
        save = None
        if checkpoint is not None:

            def save(t: int, i: int = i, stage: Stage[S] = stage) -> None:
                assert checkpoint is not None
                pos = Position(i, stage.name, t, stage.steps)
                checkpoint.save(pos, state, runs, clock() if clock else 0.0)

        run_stage(
            algo,
            stage,
            state,
            runs,
            log_every=log_every,
            progress=progress,
            callbacks=callbacks,
            first=start.step if i == start.stage else 0,
            save=save,
            save_every=checkpoint.every if checkpoint is not None else 0,
        )
        last = Position(i, stage.name, stage.steps, stage.steps)
    if checkpoint is not None:
        checkpoint.save(last, state, runs, clock() if clock else 0.0)
