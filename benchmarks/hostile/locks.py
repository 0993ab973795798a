"""The ``locks`` class: Two writers into one output folder at once: the second is refused in one
line."""

from __future__ import annotations

from .cases import Case, Fx


def locks_cases(fx: Fx) -> list[Case]:
    return []
