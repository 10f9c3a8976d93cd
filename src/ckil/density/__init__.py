"""Bandwidth rules, conditional KDE and its balance statistics (dense and neighbour backends)."""

from ckil.density.bandwidth import PAPER_H1, paper_h1, rule_of_thumb, select_bandwidth_cv
from ckil.density.ckde import BalanceStatistics, ConditionalKDE, default_h3
from ckil.density.kernels import ACTION_KERNELS, ProductKernel

__all__ = [
    "ACTION_KERNELS",
    "PAPER_H1",
    "BalanceStatistics",
    "ConditionalKDE",
    "ProductKernel",
    "default_h3",
    "paper_h1",
    "rule_of_thumb",
    "select_bandwidth_cv",
]
