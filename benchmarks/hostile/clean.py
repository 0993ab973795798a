"""Class ``clean``: the baselines, one valid run of every command, which must exit 0."""

from __future__ import annotations

import json

from .cases import Case, Fx, case, copy, put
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
from .evaluate_inputs import release_uncertainty


def clean_cases(fx: Fx) -> list[Case]:
    k = "clean"
    unc = release_uncertainty()
    boxes = json.dumps(
        {
            "img.png": {
                "hands": [[8, 8, 56, 56], {"box": [4, 4, 60, 60], "is_right": False}],
                "K": [[150, 0, 32], [0, 150, 32], [0, 0, 1]],
            }
        }
    )
    return [
        case("params", k, ["params"], expect="ok", outputs=()),
        case("synth", k, synth_argv("{C}/out"), expect="ok"),
        case(
            "infer --full-covariance",
            k,
            infer_argv(fx, "{C}/out", "--full-covariance"),
            expect="ok",
        ),
        case(
            "predict png+jpg with boxes and K",
            k,
            predict_argv(
                fx,
                "{C}/out",
                "--boxes",
                "{C}/boxes.json",
                "--full-covariance",
                images=[fx.p("img.png"), fx.p("photo.jpg")],
            ),
            setup=put("boxes.json", boxes),
            expect="ok",
        ),
        case("evaluate npz", k, evaluate_argv(fx, "{C}/out"), expect="ok"),
        case(
            "evaluate release JSON uncertainty",
            k,
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
            setup=put("unc.json", unc),
            expect="ok",
        ),
        case(
            "export-onnx",
            k,
            export_argv(fx, "{C}/out.onnx"),
            expect="ok",
            outputs=("out.onnx",),
            timeout=300,
        ),
        case(
            "import-checkpoint",
            k,
            import_argv(fx, "{C}/out.ckpt"),
            expect="ok",
            outputs=("out.ckpt",),
        ),
        case("convert-mano", k, mano_argv(fx, "{C}/out.npz"), expect="ok", outputs=("out.npz",)),
        case("train", k, train_argv(fx, "{C}/out"), expect="ok", timeout=240),
        case("pretrain", k, pretrain_argv("{C}/out"), expect="ok", timeout=240),
        case(
            "pretrain --export",
            k,
            ["pretrain", "--out", "{C}/run", "--export", "{C}/out.ckpt"],
            setup=copy("run", fx.p("pretrain_run")),
            expect="ok",
            outputs=("out.ckpt", "out.json"),
        ),
        case("demo --preset tiny", k, demo_argv("{C}/out"), expect="ok", timeout=600),
    ]
