"""Class ``signals``: SIGINT, SIGTERM, SIGHUP and Ctrl-C (SIGINT to the process group)
sent to long runs of ``synth``, ``evaluate``, ``pretrain``, ``train`` and ``demo``, mid-work and
while importing."""

from __future__ import annotations

import signal

from .cases import Case, Fx, SignalPlan, case
from .commands import PRETRAIN_SETS, demo_argv, evaluate_argv, sets, train_sets


def signal_cases(fx: Fx) -> list[Case]:
    k = "signals"
    synth = [
        "synth",
        "--out",
        "{C}/out",
        "--n",
        "2000",
        "--n-eval",
        "0",
        "--size",
        "64",
        "--workers",
        "2",
        "--quiet",
    ]
    evaluate = evaluate_argv(fx, "{C}/out")
    evaluate[evaluate.index("--bootstrap") + 1] = "1000"
    pretrain = ["pretrain", *sets([*PRETRAIN_SETS, "trainer.max_steps=200"]), "--out", "{C}/out"]
    train = [
        "train",
        "--preset",
        "tiny",
        *sets(train_sets(fx, "trainer.max_steps=200")),
        "--out",
        "{C}/out",
    ]
    last = "out/checkpoints/last.ckpt"
    runs = {
        "synth mid-render": (synth, ".out.partial-*/training/rgb/*.jpg", False),
        "evaluate while writing": (evaluate, "out", False),
        "pretrain": (pretrain, last, True),
        "train": (train, last, True),
        "demo --preset tiny": (demo_argv("{C}/out"), "out/data/evaluation_xyz.json", False),
    }
    cases = []
    for name, (argv, after, training) in runs.items():
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            plan = SignalPlan(signum, after_glob=after, training=training)
            cases.append(case(f"{signum.name} to {name}", k, argv, plan=plan, timeout=600))
        if name != "demo --preset tiny":
            argv_group = argv
            if name == "pretrain":
                argv_group = [*argv, "--set", "data.num_workers=1"]
            plan = SignalPlan(signal.SIGINT, after_glob=after, group=True, training=training)
            cases.append(
                case(
                    f"Ctrl-C (SIGINT to the group) to {name}", k, argv_group, plan=plan, timeout=600
                )
            )
    for signum, argv, name in (
        (signal.SIGINT, evaluate, "evaluate"),
        (signal.SIGTERM, evaluate, "evaluate"),
        (signal.SIGINT, synth, "synth"),
        (signal.SIGTERM, synth, "synth"),
        (signal.SIGHUP, synth, "synth"),
    ):
        plan = SignalPlan(signum, after_seconds=1.0)
        cases.append(
            case(
                f"{signum.name} to {name} 1 s after the start (importing)",
                k,
                argv,
                plan=plan,
                timeout=300,
            )
        )
    return cases
