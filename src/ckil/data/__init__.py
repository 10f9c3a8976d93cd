"""Demonstration data: frozen episodes and datasets, (s, a, s', a') tuples, subsampling, I/O."""

from ckil.data.episodes import Dataset, Episode, from_arrays
from ckil.data.io import FORMAT_VERSION, load_dataset, save_dataset
from ckil.data.minari_io import from_minari, to_minari
from ckil.data.transitions import Transitions, subsample, to_transitions

__all__ = [
    "FORMAT_VERSION",
    "Dataset",
    "Episode",
    "Transitions",
    "from_arrays",
    "from_minari",
    "load_dataset",
    "save_dataset",
    "subsample",
    "to_minari",
    "to_transitions",
]
