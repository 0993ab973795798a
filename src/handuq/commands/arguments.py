"""Argument helpers shared by the commands: flags, choices, and parsed options passed on by
name (a command's options are named for the parameters they set)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

__all__ = ["add_choice", "add_flag", "options_of", "path_text"]


def add_flag(parser: argparse._ActionsContainer, flag: str, help: str) -> None:
    """An option without a value: ``True`` when given, else ``False``."""
    parser.add_argument(flag, action="store_true", help=help)


def add_choice(
    parser: argparse._ActionsContainer, flag: str, choices: Sequence[str], help: str
) -> None:
    """An option taking one of ``choices``, the first by default."""
    parser.add_argument(flag, choices=choices, default=choices[0], help=help)


def options_of(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """``{name: args.name}`` of the parsed options ``names``, to pass on as keywords."""
    return {name: getattr(args, name) for name in names}


def path_text(text: str) -> str:
    """The argparse ``type`` of every path argument: the text, refused if empty (an empty path
    is the current folder to :class:`pathlib.Path`: ``predict ''`` would read every photo
    there)."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path")
    return text
