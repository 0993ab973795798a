"""The ``silent-values`` class: Values that must be refused, not accepted silently (strings for
numbers, negative scales, contradicting files)."""

from __future__ import annotations

from .cases import Case, Fx


def silent_values_cases(fx: Fx) -> list[Case]:
    return []
