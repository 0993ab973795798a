"""Export a checkpoint with its uncertainty head to ONNX, verified by onnxruntime.

Example::

    from handuq.inference.onnx_export import export_onnx

    report = export_onnx("run/last.ckpt", "hand.onnx")
    report.max_abs_diff  # {"joints_m": 3e-8, ...}: onnxruntime vs PyTorch on the same input

The graph maps ``img (B, 3, S, S)`` float32 crops (ImageNet-normalised RGB, the model's crop
size ``S``; batch dynamic) to, in this order:

==================  ================  =========================================================
output              shape             meaning
==================  ================  =========================================================
``joints_m``        ``(B, 21, 3)``    MANO joints, model frame, metres (the Gaussian's mean)
``vertices_m``      ``(B, 778, 3)``   MANO vertices, model frame
``joint_cov_m2``    ``(B, 21, 3, 3)`` each joint's covariance block, m^2
``uncertainty_m2``  ``(B, 21)``       trace of each block (the paper's per-joint uncertainty)
``cov_m2``          ``(B, 63, 63)``   full joint-major covariance (``full_covariance=True``)
``joints_2d_crop``  ``(B, 21, 2)``    projected joints, crop widths from the crop centre
``cam``             ``(B, 3)``        weak-perspective ``(s, tx, ty)``
``cam_t_m``         ``(B, 3)``        crop camera translation (``joints_m + cam_t_m``: camera)
==================  ================  =========================================================

Cropping, left-hand mirroring and the full-image camera stay outside the graph
(:mod:`handuq.inference.images`). The exporter is ``torch.onnx.export(dynamo=True)``: the
TorchScript-based one cannot translate ``diag_embed`` or ``mT``. Its operator library is written
for opset 18 and converted up to torch's newest opset; an opset outside
:data:`SUPPORTED_OPSETS` (below 18 torch silently keeps 18) is refused, and the written graph's
opset is checked to be the one requested. ONNX has no triangular solve,
so the Full head's covariance ``(L L^T)^-1`` is computed in the graph by recursive block
inversion of ``L`` (:func:`tril_inverse_blocked`).

Verification: onnxruntime (CPU) and PyTorch run the same seeded input of ``verify_batch``
crops (a batch size other than the export's, so the dynamic axis is exercised). For each
output the largest absolute difference is reported, and the export fails with
:class:`OnnxMismatchError` (nothing written) if it exceeds ``atol + rtol * max|PyTorch|``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from torch.onnx._constants import ONNX_MAX_OPSET
from torch.onnx._internal.exporter._constants import TORCHLIB_OPSET

from handuq.errors import HandUQError, quiet_loggers
from handuq.uncertainty.linalg import tril_inverse_blocked

__all__ = [
    "DEFAULT_OPSET",
    "OUTPUT_NAMES",
    "OnnxExport",
    "OnnxMismatchError",
    "OnnxReport",
    "SUPPORTED_OPSETS",
    "export_onnx",
    "export_model",
    "run_onnx",
    "supported_opsets_text",
    "verify_onnx",
    "tril_inverse_blocked",
]

DEFAULT_OPSET = 18
# opsets the installed exporter writes as asked: its operator library's, up to torch's newest
SUPPORTED_OPSETS = range(TORCHLIB_OPSET, ONNX_MAX_OPSET + 1)
OUTPUT_NAMES = (
    "joints_m",
    "vertices_m",
    "joint_cov_m2",
    "uncertainty_m2",
    "cov_m2",
    "joints_2d_crop",
    "cam",
    "cam_t_m",
)
_EXPORT_BATCH = 2


class OnnxMismatchError(HandUQError):
    """onnxruntime's outputs differ from PyTorch's by more than the tolerance."""


@contextlib.contextmanager
def _kinematic_tree_as_constant(model: nn.Module) -> Iterator[None]:
    """Hand smplx's kinematic tree to the exporter as constants, then restore the buffer.

    smplx's ``batch_rigid_transform`` walks the tree by indexing a Python list with entries of
    the ``parents`` buffer; ``torch.export`` treats buffer values as unknown and refuses that
    data-dependent index. During export ``parents`` is a numpy array (same values), which the
    exporter reads as constants.
    """
    layers = [m for m in model.modules() if isinstance(m._buffers.get("parents"), Tensor)]
    saved = [layer._buffers.pop("parents") for layer in layers]
    try:
        for layer, parents in zip(layers, saved, strict=True):
            layer.parents = parents.cpu().numpy().copy()
        yield
    finally:
        for layer, parents in zip(layers, saved, strict=True):
            del layer.parents
            layer.register_buffer("parents", parents)


# the loggers of the exporter and its libraries: torch's ("torchvision is not installed"),
# onnx_ir's and onnxscript's ("Attribute type is ambiguous ...", on every export)
_EXPORTER_LOGGERS = ("torch.onnx", "onnx_ir", "onnxscript")


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's warnings and the log lines of :data:`_EXPORTER_LOGGERS` below
    ``ERROR``."""
    with quiet_loggers(_EXPORTER_LOGGERS, logging.ERROR), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


class OnnxExport(nn.Module):
    """The model as a function of tensors only: ``img`` -> the outputs of :data:`OUTPUT_NAMES`
    (without ``cov_m2`` when ``full_covariance`` is false)."""

    def __init__(self, model: nn.Module, full_covariance: bool = True) -> None:
        super().__init__()
        self.model = model
        self.full_covariance = full_covariance

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(n for n in OUTPUT_NAMES if self.full_covariance or n != "cov_m2")

    def forward(self, img: Tensor) -> tuple[Tensor, ...]:
        output = self.model(img)
        joint_cov, uncertainty, *cov = output.distribution.export_terms(self.full_covariance)
        return (
            output.joints_m,
            output.vertices_m,
            joint_cov,
            uncertainty,
            *cov,
            output.joints_2d_crop,
            output.cam,
            output.cam_t,
        )


