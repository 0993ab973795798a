"""``handuq export-onnx``: a checkpoint with its uncertainty head as an ONNX graph.

Example::

    handuq export-onnx run/last.ckpt hand.onnx

The graph (inputs and outputs in ``docs/predict.md``) is checked by onnxruntime against
PyTorch on the same input before it is written; the largest difference per output is printed.
"""

from __future__ import annotations

import argparse

HELP = "export a checkpoint with its uncertainty head to ONNX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from handuq.onnx_export import DEFAULT_OPSET

    parser.add_argument("checkpoint", metavar="CKPT", help="a handuq checkpoint (.ckpt)")
    parser.add_argument("out", metavar="OUT.onnx", help="the ONNX file to write")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset version")
    parser.add_argument(
        "--no-full-covariance",
        action="store_true",
        help="leave out the (B, 63, 63) cov_m2 output (per-joint blocks only)",
    )
    parser.add_argument(
        "--rtol",
        type=float,
        default=1e-4,
        help="allowed |onnx - torch| per output, relative to the output's largest magnitude",
    )


def run(args: argparse.Namespace) -> int:
    from handuq.onnx_export import export_onnx

    report = export_onnx(
        args.checkpoint,
        args.out,
        opset=args.opset,
        full_covariance=not args.no_full_covariance,
        rtol=args.rtol,
    )
    print(f"wrote {report.path} (opset {report.opset}); onnxruntime vs PyTorch, max |diff|:")
    for name in report.output_names:
        diff, scale = report.max_abs_diff[name], report.max_abs_value[name]
        print(f"  {name:15s} {diff:.3g}  (max |value| {scale:.3g})")
    return 0
