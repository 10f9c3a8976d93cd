"""Experts (heuristic, Stable-Baselines3, shipped) and demonstration collection."""

from ckil.experts.collect import collect, get_expert
from ckil.experts.heuristics import HEURISTICS, HeuristicExpert

__all__ = ["HEURISTICS", "HeuristicExpert", "collect", "get_expert"]