@dataclass
class OnnxReport:
    """What :func:`export_onnx` wrote and how closely onnxruntime matched PyTorch."""

    path: Path
    output_names: tuple[str, ...]
    max_abs_diff: dict[str, float]
    max_abs_value: dict[str, float]
    atol: float
    rtol: float
    opset: int


def run_onnx(path: str | os.PathLike[str], img: np.ndarray) -> dict[str, np.ndarray]:
    """Run an exported graph with onnxruntime (CPU) on ``img (B, 3, S, S)`` float32."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(None, {"img": img.astype(np.float32)}), strict=True))


def verify_onnx(
    module: OnnxExport,
    path: str | os.PathLike[str],
    img: Tensor,
    atol: float = 0.0,
    rtol: float = 1e-4,
) -> tuple[dict[str, float], dict[str, float]]:
    """Compare onnxruntime on ``path`` with ``module`` on the same ``img (B, 3, S, S)``.

    Returns ``(max_abs_diff, max_abs_value)`` per output; raises :class:`OnnxMismatchError`
    when an output's shape differs or its ``max |diff| > atol + rtol * max |PyTorch|``.
    """
    path = Path(path)
    with torch.no_grad():
        expected = dict(zip(module.output_names, module(img), strict=True))
    got = run_onnx(path, img.numpy())
    diffs, scales, bad = {}, {}, []
    for name in module.output_names:
        reference = expected[name].double().numpy()
        if got[name].shape != reference.shape:
            bad.append(f"{name}: shape {got[name].shape} != {reference.shape}")
            continue
        diffs[name] = float(np.abs(got[name].astype(np.float64) - reference).max())
        scales[name] = float(np.abs(reference).max())
        if not diffs[name] <= atol + rtol * scales[name]:  # NaN fails too
            bad.append(
                f"{name}: max |diff| {diffs[name]:.3g} > {atol:g} + {rtol:g} * {scales[name]:.3g}"
            )
    if bad:
        raise OnnxMismatchError(
            f"{path.name}: onnxruntime disagrees with PyTorch: " + "; ".join(bad)
        )
    return diffs, scales


def export_model(
    model: nn.Module,
    out_path: str | os.PathLike[str],
    *,
    opset: int = DEFAULT_OPSET,
    full_covariance: bool = True,
    atol: float = 0.0,
    rtol: float = 1e-4,
    verify_batch: int = 3,
    seed: int = 0,
) -> OnnxReport:
    """Export ``model`` (a :class:`~handuq.models.HandPoseModel` with an uncertainty head),
    verify it (see the module docstring) and write ``out_path`` (plus ``out_path.data`` for
    graphs over 2 GB) only if it matches. ``opset`` must lie in :data:`SUPPORTED_OPSETS`."""
    if not model.predicts_uncertainty:
        raise ValueError("the model has no uncertainty head (deterministic): nothing to export")
    if opset not in SUPPORTED_OPSETS:
        raise ValueError(f"opset {opset}: {supported_opsets_text()}")
    module = OnnxExport(model.eval().float().cpu(), full_covariance=full_covariance)
    crop = int(model.config.crop_size)
    generator = torch.Generator().manual_seed(seed)
    example = torch.randn(_EXPORT_BATCH, 3, crop, crop, generator=generator)
    check = torch.randn(verify_batch, 3, crop, crop, generator=generator)
    batch = torch.export.Dim("batch", min=1)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out_path.name}.", dir=out_path.parent) as tmp:
        tmp_path = Path(tmp) / out_path.name
        with _quiet_exporter(), _kinematic_tree_as_constant(module), torch.no_grad():
            program = torch.onnx.export(
                module,
                (example,),
                dynamo=True,
                input_names=["img"],
                output_names=list(module.output_names),
                dynamic_shapes={"img": {0: batch}},
                opset_version=opset,
                verbose=False,
            )
        written = program.model.opset_imports.get("")
        if written != opset:
            raise HandUQError(f"{out_path.name}: the exporter wrote opset {written}, not {opset}")
        try:
            with _quiet_exporter():
                program.save(str(tmp_path))
        except OSError as error:  # a full disk: onnx's writer names no file
            problem = error.strerror or str(error)
            raise OSError(
                error.errno, f"cannot write the ONNX file ({problem})", str(out_path)
            ) from None
        diffs, scales = verify_onnx(module, tmp_path, check, atol, rtol)
        for produced in sorted(Path(tmp).iterdir()):  # the graph, and its .data if any
            os.replace(produced, out_path.parent / produced.name)
    return OnnxReport(out_path, module.output_names, diffs, scales, atol, rtol, opset)


def supported_opsets_text() -> str:
    """``"the installed torch exporter writes opsets 18 to 23"`` (:data:`SUPPORTED_OPSETS`)."""
    first, last = SUPPORTED_OPSETS[0], SUPPORTED_OPSETS[-1]
    return f"the installed torch exporter writes opsets {first} to {last}"


def export_onnx(
    checkpoint: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    opset: int = DEFAULT_OPSET,
    full_covariance: bool = True,
    atol: float = 0.0,
    rtol: float = 1e-4,
) -> OnnxReport:
    """Export a handuq checkpoint to ONNX (see :func:`export_model`); other files and
    deterministic heads raise :class:`~handuq.errors.InputError`
    (:func:`handuq.inference.loading.load_uncertainty_model`)."""
    from handuq.inference.loading import load_uncertainty_model

    model = load_uncertainty_model(checkpoint)
    return export_model(
        model, out_path, opset=opset, full_covariance=full_covariance, atol=atol, rtol=rtol
    )
