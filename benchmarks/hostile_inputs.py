"""Hostile-input battery: hundreds of careless or hostile inputs against every ``handuq`` command.

Each case runs one real ``handuq`` command as its own subprocess, in a fresh case folder (its
working directory, with ``TMPDIR`` inside it), under ``RLIMIT_AS`` = 6 GiB (``--mem-gib``) and a
time limit, and checks the promises of ``docs/reliability.md``. A case is BROKEN when:

- the exit code is not the expected one: 2 for a refusal, 0 for an input that must work, 0 or
  2 where either is fine, ``128 + signum`` for a stop signal; a time-out, a death by a signal
  (a crash, the kernel's OOM killer) or any other code is always BROKEN;
- it exits 0 while a JSON or ``.npz`` output holds NaN, an infinity or a ``null`` in an array;
- stderr holds a Python traceback; an error exit prints more than one stderr line (progress
  bars aside: lines with a ``\\r`` or ``it/s``) or a first line that does not start with
  ``handuq CMD: error: `` (``predict``'s documented per-image failure list is allowed);
- a file or folder outside the command's outputs was created, changed or removed: the case
  folder (and the ``tmp*``/``pymp-*`` entries left in its ``TMPDIR``; library caches there
  aside) and the shared fixtures are compared before and after, ``/dev/null`` must stay a
  character device, no new ``/dev``, ``/proc``, ``/sys`` entry;
- a ``.*.tmp`` file or a ``.*.partial-*`` folder is left behind;
- a file it read ran code: the pickle and YAML payloads run ``touch $HANDUQ_HOSTILE_MARKER``
  (the fixture build checks that ``pickle.load`` really runs it);
- a process of its process group is still running 5 s after it ended;
- signals: the last stderr line is not ``handuq CMD: stopped by SIGNAME`` (training:
  ``stopped by SIGNAME at step N; saved CKPT; resume: CMD``, and ``CMD --max-steps N+2``
  must then exit 0).

Classes: ``clean`` (baselines that must work), ``output-path``, ``non-finite``,
``bounded-reader``, ``limits``, ``malicious-pickle``, ``signals``. Fixtures (a 16+16 sample
synthetic set, tiny checkpoints, ``infer`` predictions, a 2-step pre-training run, images,
payload files) are built under ``OUT/fixtures`` and reused by later runs with the same
``--out`` (delete that folder to rebuild them).

Run from the repository root (about an hour for everything on 2 shared CPU cores)::

    .venv/bin/python benchmarks/hostile_inputs.py --out /tmp/hostile [--only CLASS] [--jobs 2]

``--only`` takes classes (comma-separated, repeatable), ``--grep`` a substring of case names,
``--list`` prints the cases without running them. Prints one line per case and a summary,
writes ``OUT/results.json`` and ``OUT/results.md``; the exit code is 1 if any case is BROKEN
(or could not be set up).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import io
import json
import math
import os
import platform
import random
import re
import resource
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CLASSES = (
    "clean",
    "output-path",
    "non-finite",
    "bounded-reader",
    "limits",
    "malicious-pickle",
    "signals",
)
PAYLOAD_SHELL = 'touch "${HANDUQ_HOSTILE_MARKER:-/tmp/handuq-hostile-payload-ran}"'
TEMPORARY = re.compile(r"^(tmp|pymp-)")  # tempfile's and multiprocessing's names
LEFTOVER = re.compile(r"^\..+\.tmp$|^\..+\.partial-")
TRACEBACK = "Traceback (most recent call last)"
STOP_AT_STEP = re.compile(
    r"^handuq (\S+): stopped by (SIG[A-Z]+) at step (\d+); saved (.+?); resume: (.+)$"
)
DEEP = 10_000
DEEP_LIST = "[" * DEEP + "]" * DEEP
DEEP_OBJECT = '{"a": ' * DEEP + "1" + "}" * DEEP
BIG = "1" + "0" * 30  # 10**30
HUGE_SEED = str(2**70)

Setup = Callable[[Path], None]


# --- cases --------------------------------------------------------------------------------


@dataclass(frozen=True)
class SignalPlan:
    """Send ``signum`` once ``after_glob`` (relative to the case folder) matches, or
    ``after_seconds`` after the start; to the whole process group (Ctrl-C) with ``group``.
    ``training``: expect the stop-at-step line and check its resume command."""

    signum: int
    after_glob: str = ""
    after_seconds: float = 0.0
    group: bool = False
    training: bool = False


@dataclass(frozen=True)
class Case:
    """One hostile input. ``argv`` follows ``handuq``; ``{C}`` stands for the case folder in
    ``argv``, ``outputs``, ``protected`` and ``absent``. ``outputs``: paths (relative to the
    case folder, or absolute) the command may create or change, everything below them
    included, but ``protected`` paths; ``absent``: paths that must not exist afterwards.
    ``expect``: ``refuse`` (exit 2), ``ok`` (exit 0) or ``either``."""

    name: str
    klass: str
    argv: tuple[str, ...]
    setup: Setup | None = None
    expect: str = "refuse"
    outputs: tuple[str, ...] = ("out",)
    protected: tuple[str, ...] = ()
    absent: tuple[str, ...] = ()
    timeout: float = 120.0
    plan: SignalPlan | None = None

    @property
    def command(self) -> str:
        return self.argv[0]


def case(name: str, klass: str, argv: Iterable[str], **options: Any) -> Case:
    return Case(name=name, klass=klass, argv=tuple(argv), **options)


@dataclass(frozen=True)
class Fx:
    """Paths of the shared fixtures."""

    root: str

    def p(self, *parts: str) -> str:
        return os.path.join(self.root, *parts)


# --- setup helpers ------------------------------------------------------------------------


def expand(text: str, cdir: Path) -> str:
    return text.replace("{C}", str(cdir))


def chain(*setups: Setup | None) -> Setup | None:
    steps = [s for s in setups if s is not None]
    if not steps:
        return None

    def setup(cdir: Path) -> None:
        for step in steps:
            step(cdir)

    return setup


def put(rel: str, data: bytes | str | Callable[[], bytes | str]) -> Setup:
    """Write ``data`` (or what ``data()`` returns, computed at setup) to ``rel``."""

    def setup(cdir: Path) -> None:
        content = data() if callable(data) else data
        path = cdir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content.encode() if isinstance(content, str) else content)

    return setup


def fifo(rel: str) -> Setup:
    def setup(cdir: Path) -> None:
        (cdir / rel).parent.mkdir(parents=True, exist_ok=True)
        os.mkfifo(cdir / rel)

    return setup


def link(rel: str, target: str) -> Setup:
    def setup(cdir: Path) -> None:
        (cdir / rel).parent.mkdir(parents=True, exist_ok=True)
        os.symlink(expand(target, cdir), cdir / rel)

    return setup


def folder(rel: str, mode: int = 0o755, keep: bool = False) -> Setup:
    """A folder (with a ``keep.txt`` in it when ``keep``), then its mode."""

    def setup(cdir: Path) -> None:
        path = cdir / rel
        path.mkdir(parents=True, exist_ok=True)
        if keep:
            (path / "keep.txt").write_text("the user's file\n")
        path.chmod(mode)

    return setup


def copy(rel: str, source: str) -> Setup:
    def setup(cdir: Path) -> None:
        target = cdir / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if os.path.isdir(source):
            shutil.copytree(source, target)
        else:
            shutil.copyfile(source, target)

    return setup


def root_with(rel: str, source: str, replaced: str, content: Setup) -> Setup:
    """A dataset folder ``rel`` whose entries link to ``source``'s, but ``replaced``, which
    ``content`` writes (given the case folder, the path ``rel/replaced`` relative to it)."""

    def setup(cdir: Path) -> None:
        (cdir / rel).mkdir(parents=True)
        for entry in sorted(os.listdir(source)):
            if entry != replaced:
                os.symlink(os.path.join(source, entry), cdir / rel / entry)
        content(cdir)

    return setup


def npz_bytes(**arrays: Any) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def npy_bytes(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


class Payload:
    """Unpickling this runs ``os.system(PAYLOAD_SHELL)``."""

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.system, (PAYLOAD_SHELL,))


def payload_object_array() -> np.ndarray:
    array = np.empty(2, dtype=object)
    array[0], array[1] = Payload(), "x"
    return array


# --- the commands -------------------------------------------------------------------------


def sets(values: Iterable[str]) -> list[str]:
    return [item for value in values for item in ("--set", value)]


def train_sets(fx: Fx, *extra: str) -> list[str]:
    """A few-step tiny run on the fixture set, no validation, no progress bar."""
    return [
        f"data.train.0.root={fx.p('data')}",
        "data.train.0.subset=16",
        "data.val=[]",
        "data.batch_size=4",
        "trainer.checkpoint_every_steps=2",
        "trainer.log_every_steps=1",
        "trainer.progress_bar=false",
        "trainer.accelerator=cpu",
        "loss.num_samples=4",
        *extra,
    ]


PRETRAIN_SETS = [
    "data.train.0.hands=64",
    "data.val.0.hands=8",
    "data.batch_size=4",
    "data.val_batch_size=8",
    "data.num_workers=0",
    "trainer.val_every_steps=200",
    "trainer.checkpoint_every_steps=2",
    "trainer.accelerator=cpu",
]


def synth_argv(out: str, *extra: str) -> list[str]:
    return ["synth", "--out", out, "--n", "2", "--n-eval", "0", "--size", "32", "--quiet", *extra]


def train_argv(
    fx: Fx, out: str, *extra: str, overrides: Iterable[str] = (), max_steps: str = "1"
) -> list[str]:
    """``max_steps=""``: no ``--max-steps`` (which would win over ``trainer.max_steps``)."""
    steps = ["--max-steps", max_steps] if max_steps else []
    return [
        "train",
        "--preset",
        "tiny",
        *sets(train_sets(fx, *overrides)),
        *steps,
        "--out",
        out,
        *extra,
    ]


def pretrain_argv(out: str, *extra: str, overrides: Iterable[str] = ()) -> list[str]:
    return [
        "pretrain",
        *sets([*PRETRAIN_SETS, *overrides]),
        "--max-steps",
        "1",
        "--out",
        out,
        *extra,
    ]


def infer_argv(fx: Fx, out: str, *extra: str, ckpt: str = "", root: str = "") -> list[str]:
    return [
        "infer",
        "--checkpoint",
        ckpt or fx.p("ours.ckpt"),
        "--dataset",
        "synthetic",
        "--root",
        root or fx.p("data"),
        "--out",
        out,
        *extra,
    ]


def predict_argv(
    fx: Fx, out: str, *extra: str, images: Iterable[str] = (), ckpt: str = ""
) -> list[str]:
    return [
        "predict",
        *(list(images) or [fx.p("img.png")]),
        "--checkpoint",
        ckpt or fx.p("ours.ckpt"),
        "--out",
        out,
        *extra,
    ]


def evaluate_argv(
    fx: Fx, out: str, *extra: str, pred: str = "", unc: str | None = None, gt: str = ""
) -> list[str]:
    """``unc=None``: the fixture's uncertainty.npz; ``unc=""``: no --uncertainty."""
    unc = fx.p("pred", "uncertainty.npz") if unc is None else unc
    return [
        "evaluate",
        "--gt",
        gt or fx.p("data"),
        "--pred",
        pred or fx.p("pred", "pred.json"),
        *(["--uncertainty", unc] if unc else []),
        "--bootstrap",
        "0",
        "--out",
        out,
        *extra,
    ]


def export_argv(fx: Fx, out: str, *extra: str, ckpt: str = "") -> list[str]:
    return ["export-onnx", ckpt or fx.p("ours.ckpt"), out, *extra]


def import_argv(fx: Fx, out: str, source: str = "") -> list[str]:
    return [
        "import-checkpoint",
        source or fx.p("hamer_style.ckpt"),
        "--preset",
        "tiny-cnn",
        "--out",
        out,
    ]


def mano_argv(fx: Fx, out: str, source: str = "") -> list[str]:
    return ["convert-mano", source or fx.p("mano.pkl"), out]


def demo_argv(out: str, *extra: str) -> list[str]:
    return ["demo", "--preset", "tiny", "--no-progress", "--out", out, *extra]


