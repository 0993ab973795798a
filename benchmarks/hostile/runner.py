"""Running the cases: each one's command in its own process group under the memory and
time limits, the signals of a :class:`SignalPlan` (and the resume after a training stop), the
checks of the system and the shared fixtures, one case's result and all cases, a few at a
time."""

from __future__ import annotations

import functools
import os
import re
import resource
import shlex
import shutil
import signal
import stat
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .cases import Case, expand
from .checks import (
    STOP_AT_STEP,
    TRACEBACK,
    changed_paths,
    exit_problems,
    file_problems,
    meaningful_lines,
    non_finite_problems,
    restore_dev_null,
    snapshot,
    stderr_problems,
)
from .fixtures import fixture_env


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
            if plan.may_finish:  # it ended between two looks for the moment: try again
                return finish(process, out, err, log, started, 0.0, [LATE])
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
            if plan.delay:
                time.sleep(plan.delay)
            if process.poll() is not None:  # it finished while this loop waited for a core
                if plan.may_finish and plan.delay:  # the end itself is what the case tries
                    return finish(process, out, err, log, started, 0.0, [])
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


def signal_problems(
    case: Case, run: Run, cwd: Path, env: dict[str, str], log: Path, ctx: Context
) -> list[str]:
    plan = case.plan
    if plan is None or run.rc is None or any("before the signal" in p for p in run.problems):
        return []
    lines = meaningful_lines(run.stderr)
    if plan.may_finish and run.rc == 0:  # the signal came after the exit code was decided
        return [f"exit 0 but {len(lines)} stderr lines"] if lines else []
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
    if case.max_seconds is not None and run.seconds > case.max_seconds:
        problems.append(f"took {run.seconds:.2f} s, over {case.max_seconds:g} s")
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
