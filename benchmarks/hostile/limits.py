"""Class ``limits``: out-of-range numbers (sizes, counts, seeds, rates, steps, devices)
for ``synth``, ``train``, ``pretrain``, ``infer``, ``demo``, ``evaluate`` and
``export-onnx``."""

from __future__ import annotations

from .cases import BIG, HUGE_SEED, Case, Fx, case
from .commands import (
    demo_argv,
    evaluate_argv,
    export_argv,
    infer_argv,
    pretrain_argv,
    synth_argv,
    train_argv,
)


def synth_limit_cases() -> list[Case]:
    flags = {
        "--n 1000000000": "refuse",
        "--n-eval 1000000000000": "refuse",
        f"--n {BIG}": "refuse",
        "--workers 1000": "either",
        "--workers -1": "refuse",
        "--size 100000": "either",
        f"--size {2**31}": "refuse",
        f"--size {HUGE_SEED}": "refuse",
        "--seed -1": "refuse",
        f"--seed {HUGE_SEED}": "either",
        f"--seed {2**32}": "either",
        "--pose-scale 1e308": "either",
        "--occluder-scale -1": "refuse",
        "--occluder-scale 1e308": "either",
        "--clean-fraction nan": "refuse",
        "--in-plane-deg inf": "refuse",
        "--tilt-std-deg -5": "refuse",
        "--back-view-rate -0.1": "refuse",
    }
    return [
        case(f"synth {f}", "limits", synth_argv("{C}/out", *f.split()), expect=e, timeout=120)
        for f, e in flags.items()
    ]


def training_limit_cases(fx: Fx) -> list[Case]:
    k = "limits"
    overrides = {
        "data.batch_size=100000000000000000000": "refuse",
        "data.batch_size=0": "refuse",
        "data.batch_size=-1": "refuse",
        "data.batch_size=1.5": "refuse",
        "data.batch_size=true": "refuse",
        f"trainer.max_steps={BIG}": "refuse",
        "trainer.seed=-1": "either",
        f"trainer.seed={HUGE_SEED}": "either",
        "optim.lr=1e308": "refuse",
        "optim.lr=1e-320": "either",
        "data.num_workers=-1": "refuse",
        "loss.num_samples=1000000000": "either",
        "data.train.0.subset=-1": "refuse",
        "trainer.checkpoint_every_steps=0": "refuse",
        "trainer.log_every_steps=-1": "refuse",
    }
    cases = [
        case(
            f"train --set {o}",
            k,
            train_argv(fx, "{C}/out", "--set", o, max_steps="" if "max_steps" in o else "1"),
            expect=e,
            timeout=240,
        )
        for o, e in overrides.items()
    ]
    flags = {
        "--max-steps -1": "refuse",
        "--max-steps 0": "either",
        f"--max-steps {BIG}": "refuse",
        "--devices 1000": "refuse",
        "--num-nodes 0": "refuse",
        "--precision bogus": "refuse",
        "--accelerator gpu": "refuse",
        "--strategy bogus": "refuse",
    }
    cases += [
        case(f"train {f}", k, train_argv(fx, "{C}/out", *f.split()), expect=e, timeout=240)
        for f, e in flags.items()
    ]
    pretrain = {
        "--max-steps -1": "refuse",
        "--threads 0": "refuse",
        "--threads 100000": "either",
        "--set data.batch_size=100000000000000000000": "refuse",
        f"--set trainer.seed={HUGE_SEED}": "either",
    }
    cases += [
        case(f"pretrain {f}", k, pretrain_argv("{C}/out", *f.split()), expect=e, timeout=240)
        for f, e in pretrain.items()
    ]
    return cases


def other_limit_cases(fx: Fx) -> list[Case]:
    k = "limits"
    cases = [
        case(f"infer --batch-size {b}", k, infer_argv(fx, "{C}/out", "--batch-size", b), expect=e)
        for b, e in (("100000000000000000000", "either"), ("100000", "either"), ("-1", "refuse"))
    ]
    cases += [
        case(f"demo --seed {s}", k, demo_argv("{C}/out", "--seed", s), timeout=600)
        for s in ("-1", HUGE_SEED, str(2**32))
    ]
    flags = {
        f"--bootstrap {BIG}": "refuse",
        "--bootstrap 1000000000000": "refuse",
        "--bootstrap -1": "refuse",
        "--recalibrate-fraction 2": "refuse",
        "--recalibrate-fraction nan": "refuse",
        "--recalibrate-fraction -0.5": "refuse",
        "--recalibrate-fraction 1": "refuse",
        "--map-group 0": "refuse",
        "--map-group -1": "refuse",
        "--seed -1": "refuse",
        f"--seed {HUGE_SEED}": "either",
    }
    cases += [
        case(f"evaluate {f}", k, evaluate_argv(fx, "{C}/out", *f.split()), expect=e)
        for f, e in flags.items()
    ]
    onnx = {f"--opset {HUGE_SEED}": "refuse", "--rtol inf": "either", "--atol 1e308": "either"}
    cases += [
        case(
            f"export-onnx {f}",
            k,
            export_argv(fx, "{C}/out.onnx", *f.split()),
            expect=e,
            outputs=("out.onnx",),
            timeout=300,
        )
        for f, e in onnx.items()
    ]
    return cases
