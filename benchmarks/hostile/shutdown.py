"""The ``shutdown-signals`` class: Signals while a command renames its outputs into place or shuts
the interpreter down."""

from __future__ import annotations

from .cases import Case, Fx


def shutdown_cases(fx: Fx) -> list[Case]:
    return []
