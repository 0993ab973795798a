"""User-facing errors: one line naming the file, the sample and the problem."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from os import PathLike
from typing import TypeVar

# what torch's CPU and CUDA allocators say when an allocation fails
_OUT_OF_MEMORY = re.compile(r"can't allocate memory|out of memory", re.IGNORECASE)
Item = TypeVar("Item")
Checked = TypeVar("Checked")


class HandUQError(Exception):
    """An error caused by the user's input or environment, reported as one line (exit code 2)."""


class InputError(HandUQError):
    """Bad input data: names the file, optionally the sample index, and the problem."""

    def __init__(
        self, path: str | PathLike[str] | None, problem: str, sample: int | None = None
    ) -> None:
        self.path = None if path is None else str(path)
        self.sample = sample
        self.problem = problem
        parts = [p for p in (self.path, None if sample is None else f"sample {sample}") if p]
        super().__init__(printable(": ".join([*parts, problem])))


class NonFinitePrediction(InputError):
    """A network's output for a hand holds a NaN or an infinity: the checkpoint's fault."""


def printable(text: str) -> str:
    """``text`` with every character that is not printable (a newline or other control
    character in a file or member name, an undecodable byte kept by ``surrogateescape``)
    written as its Python escape (``\\n``, ``\\x1b``, ``\\udcff``), so a message is one line."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def check_each(
    path: str | PathLike[str] | None,
    what: str,
    items: Iterable[Item],
    check: Callable[[Item], Checked],
    sample: int | None = None,
) -> list[Checked]:
    """``[check(item) for item in items]``; a ``ValueError`` of item ``k`` becomes an
    :class:`InputError` of ``path`` (and ``sample``) saying ``{what} {k}: {error}``."""
    checked = []
    for k, item in enumerate(items):
        try:
            checked.append(check(item))
        except ValueError as error:
            raise InputError(path, f"{what} {k}: {error}", sample=sample) from None
    return checked


def report_error(error: Exception) -> str:
    """The one line the CLI prints for ``error``, whatever its type.

    handuq's own errors (:class:`HandUQError`: the file, the sample, the problem), an
    :class:`OSError` (``PATH: problem``) and a :class:`ValueError` reaching the library's own
    checks say what they say; memory, recursion and arithmetic limits and any other exception
    say what was hit, with ``HANDUQ_TRACEBACK=1`` to print the traceback as well. Whatever it
    says is :func:`printable`: one line, whatever the names in it hold.
    """
    return printable(_error_line(error))


def _error_line(error: Exception) -> str:
    if isinstance(error, OSError):
        return describe_os_error(error)
    if isinstance(error, (HandUQError, ValueError)) and str(error):
        return str(error)
    if os.environ.get("HANDUQ_TRACEBACK"):
        import traceback

        traceback.print_exception(error)
    kind = {
        MemoryError: "not enough memory for this input",
        RecursionError: "input nested too deeply",
    }.get(type(error), f"unexpected {type(error).__name__}")
    if isinstance(error, RuntimeError) and _OUT_OF_MEMORY.search(str(error)):
        kind = "not enough memory for this input"  # torch's allocators raise RuntimeError
    detail = str(error).splitlines()[0] if str(error) else ""
    return f"{kind}{': ' + detail if detail else ''} (HANDUQ_TRACEBACK=1 shows where)"


def describe_os_error(error: OSError) -> str:
    """``PATH: problem`` for an :class:`OSError` (the path first, as :class:`InputError` does)."""
    problem = error.strerror or str(error)
    paths = [p for p in (error.filename, error.filename2) if p is not None]
    return ": ".join([*(str(p) for p in paths), problem]) if paths else problem


class HeldWarnings:
    """The warnings of other libraries held by :func:`held_warnings`, in order."""

    def __init__(self) -> None:
        self.messages: list[warnings.WarningMessage] = []

    def show(self) -> None:
        """Show the held warnings (as they would have been shown), then forget them."""
        for m in self.messages:
            warnings.showwarning(m.message, m.category, m.filename, m.lineno, m.file, m.line)
        self.messages = []


@contextlib.contextmanager
def held_warnings() -> Iterator[HeldWarnings]:
    """Within the block a warning issued by handuq's own code is shown as it comes; one issued
    by another library (numpy's overflow, PIL's, Lightning's) is held, for the caller to show
    on success (:meth:`HeldWarnings.show`) or drop on an error, whose one line then stands
    alone. ``HANDUQ_WARNINGS=1`` shows every warning as it comes. Forked workers inherit it."""
    held = HeldWarnings()
    with warnings.catch_warnings():
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
            if os.environ.get("HANDUQ_WARNINGS") or _issued_by_handuq():
                shown(message, category, filename, lineno, file, line)
            else:
                held.messages.append(
                    warnings.WarningMessage(message, category, filename, lineno, file, line)
                )

        warnings.showwarning = show
        yield held


def _issued_by_handuq() -> bool:
    """Whether the code that issued the warning being shown is handuq's: the first frame above
    ``showwarning`` outside the :mod:`warnings` module (``warnings.warn`` itself is C)."""
    frame = sys._getframe(2)  # above show() and this function
    while frame is not None and frame.f_globals.get("__name__") == "warnings":
        frame = frame.f_back
    name = "" if frame is None else str(frame.f_globals.get("__name__", ""))
    return name == "handuq" or name.startswith("handuq.")


@contextlib.contextmanager
def quiet_loggers(names: Iterable[str], level: int) -> Iterator[None]:
    """Within the block the loggers ``names`` drop their lines below ``level`` (a
    ``logging`` level); their own levels come back after it."""
    loggers = [logging.getLogger(name) for name in names]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(level)
    try:
        yield
    finally:
        for logger, previous in zip(loggers, levels, strict=True):
            logger.setLevel(previous)
