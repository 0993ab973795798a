"""The ``slow-refusals`` class: Refusals of a bad config or input that must come before Lightning
or a model is loaded."""

from __future__ import annotations

from .cases import Case, Fx


def slow_refusals_cases(fx: Fx) -> list[Case]:
    return []
