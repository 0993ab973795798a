"""Class ``malicious-pickle``: checkpoints, MANO pickles, ``.npz`` and ``.npy`` files
whose unpickling would run ``PAYLOAD_SHELL``, for every command that reads one."""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np

from .cases import PAYLOAD_SHELL, Case, Fx, case, chain, copy, npy_bytes, npz_bytes, put
from .commands import (
    demo_argv,
    evaluate_argv,
    export_argv,
    import_argv,
    infer_argv,
    mano_argv,
    predict_argv,
    pretrain_argv,
    synth_argv,
    train_argv,
)
from .fixtures import fixture_sha
from .output_paths import with_manifest


class Payload:
    """Unpickling this runs ``os.system(PAYLOAD_SHELL)``."""

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.system, (PAYLOAD_SHELL,))


def payload_object_array() -> np.ndarray:
    array = np.empty(2, dtype=object)
    array[0], array[1] = Payload(), "x"
    return array


def malicious_cases(fx: Fx) -> list[Case]:
    k = "malicious-pickle"
    cases = []
    run = copy("run", fx.p("pretrain_run"))
    for fmt in ("legacy", "plain", "zip"):
        evil = fx.p(f"evil_{fmt}.ckpt")
        last = "out/checkpoints/last.ckpt"
        commands = {
            "import-checkpoint": (import_argv(fx, "{C}/out.ckpt", evil), None, ("out.ckpt",)),
            "infer --checkpoint": (infer_argv(fx, "{C}/out", ckpt=evil), None, ("out",)),
            "predict --checkpoint": (predict_argv(fx, "{C}/out", ckpt=evil), None, ("out",)),
            "export-onnx": (export_argv(fx, "{C}/out.onnx", ckpt=evil), None, ("out.onnx",)),
            "train --set model.init_checkpoint": (
                train_argv(fx, "{C}/out", "--set", f"model.init_checkpoint={evil}"),
                None,
                ("out",),
            ),
            "train --resume (last.ckpt)": (
                train_argv(fx, "{C}/out", "--resume"),
                copy(last, evil),
                ("out",),
            ),
            "pretrain --resume (last.ckpt)": (
                pretrain_argv("{C}/out", "--resume"),
                copy(last, evil),
                ("out",),
            ),
            "pretrain --set model.init_checkpoint": (
                pretrain_argv("{C}/out", "--set", f"model.init_checkpoint={evil}"),
                None,
                ("out",),
            ),
            "pretrain --export --checkpoint (in the run)": (
                [
                    "pretrain",
                    "--out",
                    "{C}/run",
                    "--export",
                    "{C}/out.ckpt",
                    "--checkpoint",
                    "{C}/run/checkpoints/evil.ckpt",
                ],
                chain(run, copy("run/checkpoints/evil.ckpt", evil)),
                with_manifest("out.ckpt"),
            ),
            "pretrain --export --checkpoint (elsewhere)": (
                ["pretrain", "--out", "{C}/run", "--export", "{C}/out.ckpt", "--checkpoint", evil],
                run,
                with_manifest("out.ckpt"),
            ),
        }
        for command, (argv, setup, outputs) in commands.items():
            protected = (last,) if "resume" in command else ()
            cases.append(
                case(
                    f"{command} {fmt} pickle",
                    k,
                    argv,
                    setup=setup,
                    outputs=outputs,
                    protected=protected,
                    timeout=180,
                )
            )
    evil_mano = fx.p("evil_mano.pkl")
    eval_pickle = (
        b'cbuiltins\neval\n(S\'__import__("os").system("'
        + PAYLOAD_SHELL.replace('"', '\\"').encode()
        + b"\")'\ntR."
    )
    obj_npz = functools.partial(
        lambda root: npz_bytes(
            joint_cov=payload_object_array(), pred_sha256=np.array(fixture_sha(root))
        ),
        fx.root,
    )
    cases += [
        case(
            "convert-mano evil MANO pickle",
            k,
            mano_argv(fx, "{C}/out.npz", evil_mano),
            outputs=("out.npz",),
        ),
        case(
            "convert-mano builtins.eval pickle",
            k,
            mano_argv(fx, "{C}/out.npz", "{C}/eval.pkl"),
            setup=put("eval.pkl", eval_pickle),
            outputs=("out.npz",),
        ),
        case("synth --mano evil MANO pickle", k, synth_argv("{C}/out", "--mano", evil_mano)),
        case(
            "demo --mano evil MANO pickle",
            k,
            demo_argv("{C}/out", "--mano", evil_mano),
            timeout=600,
        ),
        case(
            "evaluate --uncertainty npz object array",
            k,
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
            setup=put("unc.npz", obj_npz),
        ),
        case(
            "evaluate --map object-array .npy",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npy"),
            setup=put("map.npy", lambda: npy_bytes(payload_object_array(), True)),
        ),
    ]
    return cases
