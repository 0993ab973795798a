"""``handuq export-onnx``: a checkpoint with its uncertainty head as an ONNX graph.

Example::

    handuq export-onnx run/last.ckpt hand.onnx

The graph (inputs and outputs in ``docs/predict.md``) is checked by onnxruntime against
PyTorch on the same input before it is written; the largest difference per output is printed.
An opset the installed exporter does not write, a negative tolerance, an output path that is a
folder or cannot be written are refused (one line, exit code 2) before the checkpoint is read.
"""

from __future__ import annotations

import argparse

from handuq.commands.arguments import options_of
from handuq.errors import HandUQError

HELP = "export a checkpoint with its uncertainty head to ONNX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from handuq.inference.onnx_export import DEFAULT_OPSET

    parser.add_argument("checkpoint", metavar="CKPT", help="a handuq checkpoint (.ckpt)")
    parser.add_argument("out", metavar="OUT.onnx", help="the ONNX file to write")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset version")
    parser.add_argument(
        "--full-covariance",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the (B, 63, 63) cov_m2 output (default); --no-full-covariance leaves it "
        "out (per-joint blocks only)",
    )
    parser.add_argument(
        "--rtol",
        type=float,
        default=1e-4,
        help="allowed |onnx - torch| per output, relative to the output's largest magnitude",
    )
    parser.add_argument(
        "--atol", type=float, default=0.0, help="allowed |onnx - torch| per output, absolute"
    )


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse, in one line naming the argument, what would fail only after the export."""
    from handuq.fileio import check_writable_file
    from handuq.inference.onnx_export import SUPPORTED_OPSETS, supported_opsets_text

    if args.opset not in SUPPORTED_OPSETS:
        raise HandUQError(f"--opset {args.opset}: {supported_opsets_text()}")
    for flag, value in (("--rtol", args.rtol), ("--atol", args.atol)):
        if not value >= 0:  # NaN too
            raise HandUQError(f"{flag} {value:g}: must be a number >= 0")
    check_writable_file(args.out)


def run(args: argparse.Namespace) -> int:
    from handuq.inference.onnx_export import export_onnx

    _check_arguments(args)
    options = options_of(args, "opset", "full_covariance", "atol", "rtol")
    report = export_onnx(args.checkpoint, args.out, **options)
    print(f"wrote {report.path} (opset {report.opset}); onnxruntime vs PyTorch, max |diff|:")
    for name in report.output_names:
        diff, scale = report.max_abs_diff[name], report.max_abs_value[name]
        print(f"  {name:15s} {diff:.3g}  (max |value| {scale:.3g})")
    return 0
