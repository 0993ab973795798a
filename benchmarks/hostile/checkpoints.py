"""Class ``non-finite``: checkpoints with a NaN or infinite weight (in the backbone or
the uncertainty head) read by ``predict``, ``infer`` and ``export-onnx``."""

from __future__ import annotations

from .cases import Case, Fx, case
from .commands import export_argv, infer_argv, predict_argv


def checkpoint_cases(fx: Fx) -> list[Case]:
    k = "non-finite"
    cases = []
    for ckpt in ("nan_weight.ckpt", "inf_weight.ckpt", "nan_head.ckpt"):
        path = fx.p(ckpt)
        cases += [
            case(f"predict {ckpt}", k, predict_argv(fx, "{C}/out", ckpt=path)),
            case(
                f"predict --full-covariance {ckpt}",
                k,
                predict_argv(fx, "{C}/out", "--full-covariance", ckpt=path),
            ),
            case(f"infer {ckpt}", k, infer_argv(fx, "{C}/out", ckpt=path)),
            case(
                f"infer --full-covariance {ckpt}",
                k,
                infer_argv(fx, "{C}/out", "--full-covariance", ckpt=path),
            ),
            case(
                f"export-onnx {ckpt}",
                k,
                export_argv(fx, "{C}/out.onnx", ckpt=path),
                outputs=("out.onnx",),
                timeout=300,
            ),
        ]
    return cases
