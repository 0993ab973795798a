"""Atomic file writes, and the one JSON reader and writer.

A write goes to a temporary file beside the target, then is renamed over it: a crash or an
error part-way leaves either the old file or none, never a half-written one; the temporary file
is removed on every exception, :class:`BaseException` included (the CLI turns SIGTERM into one,
``handuq.cli.Terminated``). :func:`check_writable_folder` and :func:`check_writable_file` refuse
an unwritable output before a command starts its work. :func:`read_json` and
:func:`write_json` are how every handuq file in JSON is read and written.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

from handuq.errors import InputError

__all__ = [
    "atomic_open",
    "atomic_path",
    "check_writable_file",
    "check_writable_folder",
    "json_bytes",
    "read_json",
    "write_json",
]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    An :class:`OSError` without a file name (a full disk while writing, say) is re-raised
    naming ``path``, so that the one-line error of the CLI says which file failed.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    tmp_path = Path(tmp)
    try:  # from here on every exit, a signal's included, removes the temporary file
        os.close(fd)
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        yield tmp_path
        os.replace(tmp_path, target)
    except OSError as error:
        if error.filename is not None:
            raise
        raise OSError(error.errno, error.strerror or str(error), str(target)) from error
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file for writing that replaces ``path`` when the block succeeds."""
    with atomic_path(path) as tmp, open(tmp, mode) as handle:
        yield handle
        handle.flush()
        os.fsync(handle.fileno())


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file; a missing, unreadable or malformed file raises :class:`InputError`
    naming it.

    orjson parses, with the garbage collector paused; ``NaN`` and ``Infinity`` (which Python's
    :mod:`json` and :func:`write_json` write, orjson does not read) fall back to the standard
    parser, so that a later finiteness check can name the sample.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as error:
        raise InputError(path, f"cannot read: {error.strerror}") from None
    with _no_garbage_collection():
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError as fast_error:
            try:
                return json.loads(data)
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise InputError(path, f"malformed or truncated JSON ({fast_error})") from None


@contextlib.contextmanager
def _no_garbage_collection() -> Iterator[None]:
    """Pause the cyclic garbage collector: parsing a challenge-size file creates millions of
    lists, and the collections those allocations trigger (each walking the whole growing
    heap) took about two thirds of the parse time. JSON cannot hold reference cycles, so
    nothing is lost; the previous state is restored."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def write_json(path: str | os.PathLike[str], obj: Any, pretty: bool = False) -> None:
    """Write ``obj`` (numpy arrays and scalars allowed) as JSON to ``path`` atomically.

    ``pretty``, for files people read (metrics, settings, manifests): Python's :mod:`json`,
    indented by two spaces, with a final newline; NaN and infinities are kept as ``NaN`` /
    ``Infinity``, which :func:`read_json` reads back. Otherwise compact :func:`json_bytes`, for
    data (fast on large arrays; a NaN becomes ``null``).
    """
    if pretty:
        with atomic_open(path, "w") as handle:
            json.dump(obj, handle, indent=2, default=_builtin)
            handle.write("\n")
    else:
        with atomic_open(path, "wb") as handle:
            handle.write(json_bytes(obj))


def json_bytes(obj: Any) -> bytes:
    """``obj`` as compact UTF-8 JSON by orjson: numpy arrays are serialised without Python
    lists; a NaN or an infinity becomes ``null``."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _builtin(obj: Any) -> Any:
    """A numpy array or scalar as Python lists and numbers, for :mod:`json`."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def check_writable_folder(path: str | os.PathLike[str]) -> None:
    """Refuse an output folder that cannot be created or written, without creating it.

    The nearest existing folder at or above ``path`` must be a folder in which a file can be
    created (probed with an anonymous temporary file, so it holds for root too: a read-only
    mount, ``/proc``). Raises :class:`InputError` naming ``path``.
    """
    _check_folder(Path(path), Path(path))


def check_writable_file(path: str | os.PathLike[str]) -> None:
    """Refuse an output file path that is a folder or whose folder cannot be written."""
    target = Path(path)
    if target.is_dir():
        raise InputError(target, "is a folder; give the path of the file to write")
    _check_folder(target.parent, target)


def _check_folder(folder: Path, named: Path) -> None:
    """:func:`check_writable_folder` of ``folder``, the error naming ``named``."""
    try:
        existing = folder
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            raise InputError(named, f"cannot write: {existing} is a file, not a folder")
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        problem = error.strerror or str(error)
        raise InputError(named, f"cannot write in {existing} ({problem})") from None
