"""The ``handuq`` command line: a thin dispatcher over one module per command.

Each command module in :mod:`handuq.commands` defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their
command runs, so ``handuq --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Sequence
from typing import NoReturn

from handuq import __version__
from handuq.errors import HandUQError

# command name -> (module under handuq.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "params": ("params", "print the paper's Table 1: parameters of each uncertainty head"),
    "evaluate": ("evaluate", "pose and uncertainty metrics, calibration, report and figures"),
    "convert-mano": ("convert_mano", "convert a MANO pickle into a pickle-free .npz"),
    "synth": ("synth", "generate a synthetic dataset in FreiHAND's layout"),
    "import-checkpoint": ("import_checkpoint", "import a HaMeR or paper-release checkpoint"),
    "train": ("train", "train a model with Lightning"),
    "pretrain": ("pretrain", "pre-train a CPU model on hands rendered on the fly"),
    "demo": ("demo", "reproduce the paper's study end to end on the embedded defaults"),
    "infer": ("infer", "predict a whole FreiHAND / HO3D / synthetic split for handuq evaluate"),
    "predict": ("predict", "3-D hands with uncertainty for images: JSON and overlays"),
    "export-onnx": ("export_onnx", "export a checkpoint with its uncertainty head to ONNX"),
}


def _load(name: str):  # noqa: ANN202 - returns a module
    return importlib.import_module(f"handuq.commands.{COMMANDS[name][0]}")


class _Parser(argparse.ArgumentParser):
    """Reports a bad command line as one line (``PROG: error: ...``, exit 2), without usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only ``command``'s module is imported to add its arguments."""
    parser = _Parser(prog="handuq", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"handuq {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (_, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            _load(name).add_arguments(command_parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``handuq`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if a in COMMANDS), None)
    try:
        args = build_parser(command).parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a bad command line (one line printed)
        return stop.code if isinstance(stop.code, int) else 2
    if args.command is None:
        build_parser().print_help()
        return 2
    if args.command not in LIGHTNING_SIGTERM:
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(_load(args.command).run(args) or 0)
    except HandUQError as error:
        print(f"handuq {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # an unreadable input, an unwritable output, a full disk
        print(f"handuq {args.command}: error: {describe_os_error(error)}", file=sys.stderr)
        return 2
    except ValueError as error:  # a bad value that reached the library's own checks
        print(f"handuq {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"handuq {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"handuq {args.command}: stopped by SIGTERM", file=sys.stderr)
        return 128 + signal.SIGTERM


# Commands whose training loop handles SIGTERM itself (it saves last.ckpt and stops).
LIGHTNING_SIGTERM = ("train", "pretrain")


class Terminated(BaseException):
    """Raised by the SIGTERM handler so that ``finally`` blocks remove temporary files."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def describe_os_error(error: OSError) -> str:
    """``PATH: problem`` for an :class:`OSError` (the path first, as :class:`InputError` does)."""
    problem = error.strerror or str(error)
    paths = [p for p in (error.filename, error.filename2) if p is not None]
    return ": ".join([*(str(p) for p in paths), problem]) if paths else problem


if __name__ == "__main__":
    sys.exit(main())
