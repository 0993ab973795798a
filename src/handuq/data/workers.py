"""Tasks done by worker processes, their results read back in task order.

Worker ``r`` of ``w`` does tasks ``r, r + w, ...`` and sends each result, or its first error,
through a pipe of its own, which the main process reads in task order (a worker waits while
it is a task ahead). No lock is shared, so a worker that dies (a stop signal to the process
group, the kernel's OOM killer) cannot block the others or the main process; whatever ends the
reading, the workers are killed and joined before it returns. Each worker starts with the stop
signals blocked and unblocks them once its ``setup`` (which sets the pool workers' policy,
:func:`handuq.signals.pool_worker_init`) has run, so that the main process alone acts on a
stop signal. Shared by :mod:`handuq.data.synth` and :mod:`handuq.data.sequences`.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
import signal
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection
from typing import Any

from handuq import signals
from handuq.errors import HandUQError

__all__ = ["in_processes"]


def in_processes(
    work: Callable[..., Any],
    shared: Any,
    tasks: Sequence[tuple],
    workers: int,
    setup: Callable[..., None],
    setup_args: tuple = (),
) -> Iterator[Any]:
    """``work(shared, *task)`` of every task, in order, done by ``workers`` processes that
    each run ``setup(*setup_args)`` first (the module docstring)."""
    # fork (where available) shares the imported modules; spawn re-imports torch per worker.
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    processes: list[multiprocessing.process.BaseProcess] = []
    readers: list[Connection] = []
    try:
        for rank in range(workers):
            reader, writer = context.Pipe(duplex=False)
            readers.append(reader)
            process = context.Process(
                target=_serve,
                args=(setup, setup_args, work, shared, tasks[rank::workers], writer),
                daemon=True,
            )
            processes.append(process)
            with _stop_signals_blocked():
                process.start()
            writer.close()
        for position in range(len(tasks)):
            yield _receive(readers[position % workers], processes[position % workers])
    finally:
        started = [process for process in processes if process.pid is not None]
        for process in started:
            process.kill()
        for process in started:
            process.join()
        for reader in readers:
            reader.close()


@contextlib.contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """Block the stop signals in this thread while a worker is forked: the worker starts with
    them blocked and unblocks them once its ``setup`` has set its policy, so that none reaches
    it with this process's handler."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, signals.STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _serve(
    setup: Callable[..., None],
    setup_args: tuple,
    work: Callable[..., Any],
    shared: Any,
    tasks: Sequence[tuple],
    connection: Connection,
) -> None:
    """A worker's life: ``setup``, then do its tasks and send each result, or the first error,
    to the main process; stop quietly when the main process no longer reads."""
    with connection:
        try:
            setup(*setup_args)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, signals.STOP_SIGNALS)
            for task in tasks:
                result = work(shared, *task)
                try:
                    connection.send(("result", result))
                except OSError:  # the main process has stopped reading: it is ending us
                    return
        except Exception as error:  # noqa: BLE001 - the main process raises it
            with contextlib.suppress(OSError):
                connection.send(("error", _portable(error)))


def _portable(error: Exception) -> Exception:
    """``error`` if it survives pickling, else a :class:`HandUQError` with its message."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:  # noqa: BLE001 - any exception that does not round-trip
        return HandUQError(str(error))
    return error


def _receive(reader: Connection, process: multiprocessing.process.BaseProcess) -> Any:
    """The next result from ``process``; its error raised here."""
    try:
        kind, value = reader.recv()
    except EOFError:
        process.join()
        raise HandUQError(
            f"a rendering process ended before its samples were done (exit code {process.exitcode})"
        ) from None
    if kind == "error":
        raise value
    return value