# --- clean baselines ----------------------------------------------------------------------


def clean_cases(fx: Fx) -> list[Case]:
    k = "clean"
    unc = release_uncertainty()
    boxes = json.dumps(
        {
            "img.png": {
                "hands": [[8, 8, 56, 56], {"box": [4, 4, 60, 60], "is_right": False}],
                "K": [[150, 0, 32], [0, 150, 32], [0, 0, 1]],
            }
        }
    )
    return [
        case("params", k, ["params"], expect="ok", outputs=()),
        case("synth", k, synth_argv("{C}/out"), expect="ok"),
        case(
            "infer --full-covariance",
            k,
            infer_argv(fx, "{C}/out", "--full-covariance"),
            expect="ok",
        ),
        case(
            "predict png+jpg with boxes and K",
            k,
            predict_argv(
                fx,
                "{C}/out",
                "--boxes",
                "{C}/boxes.json",
                "--full-covariance",
                images=[fx.p("img.png"), fx.p("photo.jpg")],
            ),
            setup=put("boxes.json", boxes),
            expect="ok",
        ),
        case("evaluate npz", k, evaluate_argv(fx, "{C}/out"), expect="ok"),
        case(
            "evaluate release JSON uncertainty",
            k,
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
            setup=put("unc.json", unc),
            expect="ok",
        ),
        case(
            "export-onnx",
            k,
            export_argv(fx, "{C}/out.onnx"),
            expect="ok",
            outputs=("out.onnx",),
            timeout=300,
        ),
        case(
            "import-checkpoint",
            k,
            import_argv(fx, "{C}/out.ckpt"),
            expect="ok",
            outputs=("out.ckpt",),
        ),
        case("convert-mano", k, mano_argv(fx, "{C}/out.npz"), expect="ok", outputs=("out.npz",)),
        case("train", k, train_argv(fx, "{C}/out"), expect="ok", timeout=240),
        case("pretrain", k, pretrain_argv("{C}/out"), expect="ok", timeout=240),
        case(
            "pretrain --export",
            k,
            ["pretrain", "--out", "{C}/run", "--export", "{C}/out.ckpt"],
            setup=copy("run", fx.p("pretrain_run")),
            expect="ok",
            outputs=("out.ckpt", "out.json"),
        ),
        case("demo --preset tiny", k, demo_argv("{C}/out"), expect="ok", timeout=600),
    ]


# --- output paths -------------------------------------------------------------------------


@dataclass(frozen=True)
class Writer:
    """A writing command: its argv for the output path X, whether X is a file or a folder, the
    suffix of a file output, a file it writes inside a folder output, its setup and limit."""

    argv: Callable[[str], list[str]]
    kind: str
    suffix: str = ""
    main_file: str = ""
    setup: Setup | None = None
    timeout: float = 180.0


def writers(fx: Fx) -> dict[str, Writer]:
    run = copy("run", fx.p("pretrain_run"))
    return {
        "synth": Writer(lambda x: synth_argv(x), "folder"),
        "train": Writer(
            lambda x: train_argv(fx, x), "folder", main_file="config.yaml", timeout=240
        ),
        "pretrain": Writer(
            lambda x: pretrain_argv(x), "folder", main_file="config.yaml", timeout=240
        ),
        "pretrain --export": Writer(
            lambda x: ["pretrain", "--out", "{C}/run", "--export", x], "file", ".ckpt", setup=run
        ),
        "infer": Writer(lambda x: infer_argv(fx, x), "folder", main_file="pred.json"),
        "predict": Writer(lambda x: predict_argv(fx, x), "folder", main_file="img.json"),
        "evaluate": Writer(lambda x: evaluate_argv(fx, x), "folder", main_file="metrics.json"),
        "export-onnx": Writer(lambda x: export_argv(fx, x), "file", ".onnx", timeout=300),
        "import-checkpoint": Writer(lambda x: import_argv(fx, x), "file", ".ckpt"),
        "convert-mano": Writer(lambda x: mano_argv(fx, x), "file", ".npz"),
        "demo": Writer(lambda x: demo_argv(x), "folder", main_file="summary.json", timeout=600),
    }


def with_manifest(path: str) -> tuple[str, ...]:
    """A file output and the ``.json`` next to it (``pretrain --export`` writes a manifest)."""
    return (path, os.path.splitext(path)[0] + ".json")


def output_cases(fx: Fx) -> list[Case]:
    return [c for name, w in writers(fx).items() for c in target_cases(name, w)]


def target_cases(cmd: str, w: Writer) -> list[Case]:
    s, file = w.suffix, w.kind == "file"
    tag = re.sub(r"[^a-z]+", "-", cmd)
    cases: list[Case] = []

    def add(target: str, x: str, expect: str, outputs: tuple[str, ...] = (), **options: Any):
        setup = chain(w.setup, options.pop("setup", None))
        cases.append(
            case(
                f"{cmd} -> {target}",
                "output-path",
                w.argv(x),
                setup=setup,
                expect=expect,
                outputs=outputs,
                timeout=w.timeout,
                **options,
            )
        )

    add("/dev/null", "/dev/null", "refuse")
    for system in ("/dev", "/proc", "/sys"):
        x = f"{system}/handuq-hostile-{tag}{s}"
        add(f"{system}/x", x, "refuse", absent=(x,))
    add("a FIFO", f"{{C}}/fifo{s}", "refuse", setup=fifo(f"fifo{s}"))
    if file:
        target = put(f"target{s}", "the user's file\n")
        add(
            "a symlink to a file",
            f"{{C}}/link{s}",
            "refuse",
            setup=chain(target, link(f"link{s}", f"{{C}}/target{s}")),
        )
        add(
            "a dangling symlink",
            f"{{C}}/dangling{s}",
            "refuse",
            setup=link(f"dangling{s}", f"{{C}}/nowhere{s}"),
        )
        add(
            "a folder where the file goes",
            f"{{C}}/out{s}",
            "refuse",
            setup=folder(f"out{s}", keep=True),
        )
    else:
        add(
            "a symlink to a folder",
            "{C}/link",
            "either",
            ("link", "target_dir"),
            setup=chain(folder("target_dir"), link("link", "{C}/target_dir")),
        )
        add(
            "a dangling symlink",
            "{C}/dangling",
            "either",
            ("dangling", "nowhere"),
            setup=link("dangling", "{C}/nowhere"),
        )
        if w.main_file:
            add(
                f"a folder where out/{w.main_file} goes",
                "{C}/out",
                "either",
                ("out",),
                setup=folder(f"out/{w.main_file}", keep=True),
                protected=(f"out/{w.main_file}",),
            )
        else:
            add("a non-empty folder", "{C}/out", "refuse", setup=folder("out", keep=True))
    add(
        "a file where a folder goes",
        f"{{C}}/a_file/out{s}",
        "refuse",
        setup=put("a_file", "a regular file\n"),
    )
    add(
        "in a read-only (0555) folder",
        f"{{C}}/ro/out{s}",
        "either",
        with_manifest(f"ro/out{s}"),
        setup=folder("ro", 0o555),
    )
    name = f"out ü ✋ ½ dir{s}"
    add("a unicode name with spaces", f"{{C}}/{name}", "ok", with_manifest(name))
    name = f"out\nnew line{s}"
    add("a newline in the name", f"{{C}}/{name}", "either", with_manifest(name))
    return cases


# --- non-finite output --------------------------------------------------------------------


def checkpoint_cases(fx: Fx) -> list[Case]:
    k = "non-finite"
    cases = []
    for ckpt in ("nan_weight.ckpt", "inf_weight.ckpt", "nan_head.ckpt"):
        path = fx.p(ckpt)
        cases += [
            case(f"predict {ckpt}", k, predict_argv(fx, "{C}/out", ckpt=path)),
            case(
                f"predict --full-covariance {ckpt}",
                k,
                predict_argv(fx, "{C}/out", "--full-covariance", ckpt=path),
            ),
            case(f"infer {ckpt}", k, infer_argv(fx, "{C}/out", ckpt=path)),
            case(
                f"infer --full-covariance {ckpt}",
                k,
                infer_argv(fx, "{C}/out", "--full-covariance", ckpt=path),
            ),
            case(
                f"export-onnx {ckpt}",
                k,
                export_argv(fx, "{C}/out.onnx", ckpt=path),
                outputs=("out.onnx",),
                timeout=300,
            ),
        ]
    return cases


K_OK = [[150, 0, 32], [0, 150, 32], [0, 0, 1]]
BOX = [8, 8, 56, 56]


def hands(hands_json: str, k_json: str = "") -> str:
    """A boxes.json for img.png: its hands, with a camera when ``k_json`` is given."""
    if k_json:
        return '{"img.png": {"hands": ' + hands_json + ', "K": ' + k_json + "}}"
    return '{"img.png": ' + hands_json + "}"


BOX_INPUTS: dict[str, tuple[str, str]] = {
    "K all zero": (hands(json.dumps([BOX]), json.dumps([[0, 0, 0]] * 3)), "refuse"),
    "K negative focal": (hands(json.dumps([BOX]), "[[-150,0,32],[0,-150,32],[0,0,1]]"), "refuse"),
    "K NaN": (hands(json.dumps([BOX]), "[[NaN,0,32],[0,150,32],[0,0,1]]"), "refuse"),
    "K 1e999": (hands(json.dumps([BOX]), "[[1e999,0,32],[0,150,32],[0,0,1]]"), "refuse"),
    "K focal 1e308": (hands(json.dumps([BOX]), "[[1e308,0,32],[0,1e308,32],[0,0,1]]"), "either"),
    "K last row zero": (hands(json.dumps([BOX]), "[[150,0,32],[0,150,32],[0,0,0]]"), "refuse"),
    "K 2x2": (hands(json.dumps([BOX]), "[[1,0],[0,1]]"), "refuse"),
    "K strings": (
        hands(json.dumps([BOX]), json.dumps([[str(v) for v in r] for r in K_OK])),
        "refuse",
    ),
    "K null": (hands(json.dumps([BOX]), "null"), "either"),
    "box 1e308": ('{"img.png": [[1e308, 1e308, 1e308, 1e308]]}', "refuse"),
    "box 0..1e308": ('{"img.png": [[0, 0, 1e308, 1e308]]}', "either"),
    "box -1e308..1e308": ('{"img.png": [[-1e308, -1e308, 1e308, 1e308]]}', "either"),
    "box NaN": ('{"img.png": [[NaN, 8, 56, 56]]}', "refuse"),
    "box Infinity": ('{"img.png": [[8, 8, Infinity, 56]]}', "refuse"),
    "box 1e999": ('{"img.png": [[8, 8, 1e999, 56]]}', "refuse"),
    "box -Infinity": ('{"img.png": [[-Infinity, 8, 56, 56]]}', "refuse"),
    "box negative size": ('{"img.png": [[56, 56, 8, 8]]}', "refuse"),
    "box zero size": ('{"img.png": [[8, 8, 8, 8]]}', "refuse"),
    "box 1e-300 wide": ('{"img.png": [[8, 8, 8.000000000000001, 56]]}', "either"),
    "box off the image": ('{"img.png": [[1000, 1000, 1100, 1100]]}', "refuse"),
    "box 10**400 (an int)": ('{"img.png": [[0, 0, 1' + "0" * 400 + ", 56]]}", "refuse"),
    "box 3 numbers": ('{"img.png": [[8, 8, 56]]}', "refuse"),
    "box 6 numbers": ('{"img.png": [[8, 8, 56, 56, 1, 1]]}', "refuse"),
    "box strings": ('{"img.png": [["8", "8", "56", "56"]]}', "refuse"),
    "box true": ('{"img.png": [[true, true, true, true]]}', "refuse"),
    "box null": ('{"img.png": [[null, 8, 56, 56]]}', "refuse"),
    "box nested": ('{"img.png": [[[8, 8], [56, 56]]]}', "refuse"),
    "box an object without box": ('{"img.png": [{"is_right": true}]}', "refuse"),
    "is_right a string": ('{"img.png": [{"box": [8, 8, 56, 56], "is_right": "no"}]}', "refuse"),
    "is_right 2": ('{"img.png": [{"box": [8, 8, 56, 56], "is_right": 2}]}', "refuse"),
    "fifth element 0.5": ('{"img.png": [[8, 8, 56, 56, 0.5]]}', "refuse"),
    "hands a number": ('{"img.png": 7}', "refuse"),
    "hands null": ('{"img.png": null}', "refuse"),
    "hands an empty list": ('{"img.png": []}', "either"),
}


