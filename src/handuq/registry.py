"""One lookup for every name registry (model, training and demo presets, head kinds).

A registry is a plain ``dict`` from a name to what it names (a config or a factory);
:func:`lookup` reads it and refuses an unknown name with the list of the valid ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

__all__ = ["lookup"]

_V = TypeVar("_V")


def lookup(registry: Mapping[str, _V], name: str, what: str) -> _V:
    """``registry[name]``; ``ValueError("unknown {what} 'name'; valid: a, b, ...")`` otherwise."""
    if name not in registry:
        raise ValueError(f"unknown {what} {name!r}; valid: {', '.join(registry)}")
    return registry[name]
