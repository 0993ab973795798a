"""The ``both-or-neither`` class: Outputs that come in sets (predict's JSON with its PNG) on a full
or failing disk: all of a set or none."""

from __future__ import annotations

from .cases import Case, Fx


def both_or_neither_cases(fx: Fx) -> list[Case]:
    return []