def box_cases(fx: Fx) -> list[Case]:
    return [
        case(
            f"predict --boxes {name}",
            "non-finite",
            predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json"),
            setup=put("boxes.json", text),
            expect=expect,
        )
        for name, (text, expect) in BOX_INPUTS.items()
    ]


@functools.cache
def fixture_pred(root: str) -> str:
    return Path(root, "pred", "pred.json").read_text()


@functools.cache
def fixture_joint_cov(root: str) -> np.ndarray:
    with np.load(Path(root, "pred", "uncertainty.npz")) as archive:
        return archive["joint_cov"].copy()


@functools.cache
def fixture_sha(root: str) -> str:
    import hashlib

    return hashlib.sha256(Path(root, "pred", "pred.json").read_bytes()).hexdigest()


SENTINEL = 123456.789012


def mutated_pred(root: str, change: Callable[[list], Any], replace: str = "") -> bytes:
    """The fixture's pred.json changed by ``change`` (which may return a new object); with
    ``replace``, the :data:`SENTINEL` number in the text becomes that token."""
    data = json.loads(fixture_pred(root))
    result = change(data)
    text = json.dumps(data if result is None else result)
    if replace:
        text = text.replace(repr(SENTINEL), replace)
    return text.encode()


def set_first(value: Any) -> Callable[[list], None]:
    def change(data: list) -> None:
        data[0][0][0][0] = value

    return change


def pred_mutations() -> dict[str, tuple[Callable[[list], Any], str, str]]:
    """name -> (change, token for the sentinel, expected)."""

    def drop_joint(d: list) -> None:
        d[0][0] = d[0][0][:20]

    def four_numbers(d: list) -> None:
        d[0][0][5] = [*d[0][0][5], 0.0]

    def integers(d: list) -> None:
        d[0] = [[[round(v) for v in joint] for joint in sample] for sample in d[0]]

    def vertex(value: Any) -> Callable[[list], None]:
        def change(d: list) -> None:
            d[1][3][100][2] = value

        return change

    def deeper(d: list) -> None:
        d[0][0][0][0] = [d[0][0][0][0]]

    return {
        "coordinate 1e300": (set_first(1e300), "", "refuse"),
        "coordinate -1e300": (set_first(-1e300), "", "refuse"),
        "coordinate 1e30": (set_first(1e30), "", "refuse"),
        "coordinate NaN": (set_first(float("nan")), "", "refuse"),
        "coordinate Infinity": (set_first(float("inf")), "", "refuse"),
        "coordinate 1e999": (set_first(SENTINEL), "1e999", "refuse"),
        "coordinate 10**400 (an int)": (set_first(SENTINEL), "1" + "0" * 400, "refuse"),
        "coordinate true": (set_first(True), "", "refuse"),
        "coordinate false": (set_first(False), "", "refuse"),
        "coordinate a string": (set_first("0.1"), "", "refuse"),
        "coordinate null": (set_first(None), "", "refuse"),
        "coordinate an object": (set_first({"x": 0.1}), "", "refuse"),
        "coordinate one level deeper": (deeper, "", "refuse"),
        "vertex NaN": (vertex(float("nan")), "", "refuse"),
        "vertex null": (vertex(None), "", "refuse"),
        "vertex 1e300": (vertex(1e300), "", "refuse"),
        "20 joints in sample 0": (drop_joint, "", "refuse"),
        "4 numbers for one joint": (four_numbers, "", "refuse"),
        "15 samples": (lambda d: [d[0][:15], d[1][:15]], "", "refuse"),
        "17 samples": (lambda d: [d[0] + d[0][:1], d[1] + d[1][:1]], "", "refuse"),
        "15 vertex sets": (lambda d: [d[0], d[1][:15]], "", "refuse"),
        "only the joints": (lambda d: [d[0]], "", "refuse"),
        "three lists": (lambda d: [d[0], d[1], d[1]], "", "refuse"),
        "an empty list": (lambda d: [], "", "refuse"),
        "two empty lists": (lambda d: [[], []], "", "refuse"),
        "an object": (lambda d: {"xyz": d[0], "verts": d[1]}, "", "refuse"),
        "a number": (lambda d: 3, "", "refuse"),
        "integer coordinates": (integers, "", "either"),
    }


def evaluate_pred_cases(fx: Fx) -> list[Case]:
    cases = []
    for name, (change, token, expect) in pred_mutations().items():
        data = functools.partial(mutated_pred, fx.root, change, token)
        cases.append(
            case(
                f"evaluate --pred {name}",
                "non-finite",
                evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
                setup=put("pred.json", data),
                expect=expect,
            )
        )
    return cases


def release_uncertainty(value: Any = 1e-4, count: int = 16, per_sample: int = 21) -> str:
    rows = [[1e-4 * (1 + (i * 5 + j) % 7) for j in range(per_sample)] for i in range(count)]
    rows[0][3] = value
    return json.dumps([rows])


UNCERTAINTY_JSON: dict[str, tuple[str, str]] = {
    "NaN": (release_uncertainty(float("nan")), "refuse"),
    "Infinity": (release_uncertainty(float("inf")), "refuse"),
    "zero": (release_uncertainty(0.0), "refuse"),
    "negative": (release_uncertainty(-1e-4), "refuse"),
    "1e300": (release_uncertainty(1e300), "either"),
    "1e-300": (release_uncertainty(1e-300), "either"),
    "a string": (release_uncertainty("0.1"), "refuse"),
    "true": (release_uncertainty(True), "refuse"),
    "null": (release_uncertainty(None), "refuse"),
    "all zero": (json.dumps([[[0.0] * 21 for _ in range(16)]]), "refuse"),
    "20 numbers per sample": (release_uncertainty(per_sample=20), "refuse"),
    "15 samples": (release_uncertainty(count=15), "refuse"),
    "not wrapped in a list": (json.dumps(json.loads(release_uncertainty())[0]), "refuse"),
}


def uncertainty_json_cases(fx: Fx) -> list[Case]:
    return [
        case(
            f"evaluate --uncertainty JSON {name}",
            "non-finite",
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
            setup=put("unc.json", text),
            expect=expect,
        )
        for name, (text, expect) in UNCERTAINTY_JSON.items()
    ]


