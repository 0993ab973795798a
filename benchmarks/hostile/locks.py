"""The ``locks`` class: Two writers into one output folder at once: the second is refused in one
line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from .cases import Case, Fx, Setup, case, chain, folder
from .commands import (
    demo_argv,
    evaluate_argv,
    infer_argv,
    predict_argv,
    pretrain_argv,
    synth_argv,
    train_argv,
)

_HOLDER = (
    "import sys, time\n"
    "from handuq.fileio import hold_folder\n"
    "with hold_folder(sys.argv[1]):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(float(sys.argv[2]))\n"
)


def held(rel: str, seconds: float = 60.0) -> Setup:
    """A first writer of ``rel``: a process of its own that holds the folder's lock
    (``handuq.fileio.hold_folder``) for ``seconds``, started and seen holding it."""

    def setup(cdir: Path) -> None:
        holder = subprocess.Popen(
            [sys.executable, "-c", _HOLDER, str(cdir / rel), str(seconds)],
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        if holder.stdout.readline().strip() != b"held":
            raise RuntimeError("the lock holder did not take the lock")

    return setup


def locks_cases(fx: Fx) -> list[Case]:
    k = "locks"
    writers = {
        "synth": synth_argv("{C}/out"),
        "train": train_argv(fx, "{C}/out"),
        "pretrain": pretrain_argv("{C}/out"),
        "infer": infer_argv(fx, "{C}/out"),
        "predict": predict_argv(fx, "{C}/out"),
        "evaluate": evaluate_argv(fx, "{C}/out"),
        "demo": demo_argv("{C}/out"),
    }
    cases = [
        case(f"{name} into a new folder another writer holds", k, argv, setup=held("out"))
        for name, argv in writers.items()
    ]
    cases += [
        case(
            "train into an existing empty run folder another train holds",
            k,
            writers["train"],
            setup=chain(folder("out"), held("out")),
        ),
        case(
            "train --resume into a run folder another train holds",
            k,
            [*writers["train"], "--resume"],
            setup=chain(folder("out"), held("out")),
        ),
        case(
            "synth into a new nested folder another writer holds",
            k,
            synth_argv("{C}/a/b/out"),
            setup=held("a/b/out"),
            outputs=("a",),
        ),
        case(
            "synth into the held folder named by another spelling",
            k,
            synth_argv("{C}/x/../out/"),
            setup=chain(folder("x"), held("out")),
        ),
        case(
            "synth beside a held folder (another name) runs",
            k,
            synth_argv("{C}/out2"),
            setup=held("out"),
            expect="ok",
            outputs=("out2",),
        ),  # fmt: skip
    ]
    return cases
