"""Atomic file writes: write to a temporary file beside the target, then rename over it.

A crash or an error part-way leaves either the old file or none, never a half-written one; the
temporary file is removed on every exception, :class:`BaseException` included (the CLI turns
SIGTERM into one, ``handuq.cli.Terminated``). :func:`check_writable_folder` and
:func:`check_writable_file` refuse an unwritable output before a command starts its work.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from handuq.errors import InputError

__all__ = [
    "atomic_open",
    "atomic_path",
    "check_writable_file",
    "check_writable_folder",
    "write_json_atomic",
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


def write_json_atomic(path: str | os.PathLike[str], obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically."""
    with atomic_open(path, "w") as handle:
        json.dump(obj, handle, indent=indent)
        handle.write("\n")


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
