"""Every file argument of every command, handed a FIFO, ``/dev/zero`` and a Unix socket: each
refused in one line naming the path, within seconds (no read blocks on the FIFO, none reads
``/dev/zero`` until memory runs out).

The table :data:`FILE_ARGUMENTS` lists the arguments; a test derives the file arguments from
the commands' parsers, so that a new one fails until it is in the table. The commands run in
this process (:func:`handuq.cli.main`), each under a
``SIGALRM`` deadline that turns a hang into a failure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from handuq.cli import COMMANDS, build_parser, main
from handuq.commands.arguments import path_text

DEADLINE_S = 20  # a refusal takes well under a second once the command's imports are done

# (command, option or positional dest) -> argv with FILE where the hostile path goes; the
# other files the argv names are valid ones of the folder the test gives ({D})
FILE_ARGUMENTS: dict[tuple[str, str], list[str]] = {
    ("demo", "--mano"): ["demo", "--mano", "FILE.npz", "--no-progress", "--out", "{D}/out"],
    ("predict", "inputs"): ["predict", "FILE.png", "--out", "{D}/out"],
    ("predict", "--checkpoint"): ["predict", "{D}/img.png", "--checkpoint", "FILE.ckpt", "--out",
                                  "{D}/out"],
    ("predict", "--boxes"): ["predict", "{D}/img.png", "--boxes",
                             "FILE.json", "--out", "{D}/out"],
    ("track", "inputs"): ["track", "FILE.mp4", "--out", "{D}/out"],
    ("track", "--checkpoint"): ["track", "{D}/img.png", "--checkpoint", "FILE.ckpt", "--out",
                                "{D}/out"],
    ("synth", "--mano"): ["synth", "--mano", "FILE.npz", "--n", "1", "--n-eval", "0", "--quiet",
                          "--out", "{D}/out"],
    ("train", "--config"): ["train", "--config", "FILE.yaml", "--out", "{D}/out"],
    ("pretrain", "--config"): ["pretrain", "--config", "FILE.yaml", "--out", "{D}/out"],
    ("pretrain", "--checkpoint"): ["pretrain", "--out", "{D}/out", "--export", "{D}/w.ckpt",
                                   "--checkpoint", "FILE.ckpt"],
    ("infer", "--checkpoint"): ["infer", "--checkpoint", "FILE.ckpt", "--dataset", "freihand",
                                "--root", "{D}/gt", "--out", "{D}/out"],
    ("evaluate", "--gt"): ["evaluate", "--gt", "FILE.json", "--pred", "{D}/pred.json", "--out",
                           "{D}/out"],
    ("evaluate", "--pred"): ["evaluate", "--gt", "{D}/gt", "--pred", "FILE.json", "--out",
                             "{D}/out"],
    ("evaluate", "--uncertainty"): ["evaluate", "--gt", "{D}/gt", "--pred", "{D}/pred.json",
                                    "--uncertainty", "FILE.npz", "--out", "{D}/out"],
    ("evaluate", "--map"): ["evaluate", "--gt", "{D}/gt", "--pred", "{D}/pred.json",
                            "--map", "m=FILE.csv", "--out", "{D}/out"],
    ("import-checkpoint", "checkpoint"): ["import-checkpoint", "FILE.ckpt", "--out",
                                          "{D}/out.ckpt"],
    ("convert-mano", "input"): ["convert-mano", "FILE.npz", "{D}/out.npz"],
    ("export-onnx", "checkpoint"): ["export-onnx", "FILE.ckpt", "{D}/out.onnx"],
}  # fmt: skip

# arguments that name what the command writes, or a dataset folder, not a file it reads
NOT_READ = {"out", "output", "export", "root"}
FILE_NAMES = {"mano", "checkpoint", "boxes", "config", "gt", "pred", "uncertainty", "map"}
FILE_METAVARS = ("FILE", "IN.", "CKPT", "IMAGES", "VIDEO")


def file_arguments() -> set[tuple[str, str]]:
    """``(command, option or dest)`` of every argument typed as a path (``Path``,
    :func:`~handuq.commands.arguments.path_text`), named like a file or with a file's
    metavar; those in :data:`NOT_READ` left out."""
    found = set()
    for command in COMMANDS:
        parser = build_parser(command)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        for action in sub.choices[command]._actions:
            if action.dest in NOT_READ or action.nargs == 0:
                continue
            metavar = str(action.metavar or "")
            if (
                action.type in (Path, path_text)
                or (action.type is None and action.dest in FILE_NAMES)
                or (action.type is None and metavar.startswith(FILE_METAVARS))
            ):
                name = action.option_strings[0] if action.option_strings else action.dest
                found.add((command, name))
    return found


def test_the_table_holds_every_file_argument():
    assert file_arguments() == set(FILE_ARGUMENTS)


def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _dev_zero(path: Path) -> None:
    path.symlink_to("/dev/zero")


def _socket(path: Path) -> None:
    short = tempfile.mkdtemp(prefix="hq-")  # a socket's path holds at most 107 bytes
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(f"{short}/s")
    os.rename(f"{short}/s", path)
    os.rmdir(short)


NOT_FILES: dict[str, Callable[[Path], None]] = {
    "fifo": _fifo,
    "dev-zero": _dev_zero,
    "socket": _socket,
}


class Hang(BaseException):  # not caught by the CLI's one-line errors
    pass


@contextlib.contextmanager
def deadline(seconds: int) -> Iterator[None]:
    def expire(signum: int, frame: object) -> None:
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Valid files for the other arguments: an image, a ground-truth folder, predictions."""
    folder = tmp_path_factory.mktemp("inputs")
    Image.fromarray(np.full((64, 64, 3), 128, np.uint8)).save(folder / "img.png")
    rng = np.random.default_rng(0)
    joints, vertices = rng.normal(size=(2, 21, 3)).tolist(), rng.normal(size=(2, 778, 3)).tolist()
    (folder / "gt").mkdir()
    (folder / "gt/evaluation_xyz.json").write_text(json.dumps(joints))
    (folder / "gt/evaluation_verts.json").write_text(json.dumps(vertices))
    (folder / "pred.json").write_text(json.dumps([joints, vertices]))
    return folder


@pytest.mark.parametrize("kind", NOT_FILES)
@pytest.mark.parametrize("argument", FILE_ARGUMENTS, ids="{0[0]} {0[1]}".format)
def test_a_file_argument_that_is_not_a_file_is_refused_naming_it(
    argument, kind, inputs, tmp_path, capsys
):
    template = FILE_ARGUMENTS[argument]
    token = next(t for t in template if "FILE" in t)
    name = token.split("FILE", 1)[1]
    hostile = tmp_path / f"input{name}"
    NOT_FILES[kind](hostile)
    argv = [t.replace("{D}", str(inputs)).replace(f"FILE{name}", str(hostile)) for t in template]
    argv = [t.replace(str(inputs) + "/out", str(tmp_path / "out")) for t in argv]
    with deadline(DEADLINE_S):
        code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err, err
    first = err.splitlines()[0]  # predict adds its summary of the images that failed
    assert first.startswith(f"handuq {argument[0]}: error: {hostile}: "), err
    assert len(err.splitlines()) == 1 or argument == ("predict", "inputs"), err
