"""The one signal policy of every handuq command: SIGINT, SIGTERM and SIGHUP.

Each of the three stop signals stops a command with exit code ``128 + signum`` (SIGHUP 129,
SIGINT 130, SIGTERM 143), in one of two modes:

- **immediate** (every command, and training outside its loop): the handler raises
  :class:`Stopped`, a :class:`BaseException`, so ``finally`` blocks run and remove temporary
  files (:func:`handuq.fileio.atomic_path`) before the CLI prints ``stopped by SIGNAL``;
- **after the step** (inside a training loop, :func:`deferred`): the first signal is recorded
  and, whichever of the three it was, handed to Lightning as SIGTERM, whose loop stops at the
  end of the current step (all DDP ranks together); the run then saves ``last.ckpt`` and says
  how to resume. A second signal stops at once (the checkpoints already written are intact).

Worker processes never act on a stop signal themselves: :func:`loader_worker_init` (DataLoader
workers, which the main process shuts down after its save) ignores all three;
:func:`pool_worker_init` (``multiprocessing`` pools) ignores SIGINT and SIGHUP and keeps
SIGTERM's default, the signal with which ``Pool.terminate`` ends its workers silently.

The policy holds for the process's whole life, not only while a command runs:

- a :class:`Stopped` raised where Python cannot propagate it (a destructor, a weakref callback
  such as the import system's module locks) is not printed as ``Exception ignored``: the
  signal is delivered again, so it stops the command in the code that runs next;
- once the command has ended (:func:`finish`; in the console script the interpreter then shuts
  down: pool workers are joined, ``atexit`` callbacks run) a stop signal is recorded, and the
  last ``atexit`` callback reports it (``PROG: stopped by SIGNAL``, exit ``128 + signum``);
  a command run inside a longer-lived program gets its caller's handlers back instead
  (:func:`restore`). The exit check then ignores
  the three signals: one that arrives later still would find Python's handlers gone (the
  interpreter restores the default action, which kills without a line) and the exit code
  already decided.
"""

from __future__ import annotations

import _thread
import atexit
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any

__all__ = [
    "STOP_SIGNALS",
    "Stopped",
    "deferred",
    "exit_code",
    "finish",
    "held",
    "install",
    "loader_worker_init",
    "pool_worker_init",
    "received",
    "report",
    "restore",
    "signal_name",
    "stopped",
]

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Stopped(BaseException):
    """Raised by the handler in immediate mode; ``signum`` is the signal that stopped us."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum


class _State:
    deferring = False  # inside a training loop: stop after the current step
    received: int | None = None  # the first stop signal seen while deferring
    forwarded = False  # a SIGTERM we raised ourselves for Lightning, not the user's
    holding = False  # inside held(): a stop signal is kept until the block ends
    held: int | None = None  # the first stop signal kept by held()
    stopped: int | None = None  # the first stop raised as Stopped (even one caught and dropped)
    finished = False  # the command has ended: a stop signal is recorded for the exit check
    late: int | None = None  # the first stop signal after the command ended
    reported = False  # the stop line has been printed
    prog = "handuq"  # the program name of the exit check's line
    redelivering = False  # inside the unraisable hook, which must not raise
    exit_check = False  # the exit check is registered (once a process)
    unraisable_hook = sys.unraisablehook  # the hook in place before ours


_STATE = _State()


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15, and so on."""
    return signal.Signals(signum).name


def exit_code(signum: int) -> int:
    """The shell's convention for a process stopped by ``signum``: ``128 + signum``."""
    return 128 + int(signum)


def _handle(signum: int, frame: FrameType | None) -> None:
    if _STATE.finished:
        if _STATE.late is None:
            _STATE.late = signum
        return
    if _STATE.redelivering:
        _redeliver(signum)
        return
    if _STATE.holding:
        if _STATE.held is None:
            _STATE.held = signum
        return
    if _STATE.deferring:
        if signum == signal.SIGTERM and _STATE.forwarded:
            _STATE.forwarded = False  # our own hand-over to Lightning's handler
            return
        if _STATE.received is None:
            _STATE.received = signum
            if signum != signal.SIGTERM:
                _STATE.forwarded = True
                signal.raise_signal(signal.SIGTERM)
            return
    if _STATE.stopped is None:
        _STATE.stopped = signum
    raise Stopped(signum)


