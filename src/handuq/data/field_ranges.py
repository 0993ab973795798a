"""Config dataclasses whose fields state the values they accept, checked when one is made.

A field is declared ``name: float = ranged(default, low, high)`` and its dataclass calls
:func:`check_ranges` from ``__post_init__``: a value that is not finite or lies outside
``[low, high]``, or a field annotated ``int`` given anything but an integer, raises
``ValueError`` naming the field. :func:`field_ranges` lists ``{name: (low, high)}``.
"""

from __future__ import annotations

from dataclasses import field, fields
from typing import Any

import numpy as np

__all__ = ["check_ranges", "field_ranges", "ranged"]


def ranged(default: float, low: float, high: float) -> Any:
    """A dataclass field of ``default`` that accepts the values in ``[low, high]``."""
    return field(default=default, metadata={"range": (low, high)})


def field_ranges(config: Any) -> dict[str, tuple[float, float]]:
    """``{name: (low, high)}`` of every field of the dataclass (or instance) ``config``."""
    return {item.name: item.metadata["range"] for item in fields(config)}


def check_ranges(config: Any) -> None:
    """Refuse (``ValueError``) the first field of ``config`` whose value its range refuses (an
    integer first where the field is annotated ``int``, then finite, then within range)."""
    for item in fields(config):
        value = getattr(config, item.name)
        if item.type in ("int", int) and (
            isinstance(value, bool) or not isinstance(value, (int, np.integer))
        ):
            raise ValueError(f"{item.name} must be an integer, got {value!r}")
        if not np.isfinite(value):
            raise ValueError(f"{item.name} must be finite, got {value}")
        low, high = item.metadata["range"]
        if not low <= value <= high:
            raise ValueError(f"{item.name} must be in [{low:g}, {high:g}], got {value}")