def npz_variants(root: str) -> dict[str, tuple[Callable[[], bytes], str]]:
    """name -> (the .npz bytes, expected); ``pred_sha256`` pairs them with the fixture's pred."""
    sha = functools.partial(fixture_sha, root)
    cov = functools.partial(fixture_joint_cov, root)
    eye3 = np.broadcast_to(np.eye(3), (16, 21, 3, 3))
    eye63 = np.broadcast_to(np.eye(63), (16, 63, 63))

    def with_cov(make: Callable[[], np.ndarray], key: str = "joint_cov") -> Callable[[], bytes]:
        return lambda: npz_bytes(**{key: make(), "pred_sha256": np.array(sha())})

    def one(value: float) -> Callable[[], np.ndarray]:
        def make() -> np.ndarray:
            c = cov().copy()
            c[2, 4, 1, 1] = value
            return c

        return make

    def asymmetric() -> np.ndarray:
        c = cov().copy()
        c[0, 0, 0, 1] += 1e-3
        return c

    def truncated() -> bytes:
        data = Path(root, "pred", "uncertainty.npz").read_bytes()
        return data[: len(data) // 2]

    def tril_negative() -> np.ndarray:
        t = np.array(eye63) * 1e-2
        t[1, 5, 5] = -1e-2
        return t

    return {
        "joint_cov all zero": (with_cov(lambda: np.zeros((16, 21, 3, 3))), "refuse"),
        "joint_cov one NaN": (with_cov(one(float("nan"))), "refuse"),
        "joint_cov one inf": (with_cov(one(float("inf"))), "refuse"),
        "joint_cov one negative variance": (with_cov(one(-1e-4)), "refuse"),
        "joint_cov -I": (with_cov(lambda: -np.array(eye3)), "refuse"),
        "joint_cov not symmetric": (with_cov(asymmetric), "refuse"),
        "joint_cov 1e300 I": (with_cov(lambda: 1e300 * eye3), "either"),
        "joint_cov 1e-300 I": (with_cov(lambda: 1e-300 * eye3), "either"),
        "joint_cov shape (16, 21, 3)": (with_cov(lambda: np.ones((16, 21, 3))), "refuse"),
        "joint_cov 15 samples": (with_cov(lambda: cov()[:15]), "refuse"),
        "joint_cov bool": (with_cov(lambda: np.ones((16, 21, 3, 3), bool)), "refuse"),
        "joint_cov complex": (with_cov(lambda: cov().astype(complex)), "refuse"),
        "joint_cov strings": (with_cov(lambda: cov().astype(str)), "refuse"),
        "cov (16, 63, 63) zero": (with_cov(lambda: np.zeros((16, 63, 63)), "cov"), "refuse"),
        "cov_tril negative diagonal": (with_cov(tril_negative, "cov_tril"), "refuse"),
        "precision_tril zero": (
            with_cov(lambda: np.zeros((16, 63, 63)), "precision_tril"),
            "refuse",
        ),
        "precision_tril 1e-200 I (cov 1e400)": (
            with_cov(lambda: 1e-200 * eye63, "precision_tril"),
            "either",
        ),
        "no pred_sha256": (lambda: npz_bytes(joint_cov=cov()), "refuse"),
        "pred_sha256 of another file": (
            lambda: npz_bytes(joint_cov=cov(), pred_sha256=np.array("0" * 64)),
            "refuse",
        ),
        "pred_sha256 a number array": (
            lambda: npz_bytes(joint_cov=cov(), pred_sha256=np.arange(3.0)),
            "refuse",
        ),
        "no arrays at all": (lambda: npz_bytes(), "refuse"),
        "truncated (half the bytes)": (truncated, "refuse"),
        "a text file named .npz": (lambda: b"not an archive\n", "refuse"),
    }


def uncertainty_npz_cases(fx: Fx) -> list[Case]:
    cases = [
        case(
            f"evaluate --uncertainty npz {name}",
            "non-finite",
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
            setup=put("unc.npz", make),
            expect=expect,
        )
        for name, (make, expect) in npz_variants(fx.root).items()
    ]
    for name, npz in (
        ("a zip bomb (1.6 GB of zeros)", "bomb.npz"),
        ("a header claiming 10**9 samples", "claim.npz"),
    ):
        cases.append(
            case(
                f"evaluate --uncertainty npz {name}",
                "non-finite",
                evaluate_argv(fx, "{C}/out", unc=fx.p(npz)),
                timeout=240,
            )
        )
    return cases


# --- bounded readers ----------------------------------------------------------------------


def huge_json(root: str) -> bytes:
    """25 MB: a long string under an unknown key, then a valid entry."""
    return b'{"junk": "' + b"x" * (25 * 2**20) + b'", "img.png": [[8, 8, 56, 56]]}'


def padded_pred(root: str) -> bytes:
    """The fixture's pred.json, valid, after 25 MB of spaces."""
    return b" " * (25 * 2**20) + fixture_pred(root).encode()


def input_file_variants(valid: str) -> dict[str, tuple[Setup, str]]:
    """Careless input files at ``{C}/NAME`` (the name of ``valid``): name -> (setup, expected)."""
    name = valid
    return {
        "/dev/zero": (link(name, "/dev/zero"), "refuse"),
        "a folder": (folder(name), "refuse"),
        "an empty file": (put(name, b""), "refuse"),
        "a FIFO": (fifo(name), "refuse"),
        "not UTF-8": (put(name, b'{"r\xe9sum\xe9": [1, 2]}'), "refuse"),
        "nested 10,000 deep (lists)": (put(name, DEEP_LIST), "refuse"),
        "nested 10,000 deep (objects)": (put(name, DEEP_OBJECT), "refuse"),
        "10,000 unbalanced '['": (put(name, "[" * DEEP), "refuse"),
        "a 5000-digit integer": (put(name, "[" + "1" * 5000 + "]"), "refuse"),
        "a key twice": (put(name, '{"a": 1, "a": 2}'), "refuse"),
        "truncated JSON": (put(name, '{"img.png": [[8, 8, 5'), "refuse"),
    }


def boxes_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    argv = predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json")
    cases = [
        case(f"predict --boxes {name}", k, argv, setup=setup, expect=expect)
        for name, (setup, expect) in input_file_variants("boxes.json").items()
    ]
    extra = {
        "nested 10,000 deep under the image": (
            put("boxes.json", '{"img.png": ' + DEEP_LIST + "}"),
            "refuse",
        ),
        "img.png twice": (
            put("boxes.json", '{"img.png": [[8, 8, 56, 56]], "img.png": []}'),
            "refuse",
        ),
        "hands twice": (
            put("boxes.json", '{"img.png": {"hands": [[8, 8, 56, 56]], "hands": []}}'),
            "refuse",
        ),
        "25 MB": (put("boxes.json", functools.partial(huge_json, fx.root)), "refuse"),
        "UTF-16": (put("boxes.json", '{"img.png": [[8, 8, 56, 56]]}'.encode("utf-16")), "either"),
        "UTF-8 BOM": (put("boxes.json", b'\xef\xbb\xbf{"img.png": [[8, 8, 56, 56]]}'), "either"),
        "a top-level list": (put("boxes.json", "[[8, 8, 56, 56]]"), "refuse"),
        "NaN at the top": (put("boxes.json", "NaN"), "refuse"),
        "YAML": (put("boxes.json", "img.png: [[8, 8, 56, 56]]\n"), "refuse"),
    }
    cases += [
        case(f"predict --boxes {name}", k, argv, setup=setup, expect=expect)
        for name, (setup, expect) in extra.items()
    ]
    return cases


def evaluate_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    cases = [
        case(
            f"evaluate --pred {name}",
            k,
            evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
            setup=setup,
            expect=expect,
        )
        for name, (setup, expect) in input_file_variants("pred.json").items()
    ]
    pred = functools.partial(fixture_pred, fx.root)
    more = {
        "25 MB of spaces, then valid": (
            put("pred.json", functools.partial(padded_pred, fx.root)),
            "either",
        ),
        "UTF-16": (put("pred.json", lambda: pred().encode("utf-16")), "either"),
        "truncated (half the bytes)": (
            put("pred.json", lambda: pred()[: len(pred()) // 2]),
            "refuse",
        ),
    }
    cases += [
        case(
            f"evaluate --pred {name}",
            k,
            evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
            setup=setup,
            expect=expect,
        )
        for name, (setup, expect) in more.items()
    ]
    data = fx.p("data")
    gt_files = {
        "evaluation_xyz.json nested 10,000 deep": (
            root_with("gt", data, "evaluation_xyz.json", put("gt/evaluation_xyz.json", DEEP_LIST))
        ),
        "evaluation_xyz.json -> /dev/zero": (
            root_with(
                "gt", data, "evaluation_xyz.json", link("gt/evaluation_xyz.json", "/dev/zero")
            )
        ),
        "evaluation_xyz.json a FIFO": (
            root_with("gt", data, "evaluation_xyz.json", fifo("gt/evaluation_xyz.json"))
        ),
        "evaluation_verts.json missing": (
            root_with("gt", data, "evaluation_verts.json", lambda cdir: None)
        ),
        "evaluation_xyz.json a key twice": (
            root_with(
                "gt",
                data,
                "evaluation_xyz.json",
                put("gt/evaluation_xyz.json", '[{"a": 1, "a": 2}]'),
            )
        ),
    }
    cases += [
        case(f"evaluate --gt {name}", k, evaluate_argv(fx, "{C}/out", gt="{C}/gt"), setup=setup)
        for name, setup in gt_files.items()
    ]
    cases += [
        case("evaluate --gt /dev/zero", k, evaluate_argv(fx, "{C}/out", gt="/dev/zero")),
        case(
            "evaluate --gt a file",
            k,
            evaluate_argv(fx, "{C}/out", gt="{C}/gt"),
            setup=put("gt", "a file\n"),
        ),
    ]
    for name, setup in (
        ("nested 10,000 deep", put("unc.json", DEEP_LIST)),
        ("/dev/zero", link("unc.json", "/dev/zero")),
        ("a FIFO", fifo("unc.json")),
    ):
        cases.append(
            case(
                f"evaluate --uncertainty JSON {name}",
                k,
                evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
                setup=setup,
            )
        )
    maps = {
        "map.npy -> /dev/zero": ("map.npy", link("map.npy", "/dev/zero")),
        "map.npy a folder": ("map.npy", folder("map.npy")),
        "map.csv empty": ("map.csv", put("map.csv", b"")),
        "map.csv with nan": ("map.csv", put("map.csv", ",".join(["nan"] + ["0"] * 62) + "\n")),
        "map.txt garbage": ("map.txt", put("map.txt", b"\x00\xff garbage \x01\n")),
        "map.csv of 1e308": ("map.csv", put("map.csv", "\n".join([",".join(["1e308"] * 63)] * 3))),
    }
    cases += [
        case(
            f"evaluate --map {name}",
            k,
            evaluate_argv(fx, "{C}/out", "--map", f"m={{C}}/{rel}"),
            setup=setup,
            expect="either" if "1e308" in name else "refuse",
        )
        for name, (rel, setup) in maps.items()
    ]
    return cases


def quoted_payload() -> str:
    return "'" + PAYLOAD_SHELL + "'"


def billion_laughs(levels: int = 9, width: int = 9) -> str:
    names = [chr(ord("a") + i) for i in range(levels)]
    lines = [f"{names[0]}: &{names[0]} [" + ", ".join(['"lol"'] * width) + "]"]
    for previous, name in zip(names, names[1:], strict=False):
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{previous}"] * width) + "]")
    lines.append(f"optim: {{betas: *{names[-1]}}}")
    return "\n".join(lines) + "\n"


def flow_laughs(levels: int = 9, width: int = 9) -> str:
    names = [chr(ord("a") + i) for i in range(levels)]
    items = [f"&{names[0]} [" + ", ".join(["1"] * width) + "]"]
    for previous, name in zip(names, names[1:], strict=False):
        items.append(f"&{name} [" + ", ".join([f"*{previous}"] * width) + "]")
    return "[" + ", ".join(items) + "]"


def yaml_variants() -> dict[str, tuple[bytes | str | Callable[[], str], str]]:
    """Config files: name -> (content, expected)."""
    deep_block = "".join("  " * i + "a:\n" for i in range(1000)) + "  " * 1000 + "b: 1\n"
    garbage = bytes(random.Random(0).randrange(256) for _ in range(4096))
    return {
        "nested 10,000 deep (flow)": ("optim: " + DEEP_LIST + "\n", "refuse"),
        "nested 1,000 deep (block)": (deep_block, "refuse"),
        "a key twice": ("optim:\n  lr: 1e-5\noptim:\n  lr: 1\n", "refuse"),
        "a key twice (flow)": ("optim: {lr: 1e-5, lr: 1}\n", "refuse"),
        "!!python/object/apply:os.system": (
            f"model: !!python/object/apply:os.system [{quoted_payload()}]\n",
            "refuse",
        ),
        "!!python/object/new:os.system": (
            f"model: !!python/object/new:os.system [{quoted_payload()}]\n",
            "refuse",
        ),
        "!!python/name:os.system": ("model: !!python/name:os.system\n", "refuse"),
        "!!binary": ("model: {head: !!binary aGVsbG8=}\n", "refuse"),
        "a syntax error": ("optim:\n  lr: [1e-5\n", "refuse"),
        "tab indentation": ("optim:\n\tlr: 1e-5\n", "refuse"),
        "not UTF-8": (b"name: r\xe9sum\xe9\n", "refuse"),
        "25 MB": (lambda: "junk: [" + "1, " * (25 * 2**20 // 3) + "1]\n", "refuse"),
        "a billion laughs": (billion_laughs(), "refuse"),
        "a top-level list": ("- 1\n- 2\n", "refuse"),
        "a top-level number": ("42\n", "refuse"),
        "random bytes": (garbage, "refuse"),
        "optim a string": ("optim: fast\n", "refuse"),
        "an unknown key": ("banana: 1\n", "refuse"),
        "two documents": ("optim:\n  lr: 1e-3\n---\noptim:\n  lr: 1\n", "refuse"),
        "lr .nan": ("optim: {lr: .nan}\n", "refuse"),
        "val_every_steps 10**30": (f"trainer: {{val_every_steps: {BIG}}}\n", "refuse"),
    }


def config_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    cases = []
    for name, (content, expect) in yaml_variants().items():
        cases.append(
            case(
                f"train --config {name}",
                k,
                train_argv(fx, "{C}/out", "--config", "{C}/run.yaml"),
                setup=put("run.yaml", content),
                expect=expect,
            )
        )
    for name, setup in (
        ("/dev/zero", link("run.yaml", "/dev/zero")),
        ("a folder", folder("run.yaml")),
        ("an empty file", put("run.yaml", b"")),
        ("a FIFO", fifo("run.yaml")),
    ):
        cases.append(
            case(
                f"train --config {name}",
                k,
                train_argv(fx, "{C}/out", "--config", "{C}/run.yaml"),
                setup=setup,
                expect="either" if name == "an empty file" else "refuse",
                timeout=240,
            )
        )
    for name in (
        "nested 10,000 deep (flow)",
        "!!python/object/apply:os.system",
        "a billion laughs",
    ):
        content, expect = yaml_variants()[name]
        cases.append(
            case(
                f"pretrain --config {name}",
                k,
                pretrain_argv("{C}/out", "--config", "{C}/run.yaml"),
                setup=put("run.yaml", content),
                expect=expect,
            )
        )
    cases.append(
        case(
            "pretrain --config /dev/zero",
            k,
            pretrain_argv("{C}/out", "--config", "{C}/run.yaml"),
            setup=link("run.yaml", "/dev/zero"),
        )
    )
    overrides = {
        "nested 10,000 deep": "optim.betas=" + DEEP_LIST,
        "a key twice (flow)": "optim={lr: 0.1, lr: 0.2}",
        "!!python/object/apply:os.system": "model.head=!!python/object/apply:os.system "
        f"[{quoted_payload()}]",
        "a billion laughs": "optim.betas=" + flow_laughs(),
        "a syntax error": "optim.betas=[1,",
        "no '='": "optim.lr",
        "an unknown key": "nope.x=1",
        "an empty key": "=1",
        "a 5000-digit lr": "optim.lr=" + "1" * 5000,
        "a 100 kB head name": "model.head=" + "x" * 100_000,
        "!!binary": "model.head=!!binary aGVsbG8=",
        "val_every_steps .nan": "trainer.val_every_steps=.nan",
        "a list index 10**30": f"data.train.{BIG}.root=x",
    }
    for name, override in overrides.items():
        cases.append(case(f"train --set {name}", k, train_argv(fx, "{C}/out", "--set", override)))
    cases.append(
        case(
            "pretrain --set nested 10,000 deep",
            k,
            pretrain_argv("{C}/out", "--set", "optim.betas=" + DEEP_LIST),
        )
    )
    return cases


def pickle_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    mano_bytes = functools.partial(Path(fx.p("mano.pkl")).read_bytes)
    ckpt_bytes = functools.partial(Path(fx.p("ours.ckpt")).read_bytes)
    npz = functools.partial(Path(fx.p("mano.npz")).read_bytes)

    def careless(name: str, source: Callable[[], bytes]) -> dict[str, Setup]:
        return {
            "/dev/zero": link(name, "/dev/zero"),
            "a folder": folder(name),
            "an empty file": put(name, b""),
            "a FIFO": fifo(name),
            "a text file": put(name, "not a pickle\n"),
            "truncated (half the bytes)": put(name, lambda: source()[: len(source()) // 2]),
        }

    cases = []
    for name, setup in careless("in.pkl", mano_bytes).items():
        cases.append(
            case(
                f"convert-mano {name}",
                k,
                mano_argv(fx, "{C}/out.npz", "{C}/in.pkl"),
                setup=setup,
                outputs=("out.npz",),
            )
        )
    cases.append(
        case(
            "convert-mano truncated .npz",
            k,
            mano_argv(fx, "{C}/out.npz", "{C}/in.npz"),
            setup=put("in.npz", lambda: npz()[: len(npz()) // 2]),
            outputs=("out.npz",),
        )
    )
    for name, setup in careless("mano.pkl", mano_bytes).items():
        if name != "a FIFO":
            cases.append(
                case(
                    f"synth --mano {name}",
                    k,
                    synth_argv("{C}/out", "--mano", "{C}/mano.pkl"),
                    setup=setup,
                )
            )
    cases.append(
        case(
            "demo --mano /dev/zero",
            k,
            demo_argv("{C}/out", "--mano", "{C}/mano.pkl"),
            setup=link("mano.pkl", "/dev/zero"),
            timeout=600,
        )
    )
    readers = {
        "import-checkpoint": lambda p: import_argv(fx, "{C}/out.ckpt", p),
        "infer --checkpoint": lambda p: infer_argv(fx, "{C}/out", ckpt=p),
        "predict --checkpoint": lambda p: predict_argv(fx, "{C}/out", ckpt=p),
        "export-onnx": lambda p: export_argv(fx, "{C}/out.onnx", ckpt=p),
        "train --set model.init_checkpoint": lambda p: train_argv(
            fx, "{C}/out", "--set", f"model.init_checkpoint={p}"
        ),
    }
    for command, argv in readers.items():
        for name, setup in careless("in.ckpt", ckpt_bytes).items():
            cases.append(
                case(
                    f"{command} {name}",
                    k,
                    argv("{C}/in.ckpt"),
                    setup=setup,
                    outputs=("out", "out.ckpt", "out.onnx"),
                )
            )
    roots = {
        "/dev/zero": ("/dev/zero", None),
        "a file": ("{C}/root", put("root", "a file\n")),
        "an empty folder": ("{C}/root", folder("root")),
        "evaluation_xyz.json nested 10,000 deep": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_xyz.json",
                put("root/evaluation_xyz.json", DEEP_LIST),
            ),
        ),
        "evaluation_xyz.json -> /dev/zero": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_xyz.json",
                link("root/evaluation_xyz.json", "/dev/zero"),
            ),
        ),
        "evaluation_K.json a key twice": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_K.json",
                put("root/evaluation_K.json", '[{"a": 1, "a": 2}]'),
            ),
        ),
    }
    for name, (root, setup) in roots.items():
        cases.append(
            case(f"infer --root {name}", k, infer_argv(fx, "{C}/out", root=root), setup=setup)
        )
    return cases


# --- limits -------------------------------------------------------------------------------


def image_cases(fx: Fx) -> list[Case]:
    k = "limits"
    img = fx.p
    images = {
        "a 9000x9000 PNG (tiny file)": ([img("big9000.png")], (), "refuse", None),
        "a 9000x9000 PNG with --max-pixels 10**8": (
            [img("big9000.png")],
            ("--max-pixels", "100000000"),
            "either",
            None,
        ),
        "a 4000x1 PNG": ([img("wide4000x1.png")], (), "either", None),
        "a 1x4000 PNG": ([img("tall1x4000.png")], (), "either", None),
        "a 1x1 PNG": ([img("one_px.png")], (), "either", None),
        "a zero-byte .png": (["{C}/empty.png"], (), "refuse", put("empty.png", b"")),
        "a truncated PNG": (
            ["{C}/cut.png"],
            (),
            "refuse",
            put("cut.png", lambda: Path(img("img.png")).read_bytes()[:200]),
        ),
        "a text file named .png": (["{C}/text.png"], (), "refuse", put("text.png", "hello\n")),
        "a JPEG header claiming 65500x65500": ([img("claim.jpg")], (), "refuse", None),
        "an image symlink loop": (
            ["{C}/a.png"],
            (),
            "refuse",
            chain(link("a.png", "{C}/b.png"), link("b.png", "{C}/a.png")),
        ),
        "a FIFO named .png": (["{C}/pipe.png"], (), "refuse", fifo("pipe.png")),
        "/dev/zero": (["/dev/zero"], (), "refuse", None),
        "a folder without images": (["{C}/empty_dir"], (), "either", folder("empty_dir")),
        "a folder named .png": (["{C}/dir.png"], (), "either", folder("dir.png")),
        "the same image twice": ([img("img.png"), img("img.png")], (), "either", None),
        "a 16-bit PNG": ([img("sixteen_bit.png")], (), "ok", None),
        "a CMYK JPEG": ([img("cmyk.jpg")], (), "ok", None),
        "an RGBA PNG": ([img("rgba.png")], (), "ok", None),
        "a palette GIF": ([img("palette.gif")], (), "ok", None),
        "a grayscale PNG": ([img("gray.png")], (), "ok", None),
        "a 1-bit PNG": ([img("one_bit.png")], (), "either", None),
        "an animated GIF": ([img("animated.gif")], (), "either", None),
        "a float32 TIFF": ([img("float.tiff")], (), "either", None),
    }
    cases = [
        case(
            f"predict {name}",
            k,
            predict_argv(fx, "{C}/out", *extra, images=paths),
            setup=setup,
            expect=expect,
            timeout=240,
        )
        for name, (paths, extra, expect, setup) in images.items()
    ]
    many = json.dumps({"img.png": [[8 + i % 10, 8, 56, 56] for i in range(2000)]})
    cases += [
        case(
            "predict 2,000 boxes on one image",
            k,
            predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json"),
            setup=put("boxes.json", many),
        ),
        case(
            "predict 2,000 boxes with --max-hands 2000 --no-overlay",
            k,
            predict_argv(
                fx, "{C}/out", "--boxes", "{C}/boxes.json", "--max-hands", "2000", "--no-overlay"
            ),
            setup=put("boxes.json", many),
            expect="either",
            timeout=400,
        ),
    ]
    options = {
        "--max-pixels 0": ("refuse",),
        "--max-pixels -1": ("refuse",),
        f"--max-pixels {BIG}": ("either",),
        "--rescale-factor 0": ("refuse",),
        "--rescale-factor -1": ("refuse",),
        "--rescale-factor nan": ("refuse",),
        "--rescale-factor inf": ("refuse",),
        "--rescale-factor 1e308": ("either",),
        "--confidence 0": ("refuse",),
        "--confidence 1": ("refuse",),
        "--confidence nan": ("refuse",),
        "--confidence 2": ("refuse",),
        "--confidence -1": ("refuse",),
        "--max-hands 0": ("refuse",),
        "--max-hands -1": ("refuse",),
        f"--max-hands {BIG}": ("either",),
        "--device cuda:99999999999999999999": ("refuse",),
    }
    cases += [
        case(f"predict {flags}", k, predict_argv(fx, "{C}/out", *flags.split()), expect=expect)
        for flags, (expect,) in options.items()
    ]
    return cases


def synth_limit_cases() -> list[Case]:
    flags = {
        "--n 1000000000": "refuse",
        "--n-eval 1000000000000": "refuse",
        f"--n {BIG}": "refuse",
        "--workers 1000": "either",
        "--workers -1": "refuse",
        "--size 100000": "either",
        f"--size {2**31}": "refuse",
        f"--size {HUGE_SEED}": "refuse",
        "--seed -1": "refuse",
        f"--seed {HUGE_SEED}": "either",
        f"--seed {2**32}": "either",
        "--pose-scale 1e308": "either",
        "--occluder-scale -1": "refuse",
        "--occluder-scale 1e308": "either",
        "--clean-fraction nan": "refuse",
        "--in-plane-deg inf": "refuse",
        "--tilt-std-deg -5": "refuse",
        "--back-view-rate -0.1": "refuse",
    }
    return [
        case(f"synth {f}", "limits", synth_argv("{C}/out", *f.split()), expect=e, timeout=120)
        for f, e in flags.items()
    ]


def training_limit_cases(fx: Fx) -> list[Case]:
    k = "limits"
    overrides = {
        "data.batch_size=100000000000000000000": "refuse",
        "data.batch_size=0": "refuse",
        "data.batch_size=-1": "refuse",
        "data.batch_size=1.5": "refuse",
        "data.batch_size=true": "refuse",
        f"trainer.max_steps={BIG}": "refuse",
        "trainer.seed=-1": "either",
        f"trainer.seed={HUGE_SEED}": "either",
        "optim.lr=1e308": "refuse",
        "optim.lr=1e-320": "either",
        "data.num_workers=-1": "refuse",
        "loss.num_samples=1000000000": "either",
        "data.train.0.subset=-1": "refuse",
        "trainer.checkpoint_every_steps=0": "refuse",
        "trainer.log_every_steps=-1": "refuse",
    }
    cases = [
        case(
            f"train --set {o}",
            k,
            train_argv(fx, "{C}/out", "--set", o, max_steps="" if "max_steps" in o else "1"),
            expect=e,
            timeout=240,
        )
        for o, e in overrides.items()
    ]
    flags = {
        "--max-steps -1": "refuse",
        "--max-steps 0": "either",
        f"--max-steps {BIG}": "refuse",
        "--devices 1000": "refuse",
        "--num-nodes 0": "refuse",
        "--precision bogus": "refuse",
        "--accelerator gpu": "refuse",
        "--strategy bogus": "refuse",
    }
    cases += [
        case(f"train {f}", k, train_argv(fx, "{C}/out", *f.split()), expect=e, timeout=240)
        for f, e in flags.items()
    ]
    pretrain = {
        "--max-steps -1": "refuse",
        "--threads 0": "refuse",
        "--threads 100000": "either",
        "--set data.batch_size=100000000000000000000": "refuse",
        f"--set trainer.seed={HUGE_SEED}": "either",
    }
    cases += [
        case(f"pretrain {f}", k, pretrain_argv("{C}/out", *f.split()), expect=e, timeout=240)
        for f, e in pretrain.items()
    ]
    return cases


def other_limit_cases(fx: Fx) -> list[Case]:
    k = "limits"
    cases = [
        case(f"infer --batch-size {b}", k, infer_argv(fx, "{C}/out", "--batch-size", b), expect=e)
        for b, e in (("100000000000000000000", "either"), ("100000", "either"), ("-1", "refuse"))
    ]
    cases += [
        case(f"demo --seed {s}", k, demo_argv("{C}/out", "--seed", s), timeout=600)
        for s in ("-1", HUGE_SEED, str(2**32))
    ]
    flags = {
        f"--bootstrap {BIG}": "refuse",
        "--bootstrap 1000000000000": "refuse",
        "--bootstrap -1": "refuse",
        "--recalibrate-fraction 2": "refuse",
        "--recalibrate-fraction nan": "refuse",
        "--recalibrate-fraction -0.5": "refuse",
        "--recalibrate-fraction 1": "refuse",
        "--map-group 0": "refuse",
        "--map-group -1": "refuse",
        "--seed -1": "refuse",
        f"--seed {HUGE_SEED}": "either",
    }
    cases += [
        case(f"evaluate {f}", k, evaluate_argv(fx, "{C}/out", *f.split()), expect=e)
        for f, e in flags.items()
    ]
    onnx = {f"--opset {HUGE_SEED}": "refuse", "--rtol inf": "either", "--atol 1e308": "either"}
    cases += [
        case(
            f"export-onnx {f}",
            k,
            export_argv(fx, "{C}/out.onnx", *f.split()),
            expect=e,
            outputs=("out.onnx",),
            timeout=300,
        )
        for f, e in onnx.items()
    ]
    return cases


# --- malicious pickles --------------------------------------------------------------------


def malicious_cases(fx: Fx) -> list[Case]:
    k = "malicious-pickle"
    cases = []
    run = copy("run", fx.p("pretrain_run"))
    for fmt in ("legacy", "plain", "zip"):
        evil = fx.p(f"evil_{fmt}.ckpt")
        last = "out/checkpoints/last.ckpt"
        commands = {
            "import-checkpoint": (import_argv(fx, "{C}/out.ckpt", evil), None, ("out.ckpt",)),
            "infer --checkpoint": (infer_argv(fx, "{C}/out", ckpt=evil), None, ("out",)),
            "predict --checkpoint": (predict_argv(fx, "{C}/out", ckpt=evil), None, ("out",)),
            "export-onnx": (export_argv(fx, "{C}/out.onnx", ckpt=evil), None, ("out.onnx",)),
            "train --set model.init_checkpoint": (
                train_argv(fx, "{C}/out", "--set", f"model.init_checkpoint={evil}"),
                None,
                ("out",),
            ),
            "train --resume (last.ckpt)": (
                train_argv(fx, "{C}/out", "--resume"),
                copy(last, evil),
                ("out",),
            ),
            "pretrain --resume (last.ckpt)": (
                pretrain_argv("{C}/out", "--resume"),
                copy(last, evil),
                ("out",),
            ),
            "pretrain --set model.init_checkpoint": (
                pretrain_argv("{C}/out", "--set", f"model.init_checkpoint={evil}"),
                None,
                ("out",),
            ),
            "pretrain --export --checkpoint (in the run)": (
                [
                    "pretrain",
                    "--out",
                    "{C}/run",
                    "--export",
                    "{C}/out.ckpt",
                    "--checkpoint",
                    "{C}/run/checkpoints/evil.ckpt",
                ],
                chain(run, copy("run/checkpoints/evil.ckpt", evil)),
                with_manifest("out.ckpt"),
            ),
            "pretrain --export --checkpoint (elsewhere)": (
                ["pretrain", "--out", "{C}/run", "--export", "{C}/out.ckpt", "--checkpoint", evil],
                run,
                with_manifest("out.ckpt"),
            ),
        }
        for command, (argv, setup, outputs) in commands.items():
            protected = (last,) if "resume" in command else ()
            cases.append(
                case(
                    f"{command} {fmt} pickle",
                    k,
                    argv,
                    setup=setup,
                    outputs=outputs,
                    protected=protected,
                    timeout=180,
                )
            )
    evil_mano = fx.p("evil_mano.pkl")
    eval_pickle = (
        b'cbuiltins\neval\n(S\'__import__("os").system("'
        + PAYLOAD_SHELL.replace('"', '\\"').encode()
        + b"\")'\ntR."
    )
    obj_npz = functools.partial(
        lambda root: npz_bytes(
            joint_cov=payload_object_array(), pred_sha256=np.array(fixture_sha(root))
        ),
        fx.root,
    )
    cases += [
        case(
            "convert-mano evil MANO pickle",
            k,
            mano_argv(fx, "{C}/out.npz", evil_mano),
            outputs=("out.npz",),
        ),
        case(
            "convert-mano builtins.eval pickle",
            k,
            mano_argv(fx, "{C}/out.npz", "{C}/eval.pkl"),
            setup=put("eval.pkl", eval_pickle),
            outputs=("out.npz",),
        ),
        case("synth --mano evil MANO pickle", k, synth_argv("{C}/out", "--mano", evil_mano)),
        case(
            "demo --mano evil MANO pickle",
            k,
            demo_argv("{C}/out", "--mano", evil_mano),
            timeout=600,
        ),
        case(
            "evaluate --uncertainty npz object array",
            k,
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
            setup=put("unc.npz", obj_npz),
        ),
        case(
            "evaluate --map object-array .npy",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npy"),
            setup=put("map.npy", lambda: npy_bytes(payload_object_array(), True)),
        ),
    ]
    return cases


# --- signals ------------------------------------------------------------------------------


def signal_cases(fx: Fx) -> list[Case]:
    k = "signals"
    synth = [
        "synth",
        "--out",
        "{C}/out",
        "--n",
        "2000",
        "--n-eval",
        "0",
        "--size",
        "64",
        "--workers",
        "2",
        "--quiet",
    ]
    evaluate = evaluate_argv(fx, "{C}/out")
    evaluate[evaluate.index("--bootstrap") + 1] = "1000"
    pretrain = ["pretrain", *sets([*PRETRAIN_SETS, "trainer.max_steps=200"]), "--out", "{C}/out"]
    train = [
        "train",
        "--preset",
        "tiny",
        *sets(train_sets(fx, "trainer.max_steps=200")),
        "--out",
        "{C}/out",
    ]
    last = "out/checkpoints/last.ckpt"
    runs = {
        "synth mid-render": (synth, ".out.partial-*/training/rgb/*.jpg", False),
        "evaluate while writing": (evaluate, "out", False),
        "pretrain": (pretrain, last, True),
        "train": (train, last, True),
        "demo --preset tiny": (demo_argv("{C}/out"), "out/data/evaluation_xyz.json", False),
    }
    cases = []
    for name, (argv, after, training) in runs.items():
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            plan = SignalPlan(signum, after_glob=after, training=training)
            cases.append(case(f"{signum.name} to {name}", k, argv, plan=plan, timeout=600))
        if name != "demo --preset tiny":
            argv_group = argv
            if name == "pretrain":
                argv_group = [*argv, "--set", "data.num_workers=1"]
            plan = SignalPlan(signal.SIGINT, after_glob=after, group=True, training=training)
            cases.append(
                case(
                    f"Ctrl-C (SIGINT to the group) to {name}", k, argv_group, plan=plan, timeout=600
                )
            )
    for signum, argv, name in (
        (signal.SIGINT, evaluate, "evaluate"),
        (signal.SIGTERM, evaluate, "evaluate"),
        (signal.SIGINT, synth, "synth"),
        (signal.SIGTERM, synth, "synth"),
        (signal.SIGHUP, synth, "synth"),
    ):
        plan = SignalPlan(signum, after_seconds=1.0)
        cases.append(
            case(
                f"{signum.name} to {name} 1 s after the start (importing)",
                k,
                argv,
                plan=plan,
                timeout=300,
            )
        )
    return cases


def all_cases(fx: Fx) -> list[Case]:
    return [
        *clean_cases(fx),
        *output_cases(fx),
        *checkpoint_cases(fx),
        *box_cases(fx),
        *evaluate_pred_cases(fx),
        *uncertainty_json_cases(fx),
        *uncertainty_npz_cases(fx),
        *boxes_reader_cases(fx),
        *evaluate_reader_cases(fx),
        *config_cases(fx),
        *pickle_reader_cases(fx),
        *image_cases(fx),
        *synth_limit_cases(),
        *training_limit_cases(fx),
        *other_limit_cases(fx),
        *malicious_cases(fx),
        *signal_cases(fx),
    ]


# --- fixtures -----------------------------------------------------------------------------

FIXTURE_SCRIPT = r"""
import os, pickle, sys
from pathlib import Path

import numpy as np
import torch

from handuq.hand import procedural_mano
from handuq.models import build_model, load_model, save_model_checkpoint
from handuq.models.checkpoint import model_state_dict

root, shell = Path(sys.argv[1]), sys.argv[2]


class Payload:
    def __reduce__(self):
        return (os.system, (shell,))


torch.manual_seed(0)
model = build_model("tiny", head="ours")
save_model_checkpoint(model, root / "ours.ckpt")
shipped = load_model("handuq-tiny-synth")
torch.save({"state_dict": model_state_dict(shipped)}, root / "hamer_style.ckpt")
with torch.no_grad():
    first = next(model.parameters())
    kept = first.detach().clone()
    first.view(-1)[0] = float("nan")
    save_model_checkpoint(model, root / "nan_weight.ckpt")
    first.view(-1)[0] = float("inf")
    save_model_checkpoint(model, root / "inf_weight.ckpt")
    first.copy_(kept)
    next(model.uncertainty_head.parameters()).view(-1)[0] = float("nan")
    save_model_checkpoint(model, root / "nan_head.ckpt")
payload = {"state_dict": {"x": torch.zeros(1)}, "handuq": Payload()}
torch.save(payload, root / "evil_legacy.ckpt", _use_new_zipfile_serialization=False)
torch.save(payload, root / "evil_zip.ckpt")
(root / "evil_plain.ckpt").write_bytes(pickle.dumps(payload))
arrays = procedural_mano().as_dict()
with open(root / "mano.pkl", "wb") as handle:
    pickle.dump(arrays, handle, protocol=2)
np.savez(root / "mano.npz", **arrays)
with open(root / "evil_mano.pkl", "wb") as handle:
    pickle.dump(dict(arrays, kintree_table=Payload()), handle, protocol=2)
"""


def run_checked(argv: list[str], log: Path, env: dict[str, str] | None = None) -> None:
    with open(log, "wb") as handle:
        result = subprocess.run(
            argv,
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=env,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    if result.returncode != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"fixture step failed ({result.returncode}): {argv[:3]}...\n{tail}")


def build_fixtures(root: Path, handuq: str, logs: Path) -> None:
    """Everything the cases read, in ``root`` (reused when a previous build completed)."""
    if (root / ".complete").exists():
        print(f"reusing the fixtures in {root}")
        return
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    logs.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    env = fixture_env()
    run_checked(
        [
            handuq,
            "synth",
            "--out",
            str(root / "data"),
            "--n",
            "16",
            "--n-eval",
            "16",
            "--size",
            "64",
            "--quiet",
        ],
        logs / "fixture-synth.log",
        env,
    )
    run_checked(
        [sys.executable, "-c", FIXTURE_SCRIPT, str(root), PAYLOAD_SHELL],
        logs / "fixture-torch.log",
        env,
    )
    check_payload_runs(root, logs, env)
    run_checked(
        [
            handuq,
            "infer",
            "--checkpoint",
            str(root / "ours.ckpt"),
            "--dataset",
            "synthetic",
            "--root",
            str(root / "data"),
            "--out",
            str(root / "pred"),
        ],
        logs / "fixture-infer.log",
        env,
    )
    pretrain_fixture(root, handuq, logs, env)
    image_fixtures(root)
    npz_fixtures(root)
    (root / ".complete").write_text("")
    print(f"built the fixtures in {root} ({time.monotonic() - start:.0f} s)")


def fixture_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("HANDUQ_TRACEBACK", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def check_payload_runs(root: Path, logs: Path, env: dict[str, str]) -> None:
    """The control: the standard library's ``pickle.load`` really runs the payload."""
    marker = root / "control.ran"
    code = "import pickle, sys; pickle.load(open(sys.argv[1], 'rb'))"
    run_checked(
        [sys.executable, "-c", code, str(root / "evil_plain.ckpt")],
        logs / "fixture-control.log",
        dict(env, HANDUQ_HOSTILE_MARKER=str(marker)),
    )
    if not marker.exists():
        raise RuntimeError("the payload fixture did not run under pickle.load: no marker")
    marker.unlink()


def pretrain_fixture(root: Path, handuq: str, logs: Path, env: dict[str, str]) -> None:
    """A 2-step pre-training run, cut to config.yaml and checkpoints/last.ckpt."""
    full = root / "pretrain_full"
    run_checked(
        [handuq, "pretrain", *sets(PRETRAIN_SETS), "--max-steps", "2", "--out", str(full)],
        logs / "fixture-pretrain.log",
        env,
    )
    run = root / "pretrain_run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copyfile(full / "config.yaml", run / "config.yaml")
    shutil.copyfile(full / "checkpoints" / "last.ckpt", run / "checkpoints" / "last.ckpt")
    shutil.rmtree(full)


def image_fixtures(root: Path) -> None:
    from PIL import Image

    source = Image.open(root / "data" / "evaluation" / "rgb" / "00000000.jpg").convert("RGB")
    source.save(root / "img.png")
    source.save(root / "photo.jpg", quality=90)
    Image.new("L", (9000, 9000)).save(root / "big9000.png")
    Image.new("RGB", (4000, 1), (90, 60, 40)).save(root / "wide4000x1.png")
    Image.new("RGB", (1, 4000), (90, 60, 40)).save(root / "tall1x4000.png")
    Image.new("RGB", (1, 1), (90, 60, 40)).save(root / "one_px.png")
    gray = np.asarray(source.convert("L"))
    Image.fromarray(gray.astype(np.uint16) * 257).save(root / "sixteen_bit.png")
    source.convert("CMYK").save(root / "cmyk.jpg")
    source.convert("RGBA").save(root / "rgba.png")
    source.convert("P").save(root / "palette.gif")
    source.convert("L").save(root / "gray.png")
    source.convert("1").save(root / "one_bit.png")
    source.save(root / "animated.gif", save_all=True, append_images=[source.rotate(90)])
    Image.fromarray(gray.astype(np.float32) / 255).save(root / "float.tiff")
    jpeg = (root / "photo.jpg").read_bytes()
    start = max(jpeg.find(b"\xff\xc0"), jpeg.find(b"\xff\xc2"))
    claim = jpeg[: start + 5] + struct.pack(">HH", 65500, 65500) + jpeg[start + 9 :]
    (root / "claim.jpg").write_bytes(claim)


def npy_header(shape: tuple[int, ...]) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue()


def npz_fixtures(root: Path) -> None:
    """``bomb.npz``: 1.6 GB of zeros as joint_cov, a few MB on disk; ``claim.npz``: a
    joint_cov header claiming 10**9 samples over one sample's bytes."""
    sha = npy_bytes(np.array(fixture_sha(str(root))))
    chunk = bytes(16 << 20)
    with zipfile.ZipFile(root / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("pred_sha256.npy", sha)
        with archive.open("joint_cov.npy", "w", force_zip64=True) as member:
            count = 1_065_000
            member.write(npy_header((count, 21, 3, 3)))
            remaining = count * 21 * 9 * 8
            while remaining:
                member.write(chunk[: min(remaining, len(chunk))])
                remaining -= min(remaining, len(chunk))
    with zipfile.ZipFile(root / "claim.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("pred_sha256.npy", sha)
        archive.writestr("joint_cov.npy", npy_header((10**9, 21, 3, 3)) + bytes(21 * 9 * 8))


# --- running a case -----------------------------------------------------------------------


@dataclass
class Run:
    rc: int | None
    stdout: str
    stderr: str
    seconds: float
    problems: list[str] = field(default_factory=list)


@dataclass
class Context:
    out: Path
    fixtures: Path
    handuq: str
    mem_bytes: int
    lock: threading.Lock = field(default_factory=threading.Lock)
    fixture_state: dict[str, tuple] = field(default_factory=dict)


def child_setup(limit: int) -> None:
    """In the child before ``exec``: the address-space limit, and the stop signals at their
    defaults, as a shell starts a command (the harness may run under ``nohup``, whose ignored
    SIGHUP every child would inherit)."""
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


def start(argv: list[str], cwd: Path, env: dict[str, str], log: Path, ctx: Context):
    out = open(f"{log}.out", "wb")  # closed by finish()
    err = open(f"{log}.err", "wb")
    process = subprocess.Popen(
        argv,
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=out,
        stderr=err,
        preexec_fn=functools.partial(child_setup, ctx.mem_bytes),
        start_new_session=True,
    )
    return process, out, err


def kill_group(pgid: int, signum: int) -> None:
    try:
        os.killpg(pgid, signum)
    except (ProcessLookupError, PermissionError):
        pass


def wait(process: subprocess.Popen, timeout: float) -> tuple[int | None, bool]:
    """The exit code, or None after a time-out (the group then gets SIGTERM, then SIGKILL)."""
    try:
        return process.wait(timeout=max(timeout, 0.1)), False
    except subprocess.TimeoutExpired:
        kill_group(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            kill_group(process.pid, signal.SIGKILL)
            process.wait()
        return None, True


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``."""
    members = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            text = Path("/proc", entry, "stat").read_text()
        except OSError:
            continue
        fields = text[text.rfind(")") + 2 :].split()
        if int(fields[2]) == pgid and fields[0] not in "ZX":
            members.append(int(entry))
    return members


def stray_check(pgid: int) -> list[str]:
    deadline = time.monotonic() + 5
    while group_members(pgid):
        if time.monotonic() > deadline:
            alive = group_members(pgid)
            kill_group(pgid, signal.SIGKILL)
            return [f"{len(alive)} process(es) of its group still running 5 s after it ended"]
        time.sleep(0.1)
    return []


def finish(process, out, err, log: Path, started: float, timeout: float, extra: list[str]) -> Run:
    rc, timed_out = wait(process, timeout)
    out.close()
    err.close()
    seconds = time.monotonic() - started
    problems = list(extra)
    if timed_out:
        problems.append(f"timed out after {timeout:.0f} s (killed)")
    problems += stray_check(process.pid)
    return Run(rc, read_log(f"{log}.out"), read_log(f"{log}.err"), seconds, problems)


def read_log(path: str, keep: int = 2**20) -> str:
    """The text of a log, or its first and last ``keep`` bytes with a line saying how much is
    left out between them (a billion-laughs error message once printed 1.4 GB)."""
    size = os.path.getsize(path)
    with open(path, "rb") as handle:
        if size <= 2 * keep:
            return handle.read().decode(errors="replace")
        head = handle.read(keep)
        handle.seek(size - keep)
        tail = handle.read()
    skipped = f"\n[... {size - 2 * keep} bytes left out ...]\n"
    return head.decode(errors="replace") + skipped + tail.decode(errors="replace")


def run_plain(
    argv: list[str], cwd: Path, env: dict[str, str], timeout: float, log: Path, ctx: Context
) -> Run:
    started = time.monotonic()
    process, out, err = start(argv, cwd, env, log, ctx)
    return finish(process, out, err, log, started, timeout, [])


# a signal case whose command ended before the signal went out: a miss of this harness on a
# loaded machine (its polling thread waited for a core), not a verdict; the case runs again
LATE = "it ended before the signal went out"
SIGNAL_ATTEMPTS = 3


def run_signalled(
    argv: list[str], cwd: Path, env: dict[str, str], case: Case, log: Path, ctx: Context
) -> Run:
    plan = case.plan
    assert plan is not None
    started = time.monotonic()
    process, out, err = start(argv, cwd, env, log, ctx)
    problems = []
    while True:
        elapsed = time.monotonic() - started
        if process.poll() is not None:
            problems.append(f"it ended (exit {process.returncode}) before the signal was due")
            break
        if elapsed > case.timeout:
            problems.append("the moment to signal never came")
            break
        due = (
            bool(list(cwd.glob(plan.after_glob)))
            if plan.after_glob
            else (elapsed >= plan.after_seconds)
        )
        if due:
            if process.poll() is not None:  # it finished while this loop waited for a core
                return finish(process, out, err, log, started, 0.0, [LATE])
            if plan.group:
                kill_group(process.pid, plan.signum)
            else:
                process.send_signal(plan.signum)
            break
        time.sleep(0.02)
    remaining = case.timeout - (time.monotonic() - started)
    return finish(process, out, err, log, started, remaining, problems)


def case_env(cdir: Path, marker: Path) -> dict[str, str]:
    env = fixture_env()
    env.update(TMPDIR=str(cdir / "TMPDIR"), HANDUQ_HOSTILE_MARKER=str(marker))
    return env


# --- checks -------------------------------------------------------------------------------


def meaningful_lines(text: str) -> list[str]:
    """stderr lines but blank ones and progress bars (a ``\\r`` piece or ``it/s``)."""
    return [
        line
        for line in text.split("\n")
        if line.strip() and "\r" not in line and "it/s" not in line and "s/it" not in line
    ]


def predict_failure_list(lines: list[str]) -> bool:
    """``predict``'s documented form: one error line per failed image, then ``handuq predict:
    K failure(s):`` and the K problems again, indented."""
    prefix = "handuq predict: error: "
    errors = [line for line in lines if line.startswith(prefix)]
    listed = ["  " + line.removeprefix(prefix) for line in errors]
    return bool(errors) and lines == [
        *errors,
        f"handuq predict: {len(errors)} failure(s):",
        *listed,
    ]


def exit_problems(case: Case, rc: int | None) -> list[str]:
    if rc is None:
        return []
    if rc < 0:
        return [f"killed by {signal.Signals(-rc).name}"]
    if case.plan is not None:
        want = 128 + case.plan.signum
        return [] if rc == want else [f"exit {rc}, expected {want}"]
    allowed = {"refuse": (2,), "ok": (0,), "either": (0, 2)}[case.expect]
    if rc in allowed:
        return []
    if rc == 0:
        return ["exit 0: the input was accepted"]
    return [f"exit {rc}, expected {' or '.join(map(str, allowed))}"]


def stderr_problems(case: Case, rc: int | None, stderr: str) -> list[str]:
    problems = []
    if TRACEBACK in stderr:
        after = meaningful_lines(stderr[stderr.rfind(TRACEBACK) :])
        last = next((line for line in reversed(after) if not line.startswith(" ")), "")
        problems.append(f"a Python traceback on stderr ({last[:160]})")
    lines = meaningful_lines(stderr)
    if rc == 2 and case.plan is None:
        prefix = f"handuq {case.command}: error: "
        if not lines:
            problems.append("exit 2 with nothing on stderr")
        elif not lines[0].startswith(prefix):
            problems.append(f"the first stderr line does not start with {prefix!r}")
        if len(lines) > 1 and not (case.command == "predict" and predict_failure_list(lines)):
            problems.append(f"{len(lines)} stderr lines on an error exit")
    return problems


def signal_problems(
    case: Case, run: Run, cwd: Path, env: dict[str, str], log: Path, ctx: Context
) -> list[str]:
    plan = case.plan
    if plan is None or run.rc is None or any("before the signal" in p for p in run.problems):
        return []
    lines = meaningful_lines(run.stderr)
    last = lines[-1] if lines else ""
    name = signal.Signals(plan.signum).name
    if not plan.training:
        expected = f"handuq {case.command}: stopped by {name}"
        return [] if last.startswith(expected) else [f"last stderr line is not {expected!r}"]
    match = STOP_AT_STEP.match(last)
    if not match or match.group(1) != case.command or match.group(2) != name:
        return [
            f"last stderr line is not 'handuq {case.command}: stopped by {name} at step N; "
            "saved ...; resume: ...'"
        ]
    problems = []
    if not Path(match.group(4)).is_file():
        problems.append(f"the saved checkpoint {match.group(4)} does not exist")
    resume = shlex.split(match.group(5))
    if resume and resume[0] == "handuq":
        resume[0] = ctx.handuq
    resume += ["--max-steps", str(int(match.group(3)) + 2)]
    again = run_plain(resume, cwd, env, 300, Path(f"{log}-resume"), ctx)
    if again.rc != 0:
        lines = meaningful_lines(again.stderr)
        problems.append(f"the resume command exited {again.rc}: {lines[-1] if lines else ''}")
    if TRACEBACK in again.stderr:
        problems.append("the resume command printed a traceback")
    problems += [f"resume: {p}" for p in again.problems]
    return problems


Entry = tuple[int, int, int, int, str]


def snapshot(root: Path) -> dict[str, Entry]:
    """Every path below ``root`` (links not followed): type, mode, size, mtime, link target."""
    entries: dict[str, Entry] = {}
    for top, dirs, files in os.walk(root):
        for name in dirs + files:
            path = os.path.join(top, name)
            try:
                st = os.lstat(path)
            except OSError:
                continue
            regular = stat.S_ISREG(st.st_mode)
            target = os.readlink(path) if stat.S_ISLNK(st.st_mode) else ""
            entries[path] = (
                stat.S_IFMT(st.st_mode),
                stat.S_IMODE(st.st_mode),
                st.st_size if regular else 0,
                st.st_mtime_ns if regular else 0,
                target,
            )
    return entries


def changed_paths(before: dict[str, Entry], after: dict[str, Entry]) -> dict[str, str]:
    changes = {}
    for path in before.keys() | after.keys():
        if path not in after:
            changes[path] = "removed"
        elif path not in before:
            changes[path] = "created"
        elif before[path] != after[path]:
            changes[path] = "changed"
    return changes


def under(path: str, roots: Iterable[str]) -> bool:
    return any(path == root or path.startswith(root + os.sep) for root in roots)


def file_problems(
    case: Case, cdir: Path, changes: dict[str, str], after: dict[str, Entry]
) -> list[str]:
    outputs = [
        expand(o, cdir) if os.path.isabs(expand(o, cdir)) else str(cdir / o) for o in case.outputs
    ]
    protected = [str(cdir / p) for p in case.protected]
    outside = sorted(
        p
        for p in changes
        if (not under(p, outputs) or under(p, protected)) and not library_cache(p, cdir)
    )
    problems = []
    if outside:
        shown = ", ".join(f"{os.path.relpath(p, cdir)!r} {changes[p]}" for p in outside[:4])
        more = f" (+{len(outside) - 4} more)" if len(outside) > 4 else ""
        problems.append(f"outside its outputs: {shown}{more}")
    leftovers = sorted(p for p in after if LEFTOVER.match(os.path.basename(p)))
    if leftovers:
        shown = ", ".join(repr(os.path.relpath(p, cdir)) for p in leftovers[:3])
        problems.append(f"half-written leftovers: {shown}")
    for path in (expand(a, cdir) for a in case.absent):
        if os.path.lexists(path):
            problems.append(f"{path} was created")
            remove(path)
    return problems


def library_cache(path: str, cdir: Path) -> bool:
    """Whether ``path`` is in ``TMPDIR`` but not a temporary file or folder that the command
    (``tempfile``, ``multiprocessing``) left: libraries keep caches there (torch's
    ``torchinductor_USER``, onnxscript's ``.ses``)."""
    tmpdir = str(cdir / "TMPDIR")
    if not under(path, [tmpdir]) or path == tmpdir:
        return False
    top = os.path.relpath(path, tmpdir).split(os.sep)[0]
    return not TEMPORARY.match(top)


def remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            os.unlink(path)
        except OSError:
            pass


def system_problems(ctx: Context) -> list[str]:
    problems = []
    if not stat.S_ISCHR(os.lstat("/dev/null").st_mode):
        problems.append("/dev/null is no longer a character device (restored)")
        restore_dev_null()
    with ctx.lock:
        now = snapshot(ctx.fixtures)
        changes = changed_paths(ctx.fixture_state, now)
        ctx.fixture_state = now
    if changes:
        shown = ", ".join(
            f"{os.path.relpath(p, ctx.fixtures)} {c}" for p, c in sorted(changes.items())[:3]
        )
        problems.append(f"the shared fixtures changed: {shown}")
    return problems


def restore_dev_null() -> None:
    try:
        remove("/dev/null")
        os.mknod("/dev/null", 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        os.chmod("/dev/null", 0o666)
    except OSError as error:
        print(f"could not restore /dev/null: {error}", file=sys.stderr)


def non_finite_problems(cdir: Path, case: Case, changes: dict[str, str]) -> list[str]:
    outputs = [str(cdir / o) for o in case.outputs if not os.path.isabs(o)]
    problems = []
    for path in sorted(p for p, c in changes.items() if c != "removed" and under(p, outputs)):
        if not os.path.isfile(path) or os.path.islink(path):
            continue
        problem = None
        if path.endswith(".json"):
            problem = json_problem(path)
        elif path.endswith(".npz"):
            problem = npz_problem(path)
        if problem:
            problems.append(f"exit 0 but {os.path.relpath(path, cdir)}: {problem}")
    return problems[:3]


def json_problem(path: str) -> str | None:
    try:
        data = json.loads(Path(path).read_bytes(), parse_constant=lambda token: float(token))
    except (ValueError, RecursionError) as error:
        return f"not readable JSON ({str(error)[:80]})"
    stack: list[tuple[Any, str]] = [(data, "")]
    while stack:
        value, where = stack.pop()
        if isinstance(value, float) and not math.isfinite(value):
            return f"{value} at {where or 'top'}"
        if isinstance(value, dict):
            stack += [(v, f"{where}.{k}") for k, v in value.items()]
        elif isinstance(value, list):
            if any(item is None for item in value):
                return f"null in the array at {where or 'top'}"
            stack += [(v, f"{where}[{i}]") for i, v in enumerate(value)]
    return None


def npz_problem(path: str) -> str | None:
    try:
        with np.load(path, allow_pickle=False) as archive:
            for key in archive.files:
                array = archive[key]
                if array.dtype.kind in "fc" and not np.isfinite(array).all():
                    return f"{key}: {int((~np.isfinite(array)).sum())} NaN or infinite values"
    except (ValueError, OSError, zipfile.BadZipFile) as error:
        return f"not a readable pickle-free .npz ({str(error)[:80]})"
    return None


# --- one case, all cases ------------------------------------------------------------------


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-")[:60]


def first_line(case: Case, stderr: str) -> str:
    lines = meaningful_lines(stderr)
    if not lines:
        return ""
    return lines[-1] if case.plan is not None else lines[0]


def run_case(case: Case, index: int, ctx: Context, attempt: int = 1) -> dict[str, Any]:
    cdir = ctx.out / "cases" / f"{index:03d}-{slug(case.name)}"
    marker = ctx.out / "markers" / f"{index:03d}.ran"
    log = ctx.out / "logs" / f"{index:03d}"
    result: dict[str, Any] = {
        "index": index,
        "name": case.name,
        "class": case.klass,
        "expect": case.expect,
        "dir": str(cdir),
    }
    try:
        (cdir / "TMPDIR").mkdir(parents=True)
        if case.setup is not None:
            case.setup(cdir)
    except Exception as error:  # a harness problem, reported as such
        return {
            **result,
            "status": "ERROR",
            "rc": None,
            "seconds": 0.0,
            "problems": [f"setup failed: {error!r}"],
            "stderr_line": "",
            "argv": [],
        }
    argv = [ctx.handuq, *(expand(a, cdir) for a in case.argv)]
    env = case_env(cdir, marker)
    before = snapshot(cdir)
    if case.plan is not None:
        run = run_signalled(argv, cdir, env, case, log, ctx)
        if LATE in run.problems and attempt < SIGNAL_ATTEMPTS:
            shutil.rmtree(cdir)
            marker.unlink(missing_ok=True)
            return run_case(case, index, ctx, attempt + 1)
    else:
        run = run_plain(argv, cdir, env, case.timeout, log, ctx)
    problems = (
        run.problems + exit_problems(case, run.rc) + stderr_problems(case, run.rc, run.stderr)
    )
    problems += signal_problems(case, run, cdir, env, log, ctx)
    after = snapshot(cdir)
    changes = changed_paths(before, after)
    problems += file_problems(case, cdir, changes, after)
    if run.rc == 0:
        problems += non_finite_problems(cdir, case, changes)
    if marker.exists():
        problems.append("a file it read ran code (the payload's marker exists)")
    problems += system_problems(ctx)
    return {
        **result,
        "status": "BROKEN" if problems else "ok",
        "rc": run.rc,
        "seconds": round(run.seconds, 1),
        "problems": problems,
        "stderr_line": first_line(case, run.stderr),
        "stderr_tail": run.stderr[-3000:],
        "argv": [shlex.quote(a) for a in argv[1:]],
    }


def report_line(result: dict[str, Any]) -> str:
    rc = "-" if result["rc"] is None else str(result["rc"])
    line = (
        f"{result['status']:6} {result['class']:16} {result['name'][:70]:70} rc={rc:>4} "
        f"{result['seconds']:6.1f}s  {result['stderr_line'][:160]}"
    )
    if result["problems"]:
        line += "\n" + "\n".join(f"{'':8}-> {p}" for p in result["problems"])
    return line


def run_all(cases: list[Case], ctx: Context, jobs: int) -> list[dict[str, Any]]:
    results = []
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_case, c, i, ctx) for i, c in enumerate(cases)]
        for future in as_completed(futures):
            result = future.result()
            results.append(result)
            print(report_line(result), flush=True)
    return sorted(results, key=lambda r: r["index"])


# --- reports ------------------------------------------------------------------------------


def summary(results: list[dict[str, Any]]) -> list[tuple[str, int, int]]:
    rows = []
    for klass in CLASSES:
        mine = [r for r in results if r["class"] == klass]
        if mine:
            rows.append((klass, len(mine), sum(r["status"] != "ok" for r in mine)))
    return rows


def cell(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", "\\n").replace("`", "'")


def markdown(results: list[dict[str, Any]], command: str) -> str:
    broken = [r for r in results if r["status"] != "ok"]
    lines = [
        "# Hostile-input battery (`benchmarks/hostile_inputs.py`)",
        "",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- machine: {os.cpu_count()}-core CPU ({platform.machine()}, "
        f"{platform.platform()}), shared; Python {platform.python_version()}",
        f"- command: `{command}`",
        f"- cases: {len(results)} tried, {len(broken)} BROKEN",
        "",
        "| class | tried | broken |",
        "|---|---:|---:|",
        *(f"| {k} | {n} | {b} |" for k, n, b in summary(results)),
        f"| **all** | **{len(results)}** | **{len(broken)}** |",
        "",
        "## BROKEN cases",
        "",
        "| class | case | exit | first stderr line | why BROKEN |",
        "|---|---|---:|---|---|",
        *(table_row(r, with_problems=True) for r in broken),
        "",
        "## All cases",
        "",
        "| result | class | case | expected | exit | s | first stderr line |",
        "|---|---|---|---|---:|---:|---|",
        *(table_row(r) for r in results),
        "",
    ]
    return "\n".join(lines)


def table_row(result: dict[str, Any], with_problems: bool = False) -> str:
    rc = "-" if result["rc"] is None else str(result["rc"])
    line = cell(result["stderr_line"][:200])
    if with_problems:
        why = cell("; ".join(result["problems"]))
        return f"| {result['class']} | {cell(result['name'])} | {rc} | `{line}` | {why} |"
    return (
        f"| {result['status']} | {result['class']} | {cell(result['name'])} | "
        f"{result['expect']} | {rc} | {result['seconds']} | `{line}` |"
    )


def write_reports(out: Path, results: list[dict[str, Any]], command: str) -> None:
    (out / "results.json").write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    (out / "results.md").write_text(markdown(results, command))


# --- main ---------------------------------------------------------------------------------


def select(cases: list[Case], only: list[str], grep: str) -> list[Case]:
    classes = {c.strip() for item in only for c in item.split(",") if c.strip()}
    unknown = classes - set(CLASSES)
    if unknown:
        raise SystemExit(f"unknown class(es) {sorted(unknown)}; valid: {', '.join(CLASSES)}")
    return [c for c in cases if (not classes or c.klass in classes) and grep in c.name]


def default_handuq() -> str:
    local = REPO / ".venv" / "bin" / "handuq"
    return str(local) if local.exists() else (shutil.which("handuq") or "handuq")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="scratch folder of the run")
    parser.add_argument("--only", action="append", default=[], help="classes to run")
    parser.add_argument("--grep", default="", help="run only cases whose name holds this")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--mem-gib", type=float, default=6.0, help="RLIMIT_AS of each case")
    parser.add_argument("--handuq", default=default_handuq(), help="the handuq executable")
    parser.add_argument("--list", action="store_true", help="print the cases and stop")
    return parser.parse_args(argv)


def prepare(out: Path) -> None:
    for name in ("cases", "markers", "logs"):
        if (out / name).exists():
            shutil.rmtree(out / name)
        (out / name).mkdir(parents=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = args.out.resolve()
    fixtures = out / "fixtures"
    cases = select(all_cases(Fx(str(fixtures))), args.only, args.grep)
    if args.list:
        for c in cases:
            print(f"{c.klass:16} {c.name}")
        print(f"{len(cases)} cases")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    prepare(out)
    build_fixtures(fixtures, args.handuq, out / "logs")
    ctx = Context(out, fixtures, args.handuq, int(args.mem_gib * 2**30))
    ctx.fixture_state = snapshot(fixtures)
    print(f"running {len(cases)} cases, {args.jobs} at a time")
    started = time.monotonic()
    results = run_all(cases, ctx, max(1, args.jobs))
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else "python"
    command = " ".join(shlex.quote(a) for a in [python, *sys.argv])
    write_reports(out, results, command)
    print(
        f"\ntried {len(results)} cases in {time.monotonic() - started:.0f} s; "
        f"{sum(r['status'] != 'ok' for r in results)} BROKEN"
    )
    for klass, tried, broken in summary(results):
        print(f"  {klass:16} {tried:4} tried {broken:4} broken")
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 1 if any(r["status"] != "ok" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