def _deliver_again(unraisable: sys.UnraisableHookArgs) -> None:
    """``sys.unraisablehook``: a :class:`Stopped` that Python had to drop is delivered again, a
    millisecond later, to the code the main thread runs then; anything else goes to the hook
    that was in place."""
    if not isinstance(unraisable.exc_value, Stopped):
        _STATE.unraisable_hook(unraisable)
        return
    _STATE.redelivering = True  # a delivery while this hook runs is scheduled again, too
    try:
        _redeliver(unraisable.exc_value.signum)
    finally:
        _STATE.redelivering = False


def _redeliver(signum: int) -> None:
    threading.Timer(0.001, _thread.interrupt_main, (signum,)).start()


def _exit_check() -> None:
    """The last ``atexit`` callback: ignore the stop signals from now on, and report one that
    came after the command ended (its line, exit ``128 + signum``)."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    if _STATE.finished and _STATE.late is not None and not _STATE.reported:
        code = report(_STATE.prog, _STATE.late)
        logging.shutdown()  # the callbacks after this one (registered before it) are skipped
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        os._exit(code)


def report(prog: str, signum: int, line: str | None = None) -> int:
    """Print ``line`` (by default ``PROG: stopped by SIGNAL``), once a command: a later signal
    adds no line; return the exit code ``128 + signum``."""
    if not _STATE.reported:
        _STATE.reported = True  # first: a second signal while printing adds no second line
        print(line or f"{prog}: stopped by {signal_name(signum)}", file=sys.stderr)
    return exit_code(signum)


def install(prog: str = "handuq") -> dict[int, Any]:
    """Handle the three stop signals in this (the main) process by the policy above; ``prog``
    names the program in the line of a stop that comes after the command ended. Returns the
    handlers it replaced, for :func:`restore`."""
    _STATE.deferring, _STATE.received, _STATE.forwarded = False, None, False
    _STATE.stopped, _STATE.finished, _STATE.late, _STATE.prog = None, False, None, prog
    _STATE.reported = False
    if sys.unraisablehook is not _deliver_again:
        _STATE.unraisable_hook, sys.unraisablehook = sys.unraisablehook, _deliver_again
    if not _STATE.exit_check:  # registered first, it runs after every later atexit callback
        atexit.register(_exit_check)
        _STATE.exit_check = True
    return {signum: signal.signal(signum, _handle) for signum in STOP_SIGNALS}


def restore(previous: dict[int, Any]) -> int | None:
    """Put back the handlers :func:`install` replaced (a command run inside a longer-lived
    program, such as a test, hands the signals back when it ends); returns the stop signal
    recorded since :func:`finish`, if one came, for the caller to report."""
    for signum, handler in previous.items():
        signal.signal(signum, signal.SIG_DFL if handler is None else handler)
    late, _STATE.finished, _STATE.late = _STATE.late, False, None
    return late


def finish() -> None:
    """The command has ended: from now on a stop signal is recorded, not raised, and the exit
    check reports it when the interpreter has shut down."""
    _STATE.finished = True


def stopped() -> int | None:
    """The first stop signal raised as :class:`Stopped` since :func:`install`, even if the
    exception was caught and dropped on its way."""
    return _STATE.stopped


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Within the block a stop signal ends the training loop after the current step (Lightning
    sees a SIGTERM); :func:`received` then names it. Outside it, the immediate mode."""
    _STATE.deferring, _STATE.received, _STATE.forwarded = True, None, False
    try:
        yield
    finally:
        _STATE.deferring = False


@contextlib.contextmanager
def held() -> Iterator[None]:
    """Hold the stop signals while the block runs (a frame's outputs being written, files
    being completed): the first that arrives meanwhile stops the command (:class:`Stopped`)
    when the block ends, so nothing is cut half-written. Immediate mode only."""
    if _STATE.holding:  # nested: the outer block delivers
        yield
        return
    _STATE.holding, _STATE.held = True, None
    try:
        yield
    finally:
        _STATE.holding = False
        if _STATE.held is not None:
            signum, _STATE.held = _STATE.held, None
            raise Stopped(signum)


def received() -> int | None:
    """The stop signal that ended the last :func:`deferred` block's loop, if any."""
    return _STATE.received


def loader_worker_init(worker_id: int) -> None:
    """DataLoader workers ignore the stop signals: a signal to the whole process group (Ctrl-C,
    a scheduler's stop) reaches the main process, which saves ``last.ckpt`` after the current
    step and then shuts its workers down; a worker that died of it first would end the run in
    a DataLoader error before the save."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def pool_worker_init() -> None:
    """``multiprocessing`` pool workers leave SIGINT and SIGHUP to the main process and die
    silently of SIGTERM, which is how the pool ends them when the main process stops."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
