"""The shared case machinery: :class:`Case`, :class:`SignalPlan`, :func:`case`, the fixture
paths :class:`Fx`, the setup helpers that prepare a case folder (:func:`put`, :func:`fifo`,
:func:`link`, :func:`folder`, :func:`copy`, :func:`root_with`, :func:`chain`), the byte builders
of ``.npz`` and ``.npy`` files, the classes of the battery and the hostile values shared by the
case modules."""

from __future__ import annotations

import io
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CLASSES = (
    "clean",
    "output-path",
    "non-finite",
    "bounded-reader",
    "limits",
    "malicious-pickle",
    "signals",
    "image-modes",
    "both-or-neither",
    "locks",
    "shutdown-signals",
    "slow-refusals",
    "not-files",
    "memory",
    "messages",
    "silent-values",
)


PAYLOAD_SHELL = 'touch "${HANDUQ_HOSTILE_MARKER:-/tmp/handuq-hostile-payload-ran}"'


DEEP = 10_000


DEEP_LIST = "[" * DEEP + "]" * DEEP


DEEP_OBJECT = '{"a": ' * DEEP + "1" + "}" * DEEP


BIG = "1" + "0" * 30  # 10**30


HUGE_SEED = str(2**70)


Setup = Callable[[Path], None]


@dataclass(frozen=True)
class SignalPlan:
    """Send ``signum`` once ``after_glob`` (relative to the case folder) matches, or
    ``after_seconds`` after the start, then ``delay`` seconds more; to the whole process group
    (Ctrl-C) with ``group``. ``training``: expect the stop-at-step line and check its resume
    command. ``may_finish``: the signal comes as the command ends, so exit 0 with nothing on
    stderr (it came after the exit code was decided) is right too."""

    signum: int
    after_glob: str = ""
    after_seconds: float = 0.0
    delay: float = 0.0
    group: bool = False
    training: bool = False
    may_finish: bool = False


@dataclass(frozen=True)
class Case:
    """One hostile input. ``argv`` follows ``handuq``; ``{C}`` stands for the case folder in
    ``argv``, ``outputs``, ``protected`` and ``absent``. ``outputs``: paths (relative to the
    case folder, or absolute) the command may create or change, everything below them
    included, but ``protected`` paths; ``absent``: paths that must not exist afterwards.
    ``expect``: ``refuse`` (exit 2), ``ok`` (exit 0) or ``either``; ``max_seconds``: the most
    the command may take."""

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
    max_seconds: float | None = None  # a refusal that must come this fast (wall clock)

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
