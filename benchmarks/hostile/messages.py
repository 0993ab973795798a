"""The ``messages`` class: Errors that must name the file, member and sample in one line, with no
third-party warning around them."""

from __future__ import annotations

from .cases import Case, Fx


def messages_cases(fx: Fx) -> list[Case]:
    return []
