"""The ``memory`` class: Inputs whose memory grows with a claim, not the work: big maps, pickle
billion laughs, lying headers."""

from __future__ import annotations

from .cases import Case, Fx


def memory_cases(fx: Fx) -> list[Case]:
    return []
