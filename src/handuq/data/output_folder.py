"""A generated data set's output folder, written whole or not at all.

Everything is written into a hidden sibling folder ``.OUT.partial-PID`` that is renamed onto
``OUT`` at the end and removed on any error or stop signal (:mod:`handuq.signals`); an
:class:`OSError` names the path inside ``OUT``, never the hidden folder's. The hidden folders
of runs whose process no longer exists are removed first (:func:`remove_stale_partials`).
Shared by :func:`handuq.data.synth.generate_dataset` and
:func:`handuq.data.sequences.generate_sequences`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from handuq import signals
from handuq.errors import InputError
from handuq.fileio import check_writable_folder

__all__ = [
    "check_free_space",
    "check_new_folder",
    "decimal_size",
    "partial_folder",
    "remove_stale_partials",
]


def check_new_folder(out: Path) -> None:
    """Refuse ``out`` unless it may be written (the output-path policy: not in ``/dev``,
    ``/proc``, ``/sys``) and is missing or an empty folder."""
    check_writable_folder(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is a file, not a folder; choose a new output folder")
    if out.exists() and any(out.iterdir()):
        raise InputError(out, "output folder exists and is not empty; choose a new one")


def decimal_size(num_bytes: float) -> str:
    """``12.3 GB`` and the like (powers of 1000; ``2.5e+22 TB`` beyond)."""
    if num_bytes < 1000:
        return f"{num_bytes:.0f} B"
    for unit in ("kB", "MB", "GB", "TB"):
        num_bytes /= 1000
        if num_bytes < 1000:
            return f"{num_bytes:.1f} {unit}"
    return f"{num_bytes:.3g} TB"


def check_free_space(out: Path, folder: Path, need_bytes: int, what: str) -> None:
    """Refuse (naming ``out``) a run whose ``what`` (``"12 samples of 224 px"``) need more than
    the ``need_bytes`` free in ``folder``'s file system."""
    free = shutil.disk_usage(folder).free
    if need_bytes > free:
        raise InputError(
            out,
            f"{what} need at least {decimal_size(need_bytes)}, but only {decimal_size(free)} "
            "is free there",
        )


@contextlib.contextmanager
def partial_folder(out: Path) -> Iterator[Path]:
    """The hidden folder to write ``out``'s content into (the module docstring): renamed onto
    ``out`` when the block ends without an error, removed whatever ends it."""
    remove_stale_partials(out)
    tmp = out.parent / f"{_partial_prefix(out)}{os.getpid()}"
    try:
        _make_folder(tmp, out)
        yield tmp
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except OSError as error:
        raise _naming_output(error, tmp, out) from error
    finally:
        _remove(tmp)


def _make_folder(tmp: Path, out: Path) -> None:
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    except OSError as error:
        raise InputError(out, f"cannot create the output folder ({error.strerror})") from None


def _naming_output(error: OSError, tmp: Path, out: Path) -> OSError:
    """``error`` with the paths inside ``tmp`` (the hidden folder) given as inside ``out``."""
    names = []
    for name in (error.filename, error.filename2):
        if name is not None:
            path = Path(os.fsdecode(name))
            name = str(out / path.relative_to(tmp)) if path.is_relative_to(tmp) else str(path)
            if name not in names:
                names.append(name)
    if not names:
        return error
    return OSError(error.errno, error.strerror, names[0], None, *names[1:])


def _remove(folder: Path) -> None:
    """Remove ``folder`` if it is there, to the end: a stop signal that comes meanwhile (a
    second Ctrl-C, say) is raised once the folder is gone."""
    stop: signals.Stopped | None = None
    while True:
        try:
            if folder.exists():
                shutil.rmtree(folder, ignore_errors=True)
            break
        except signals.Stopped as error:
            stop = error
    if stop is not None:
        raise stop


def _partial_prefix(out: Path) -> str:
    return f".{out.name}.partial-"


def remove_stale_partials(out: str | os.PathLike[str]) -> list[Path]:
    """Remove the hidden ``.OUT.partial-PID`` folders of runs whose process no longer exists
    (a run killed before it could clean up); returns what was removed."""
    out = Path(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for folder in out.parent.glob(f"{_partial_prefix(out)}*"):
        pid = folder.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _process_exists(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
