"""Experts (heuristic, Stable-Baselines3, shipped zoo experts), collection and pools."""

from ckil.experts.collect import collect, get_expert
from ckil.experts.heuristics import HEURISTICS, HeuristicExpert
from ckil.experts.pools import get_pool, load_pool

__all__ = ["HEURISTICS", "HeuristicExpert", "collect", "get_expert", "get_pool", "load_pool"]
