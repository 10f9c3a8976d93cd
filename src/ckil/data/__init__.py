"""Demonstration data: frozen episodes and datasets, (s, a, s', a') tuples, subsampling, I/O."""

from ckil.data.episodes import Dataset, Episode, from_arrays
from ckil.data.io import FORMAT_VERSION, load_dataset, save_dataset
from ckil.data.transitions import Transitions, subsample, to_transitions

__all__ = [
    "FORMAT_VERSION",
    "Dataset",
    "Episode",
    "Transitions",
    "from_arrays",
    "load_dataset",
    "save_dataset",
    "subsample",
    "to_transitions",
]
