"""The checks of a finished case that need no process: its exit code, its stderr, the
files it created, changed or removed (snapshots of folders), half-written leftovers and
non-finite numbers in its JSON and ``.npz`` outputs."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import stat
import sys
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .cases import Case, expand

TEMPORARY = re.compile(r"^(tmp|pymp-)")  # tempfile's and multiprocessing's names


LEFTOVER = re.compile(r"^\..+\.tmp$|^\..+\.partial-")


TRACEBACK = "Traceback (most recent call last)"


STOP_AT_STEP = re.compile(
    r"^handuq (\S+): stopped by (SIG[A-Z]+) at step (\d+); saved (.+?); resume: (.+)$"
)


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
        if rc == want or (rc == 0 and case.plan.may_finish):
            return []
        return [f"exit {rc}, expected {want}" + (" or 0" if case.plan.may_finish else "")]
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
