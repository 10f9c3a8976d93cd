"""The set-up of the single-update tests: two runs of one learner in one state."""

from __future__ import annotations

from typing import Any

import torch

from ckil.algorithms.engine import Runs
from ckil.data import to_transitions


def first_batch_of_two_runs(learner: Any, demos: Any, batch_size: int) -> tuple:
    """Runs 0 and 1 of ``learner`` on the same data: ``(runs, state, stage, batch)``, with
    ``stage`` the first training stage and ``batch`` its first sampled batch."""
    data = to_transitions(demos)
    runs = Runs((0, 1))
    state = learner.init_state([data, data], learner.config, runs)
    stage = next(iter(learner.stages(state, learner.config)))
    return runs, state, stage, stage.data.sample(runs.rngs, batch_size)


def scale_run_zero(net: torch.nn.Module, factor: float = 4.0) -> None:
    """Multiply run 0's parameters of a stacked network by ``factor``, so that the two runs'
    outputs differ in size and a term read from the wrong run shows."""
    with torch.no_grad():
        for p in net.parameters():
            p[0] *= factor
