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
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from types import FrameType

__all__ = [
    "STOP_SIGNALS",
    "Stopped",
    "deferred",
    "exit_code",
    "held",
    "install",
    "loader_worker_init",
    "pool_worker_init",
    "received",
    "signal_name",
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


_STATE = _State()


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15, and so on."""
    return signal.Signals(signum).name


def exit_code(signum: int) -> int:
    """The shell's convention for a process stopped by ``signum``: ``128 + signum``."""
    return 128 + int(signum)


def _handle(signum: int, frame: FrameType | None) -> None:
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
    raise Stopped(signum)


def install() -> None:
    """Handle the three stop signals in this (the main) process by the policy above."""
    _STATE.deferring, _STATE.received, _STATE.forwarded = False, None, False
    for signum in STOP_SIGNALS:
        signal.signal(signum, _handle)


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
