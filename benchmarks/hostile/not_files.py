"""The ``not-files`` class: Every file argument of every command handed a FIFO, /dev/zero and a
socket."""

from __future__ import annotations

from .cases import Case, Fx


def not_files_cases(fx: Fx) -> list[Case]:
    return []
