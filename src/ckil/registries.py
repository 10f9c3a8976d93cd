"""The one way ckil keeps a registry of named things (metrics, report sections, ...)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from ckil.errors import CkilError

__all__ = ["registrar"]

T = TypeVar("T")


def registrar(table: dict[str, T], kind: str) -> Callable[[str], Callable[[T], T]]:
    """A decorator factory that adds functions to ``table`` under unique names:
    ``register = registrar(TABLE, "metric")``, then ``@register("name")``. A second
    registration under the same name is a :class:`~ckil.errors.CkilError` naming ``kind``."""

    def register(name: str) -> Callable[[T], T]:
        def deco(obj: T) -> T:
            if name in table:
                raise CkilError(f"{kind} {name!r} is already registered")
            table[name] = obj
            return obj

        return deco

    return register
