"""The ``handuq`` command line: a thin dispatcher over one module per command.

Each command module in :mod:`handuq.commands` defines ``HELP`` (one line, the command's help
and description), ``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only
when their command runs, so ``handuq --help`` stays fast: it reads each ``HELP`` from the
module's source. ``handuq --help`` prints :data:`DESCRIPTION` (for users; this docstring is for
developers) and the commands in :data:`COMMANDS`' order.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from handuq import __version__, signals
from handuq.errors import held_warnings, report_error

DESCRIPTION = (
    "Calibrated, correlation-aware uncertainty for 3D hand pose: predict, track, train, evaluate."
)

# command name -> its module under handuq.commands, in the order ``handuq --help`` lists them:
# as a user meets them (the demo, photos, videos), then training and evaluation, then the tools
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "predict": "predict",
    "track": "track",
    "synth": "synth",
    "train": "train",
    "pretrain": "pretrain",
    "infer": "infer",
    "evaluate": "evaluate",
    "import-checkpoint": "import_checkpoint",
    "convert-mano": "convert_mano",
    "export-onnx": "export_onnx",
    "params": "params",
}

# the commands that write an output folder (``args.out``): each holds that folder's lock
# (:func:`handuq.fileio.hold_folder`) from before its checks to its end, so that a second
# writer of the folder is refused in one line; ``pretrain --export`` only reads its run folder
WRITES_FOLDER = frozenset(
    {"demo", "predict", "track", "synth", "train", "pretrain", "infer", "evaluate"}
)
# the variables by which a distributed launch (Lightning's, torchrun, SLURM) numbers its
# processes: only the first process holds the lock; the others write the folder it holds
_RANK_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID")


def _load(name: str):  # noqa: ANN202 - returns a module
    return importlib.import_module(f"handuq.commands.{COMMANDS[name]}")


def command_help(name: str) -> str:
    """The ``HELP`` string of command ``name``'s module, read from its source without importing
    it (a command module may import torch)."""
    spec = importlib.util.find_spec(f"handuq.commands.{COMMANDS[name]}")
    tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if any(isinstance(target, ast.Name) and target.id == "HELP" for target in targets):
            return ast.literal_eval(node.value)
    raise LookupError(f"{spec.origin}: defines no HELP string")


class _Parser(argparse.ArgumentParser):
    """Reports a bad command line as one line (``PROG: error: ...``, exit 2), without usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only ``command``'s module is imported to add its arguments."""
    parser = _Parser(prog="handuq", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"handuq {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        help_text = command_help(name)
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            _load(name).add_arguments(command_parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command (``argv``, default ``sys.argv[1:]``) and return its exit code.

    The signal policy is installed first, so a stop while a command's module is still being
    imported (torch takes seconds) ends like any other stop: one line, exit ``128 + signum``;
    the handlers it replaced come back when the command ends (the caller goes on). Other
    libraries' warnings are held (:func:`~handuq.errors.held_warnings`): shown after a command
    that succeeded, dropped when it fails or is stopped.
    """
    return _main(argv, exiting=False)


def console() -> NoReturn:
    """Entry point of the ``handuq`` console script: :func:`main`, then exit with its code.
    When the command has ended, :func:`handuq.signals.finish` hands the rest of the process's
    life (the interpreter's shutdown) to the policy's exit check."""
    sys.exit(_main(None, exiting=True))


def _main(argv: Sequence[str] | None, exiting: bool) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if a in COMMANDS), None)
    prog = f"handuq {command}" if command else "handuq"
    previous = signals.install(prog)
    try:
        try:
            code = _run(argv, command, prog)
        finally:
            signals.finish()  # a stop from here on is recorded, not raised
    except signals.Stopped as stop:  # a second stop while the first, or an error, was reported
        code = signals.report(prog, stop.signum)
    if not exiting and (late := signals.restore(previous)) is not None:
        code = signals.report(prog, late)
    return code


def _run(argv: list[str], command: str | None, prog: str) -> int:
    with held_warnings() as held:  # other libraries' warnings: shown on success only
        try:
            code = _dispatch(argv, command)
        except signals.Stopped as stop:
            return signals.report(prog, stop.signum)
        except Exception as error:  # noqa: BLE001 - every error is one line; see report_error
            print(f"{prog}: error: {report_error(error)}", file=sys.stderr)
            return 2
    if (signum := signals.stopped()) is not None:  # a stop some library caught and dropped
        return signals.report(prog, signum)
    if code == 0:
        held.show()
    return code


def _dispatch(argv: list[str], command: str | None) -> int:
    try:
        args = build_parser(command).parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a bad command line (one line printed)
        return stop.code if isinstance(stop.code, int) else 2
    if args.command is None:
        build_parser().print_help()
        return 2
    with contextlib.ExitStack() as stack:
        if (folder := _output_folder(args)) is not None:
            from handuq.fileio import hold_folder  # numpy and YAML: not for ``handuq --help``

            stack.enter_context(hold_folder(folder))
        return int(_load(args.command).run(args) or 0)


def _output_folder(args: argparse.Namespace) -> str | None:
    """The folder ``args``' command writes, whose lock it must hold (:data:`WRITES_FOLDER`);
    ``None`` for a command that writes none and in a distributed launch's later processes."""
    if args.command not in WRITES_FOLDER or getattr(args, "export", None) is not None:
        return None
    if any(os.environ.get(name, "0") != "0" for name in _RANK_VARIABLES):
        return None
    return args.out


if __name__ == "__main__":
    console()
