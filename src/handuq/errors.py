"""User-facing errors: one line naming the file, the sample and the problem."""

from __future__ import annotations

from os import PathLike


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
        super().__init__(": ".join([*parts, problem]))
