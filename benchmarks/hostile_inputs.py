"""Hostile-input battery: hundreds of careless or hostile inputs against every ``handuq`` command.

Each case runs one real ``handuq`` command as its own subprocess, in a fresh case folder (its
working directory, with ``TMPDIR`` inside it), under ``RLIMIT_AS`` = 6 GiB (``--mem-gib``) and a
time limit, and checks the promises of ``docs/reliability.md``. A case is BROKEN when:

- the exit code is not the expected one: 2 for a refusal, 0 for an input that must work, 0 or
  2 where either is fine, ``128 + signum`` for a stop signal; a time-out, a death by a signal
  (a crash, the kernel's OOM killer) or any other code is always BROKEN;
- it exits 0 while a JSON or ``.npz`` output holds NaN, an infinity or a ``null`` in an array;
- stderr holds a Python traceback; an error exit prints more than one stderr line (progress
  bars aside: lines with a ``\\r`` or ``it/s``) or a first line that does not start with
  ``handuq CMD: error: `` (``predict``'s documented per-image failure list is allowed);
- a file or folder outside the command's outputs was created, changed or removed: the case
  folder (and the ``tmp*``/``pymp-*`` entries left in its ``TMPDIR``; library caches there
  aside) and the shared fixtures are compared before and after, ``/dev/null`` must stay a
  character device, no new ``/dev``, ``/proc``, ``/sys`` entry;
- a ``.*.tmp`` file or a ``.*.partial-*`` folder is left behind;
- a file it read ran code: the pickle and YAML payloads run ``touch $HANDUQ_HOSTILE_MARKER``
  (the fixture build checks that ``pickle.load`` really runs it);
- a process of its process group is still running 5 s after it ended;
- signals: the last stderr line is not ``handuq CMD: stopped by SIGNAME`` (training:
  ``stopped by SIGNAME at step N; saved CKPT; resume: CMD``, and ``CMD --max-steps N+2``
  must then exit 0).

Classes: ``clean`` (baselines that must work), ``output-path``, ``non-finite``,
``bounded-reader``, ``limits``, ``malicious-pickle``, ``signals``. Fixtures (a 16+16 sample
synthetic set, tiny checkpoints, ``infer`` predictions, a 2-step pre-training run, images,
payload files) are built under ``OUT/fixtures`` and reused by later runs with the same
``--out`` (delete that folder to rebuild them).

Run from the repository root (about an hour for everything on 2 shared CPU cores)::

    .venv/bin/python benchmarks/hostile_inputs.py --out /tmp/hostile [--only CLASS] [--jobs 2]

``--only`` takes classes (comma-separated, repeatable), ``--grep`` a substring of case names,
``--list`` prints the cases without running them. Prints one line per case and a summary,
writes ``OUT/results.json`` and ``OUT/results.md``; the exit code is 1 if any case is BROKEN
(or could not be set up).

The cases, the fixtures and the checks live in the package ``benchmarks/hostile/``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

from hostile import all_cases
from hostile.cases import CLASSES, Case, Fx
from hostile.checks import snapshot
from hostile.fixtures import build_fixtures
from hostile.report import summary, write_reports
from hostile.runner import Context, run_all

REPO = Path(__file__).resolve().parents[1]


def select(cases: list[Case], only: list[str], grep: str) -> list[Case]:
    classes = {c.strip() for item in only for c in item.split(",") if c.strip()}
    unknown = classes - set(CLASSES)
    if unknown:
        raise SystemExit(f"unknown class(es) {sorted(unknown)}; valid: {', '.join(CLASSES)}")
    return [c for c in cases if (not classes or c.klass in classes) and grep in c.name]


def default_handuq() -> str:
    local = REPO / ".venv" / "bin" / "handuq"
    return str(local) if local.exists() else (shutil.which("handuq") or "handuq")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="scratch folder of the run")
    parser.add_argument("--only", action="append", default=[], help="classes to run")
    parser.add_argument("--grep", default="", help="run only cases whose name holds this")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--mem-gib", type=float, default=6.0, help="RLIMIT_AS of each case")
    parser.add_argument("--handuq", default=default_handuq(), help="the handuq executable")
    parser.add_argument("--list", action="store_true", help="print the cases and stop")
    return parser.parse_args(argv)


def prepare(out: Path) -> None:
    for name in ("cases", "markers", "logs"):
        if (out / name).exists():
            shutil.rmtree(out / name)
        (out / name).mkdir(parents=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = args.out.resolve()
    fixtures = out / "fixtures"
    cases = select(all_cases(Fx(str(fixtures))), args.only, args.grep)
    if args.list:
        for c in cases:
            print(f"{c.klass:16} {c.name}")
        print(f"{len(cases)} cases")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    prepare(out)
    build_fixtures(fixtures, args.handuq, out / "logs")
    ctx = Context(out, fixtures, args.handuq, int(args.mem_gib * 2**30))
    ctx.fixture_state = snapshot(fixtures)
    print(f"running {len(cases)} cases, {args.jobs} at a time")
    started = time.monotonic()
    results = run_all(cases, ctx, max(1, args.jobs))
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else "python"
    command = " ".join(shlex.quote(a) for a in [python, *sys.argv])
    write_reports(out, results, command)
    print(
        f"\ntried {len(results)} cases in {time.monotonic() - started:.0f} s; "
        f"{sum(r['status'] != 'ok' for r in results)} BROKEN"
    )
    for klass, tried, broken in summary(results):
        print(f"  {klass:16} {tried:4} tried {broken:4} broken")
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 1 if any(r["status"] != "ok" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
