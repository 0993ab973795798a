"""The uncertainty heads, one module per kind, each holding its Gaussian and the head that
predicts it (:mod:`.base` holds the contract and the registry).

Importing this package imports every module in it, and each head class enters the registry by
its own ``@register_head``, so a new head is one new module here: :data:`HEADS`, every command
and every registry-wide test pick it up. The kinds: :data:`HEAD_KINDS` (``handuq params`` lists
them with their Table 1 rows).
"""

from __future__ import annotations

import importlib
import pkgutil

from handuq.uncertainty.heads.base import (
    HEADS,
    UncertaintyHead,
    make_head,
    parameter_count,
    recommended_kind,
    register_head,
    trainable_parameters,
)

__all__ = [
    "HEADS",
    "HEAD_KINDS",
    "UncertaintyHead",
    "make_head",
    "parameter_count",
    "recommended_kind",
    "register_head",
    "trainable_parameters",
]


def _register_every_head() -> tuple[str, ...]:
    """Import each module of this package (by name), then order :data:`HEADS`: the paper's
    release heads first, then handuq's, each group in module order."""
    for name in sorted(module.name for module in pkgutil.iter_modules(__path__)):
        importlib.import_module(f"{__name__}.{name}")
    ordered = sorted(HEADS.items(), key=lambda item: not item[1].in_release)
    HEADS.clear()
    HEADS.update(ordered)
    return tuple(HEADS)


HEAD_KINDS: tuple[str, ...] = _register_every_head()
