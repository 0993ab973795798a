"""The ``shutdown-signals`` class: signals while a command renames its outputs into place or
shuts the interpreter down (pool workers joined, ``atexit`` callbacks), and while the import
system runs its callbacks. The right outcome is the stop line and ``128 + signum``, or, for a
signal that comes after the exit code was decided, exit 0 with nothing on stderr; never a
traceback, an ``Exception ignored`` report, or a death by the signal."""

from __future__ import annotations

import signal

from .cases import Case, Fx, SignalPlan, case
from .commands import evaluate_argv

# seconds after the output appears: on the rename itself, then through the shutdown
_END_DELAYS = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
# seconds after the start: while torch and the command's modules are imported
_IMPORT_TIMES = (0.15, 0.3, 0.45, 0.6, 0.8, 1.1)


def shutdown_cases(fx: Fx) -> list[Case]:
    k = "shutdown-signals"
    synth = ["synth", "--out", "{C}/out", "--n", "6", "--n-eval", "2", "--size", "48",
             "--workers", "2", "--quiet"]  # fmt: skip
    cases = []
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        for delay in _END_DELAYS:
            plan = SignalPlan(signum, after_glob="out", delay=delay, may_finish=True)
            name = f"{signum.name} {delay * 1000:.0f} ms after synth renames out/ into place"
            cases.append(case(name, k, synth, plan=plan, timeout=300))
    evaluate = evaluate_argv(fx, "{C}/out")
    for signum in (signal.SIGINT, signal.SIGTERM):
        for delay in (0.0, 0.02, 0.1):
            plan = SignalPlan(signum, after_glob="out/*", delay=delay, may_finish=True)
            name = f"{signum.name} {delay * 1000:.0f} ms after evaluate's first output"
            cases.append(case(name, k, evaluate, plan=plan, timeout=300))
    for signum in (signal.SIGTERM, signal.SIGINT):
        for seconds in _IMPORT_TIMES:
            plan = SignalPlan(signum, after_seconds=seconds)
            name = f"{signum.name} to synth {seconds:.2f} s after the start (importing)"
            cases.append(case(name, k, synth, plan=plan, timeout=300))
    return cases
