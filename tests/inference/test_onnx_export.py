"""ONNX export: onnxruntime agrees with PyTorch, the block triangular inverse, the command."""

import contextlib
import copy
import inspect
import io
import logging
import types

import numpy as np
import pytest
import torch

from handuq.cli import build_parser, main
from handuq.errors import HandUQError, InputError, report_error
from handuq.inference.onnx_export import (
    OUTPUT_NAMES,
    SUPPORTED_OPSETS,
    OnnxExport,
    OnnxMismatchError,
    _quiet_exporter,
    export_model,
    export_onnx,
    run_onnx,
    tril_inverse_blocked,
    verify_onnx,
)
from handuq.models import build_model, load_model, save_model_checkpoint
from handuq.uncertainty.heads import HEAD_KINDS, HEADS, recommended_kind


def _tiny(head, seed=0):
    torch.manual_seed(seed)
    model = build_model("tiny", head=head).eval()
    readout = model.uncertainty_head.readout
    with torch.no_grad():  # a shared W away from the identity: correlated joints
        if getattr(readout, "weight", None) is not None:
            readout.weight.add_(0.3 * torch.randn_like(readout.weight))
    return model


# not the default (18): the requested opset must reach the file
EXPORT_OPSET = 19


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The ``ours`` tiny checkpoint exported through the command line at ``EXPORT_OPSET``."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("onnx")
    checkpoint = folder / "tiny.ckpt"
    save_model_checkpoint(_tiny("ours"), checkpoint)
    out = folder / "tiny.onnx"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["export-onnx", str(checkpoint), str(out), "--opset", str(EXPORT_OPSET)]) == 0
    return checkpoint, out, printed.getvalue()


def test_the_file_has_the_requested_opset(exported):
    """Catches: the exporter's opset (18) written whatever ``--opset`` asked for."""
    import onnx

    _, out, printed = exported
    opsets = {entry.domain: entry.version for entry in onnx.load(str(out)).opset_import}
    assert opsets[""] == EXPORT_OPSET
    assert f"(opset {EXPORT_OPSET})" in printed.splitlines()[0]


def test_an_exporter_writing_another_opset_is_refused(tmp_path, monkeypatch):
    """An exporter that keeps its own opset (as torch does below 18). Catches: removing the
    check of the graph's opset, which then wrote opset 18 for a requested 19."""
    kept = types.SimpleNamespace(model=types.SimpleNamespace(opset_imports={"": 18}))
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: kept)
    with pytest.raises(HandUQError, match="wrote opset 18, not 19"):
        export_model(_tiny("ours"), tmp_path / "x.onnx", opset=19)
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_names_the_output(tmp_path, monkeypatch):
    """onnx's writer raises ENOSPC without a file name. Catches: the error line
    ``No space left on device`` naming no path."""
    import errno

    def save(path):
        raise OSError(errno.ENOSPC, "No space left on device")

    program = types.SimpleNamespace(model=types.SimpleNamespace(opset_imports={"": 19}), save=save)
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: program)
    with pytest.raises(OSError) as caught:
        export_model(_tiny("ours"), tmp_path / "x.onnx", opset=19)
    line = report_error(caught.value)
    assert line == f"{tmp_path / 'x.onnx'}: cannot write the ONNX file (No space left on device)"
    assert list(tmp_path.iterdir()) == []


def test_the_exporters_log_lines_are_silenced():
    """onnx_ir logs "Attribute type is ambiguous ..." on every export. Catches: only torch's
    logger quieted, the line printed before every export's report."""
    names = ("onnx_ir._convenience", "onnxscript.ir", "torch.onnx._internal")
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    for name in names:
        logging.getLogger(name).addHandler(handler)
    try:
        with _quiet_exporter():
            for name in names:
                logging.getLogger(name).warning("Attribute type is ambiguous")
    finally:
        for name in names:
            logging.getLogger(name).removeHandler(handler)
    assert records == []


def test_the_library_refuses_an_unsupported_opset(tmp_path):
    """Catches: opset 17 exported as 18 (torch only warns) through the Python API."""
    with pytest.raises(ValueError, match=f"opsets {SUPPORTED_OPSETS[0]} to"):
        export_model(_tiny("ours"), tmp_path / "x.onnx", opset=SUPPORTED_OPSETS[0] - 1)
    assert list(tmp_path.iterdir()) == []


def test_cli_wrote_a_graph_with_every_output(exported):
    import onnx

    _, out, printed = exported
    graph = onnx.load(str(out)).graph
    assert [o.name for o in graph.output] == list(OUTPUT_NAMES)
    assert [i.name for i in graph.input] == ["img"]
    assert not list(out.parent.glob(".tiny.onnx.*"))  # no temporary left behind
    for name in OUTPUT_NAMES:  # one line per output with its largest |onnx - torch|
        assert any(line.split()[:1] == [name] for line in printed.splitlines()), name


def test_onnxruntime_matches_pytorch_on_new_inputs(exported):
    """A batch size and input the export never saw; compared with the model's own outputs."""
    checkpoint, out, _ = exported
    model = load_model(checkpoint).eval()
    generator = torch.Generator().manual_seed(123)
    img = torch.randn(4, 3, model.crop_size, model.crop_size, generator=generator)
    got = run_onnx(out, img.numpy())
    with torch.no_grad():
        output = model(img)
        expected = {
            "joints_m": output.joints_m,
            "vertices_m": output.vertices_m,
            "joint_cov_m2": output.distribution.joint_covariance,
            "uncertainty_m2": output.distribution.uncertainty,
            "cov_m2": output.distribution.covariance,
            "joints_2d_crop": output.joints_2d_crop,
            "cam": output.cam,
            "cam_t_m": output.cam_t,
        }
    for name, reference in expected.items():
        reference = reference.double().numpy()
        assert got[name].shape == reference.shape, name
        scale = np.abs(reference).max()
        assert np.abs(got[name] - reference).max() <= 1e-4 * scale, name
    # the covariance really has cross-joint terms (the shared W), so they are compared too
    off_block = got["cov_m2"][:, :3, 3:]
    assert np.abs(off_block).max() > 1e-3 * np.abs(got["cov_m2"]).max()


def test_verification_fails_loudly_for_another_model(exported):
    checkpoint, out, _ = exported
    model = load_model(checkpoint).eval()
    changed = copy.deepcopy(model)
    with torch.no_grad():
        changed.uncertainty_head.readout.weight.mul_(1.01)  # covariance changes by about 2 %
    img = torch.randn(2, 3, model.crop_size, model.crop_size)
    verify_onnx(OnnxExport(model), out, img)  # the exported model itself passes
    with pytest.raises(OnnxMismatchError, match="cov_m2"):
        verify_onnx(OnnxExport(changed), out, img)


@pytest.mark.parametrize("d", [1, 2, 3, 7, 63, 64])
def test_tril_inverse_blocked_matches_triangular_solve(d):
    generator = torch.Generator().manual_seed(d)
    L = torch.tril(torch.randn(3, d, d, dtype=torch.float64, generator=generator)) * 0.3
    L.diagonal(dim1=-2, dim2=-1).copy_(
        torch.rand(3, d, dtype=torch.float64, generator=generator) + 0.5
    )
    eye = torch.eye(d, dtype=torch.float64)
    expected = torch.linalg.solve_triangular(L, eye, upper=False)
    torch.testing.assert_close(tril_inverse_blocked(L), expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(tril_inverse_blocked(L) @ L, eye.expand(3, d, d), rtol=0, atol=1e-10)


@pytest.mark.parametrize("head", [k for k in HEAD_KINDS if HEADS[k].predicts_uncertainty])
def test_exportable_covariance_of_every_head_equals_the_distribution(head):
    """Every registered head's covariance in exportable operations (no triangular solve), its
    readouts moved off their start (the tree's links and noise shapes start at zero)."""
    model = _tiny(head)
    with torch.no_grad():
        for param in model.uncertainty_head.readout.parameters():
            param.add_(0.05 * torch.randn_like(param))
    img = torch.randn(2, 3, model.crop_size, model.crop_size)
    with torch.no_grad():
        outputs = dict(zip(OnnxExport(model).output_names, OnnxExport(model)(img), strict=True))
        dist = model(img).distribution
        references = {"cov_m2": dist.covariance, "joint_cov_m2": dist.joint_covariance,
                      "uncertainty_m2": dist.uncertainty}  # fmt: skip
        for name, reference in references.items():
            scale = reference.abs().max()
            assert (outputs[name] - reference).abs().max() <= 1e-4 * scale, name


def test_the_recommended_head_exports_and_matches_onnxruntime(tmp_path):
    model = _tiny(recommended_kind())
    with torch.no_grad():  # links and noise shapes away from their zero start
        for param in model.uncertainty_head.readout.parameters():
            param.add_(0.05 * torch.randn_like(param))
    report = export_model(model, tmp_path / "recommended.onnx", full_covariance=True)
    for name in report.output_names:
        assert report.max_abs_diff[name] <= 1e-4 * report.max_abs_value[name], name


def test_deterministic_and_foreign_checkpoints_are_refused(tmp_path, capsys):
    deterministic = tmp_path / "det.ckpt"
    torch.manual_seed(0)
    save_model_checkpoint(build_model("tiny", head="deterministic"), deterministic)
    with pytest.raises(InputError, match="deterministic"):
        export_onnx(deterministic, tmp_path / "det.onnx")
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    assert main(["export-onnx", str(text), str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(text) in err[0]
    assert not list(tmp_path.glob("*.onnx"))


@pytest.mark.parametrize(
    ("flags", "full_covariance"),
    [([], True), (["--full-covariance"], True), (["--no-full-covariance"], False)],
)
def test_full_covariance_flag_matches_predict_and_infer(flags, full_covariance):
    """``--full-covariance`` as ``predict`` and ``infer`` spell it; ``cov_m2`` by default."""
    args = build_parser("export-onnx").parse_args(["export-onnx", "a.ckpt", "b.onnx", *flags])
    assert args.full_covariance is full_covariance


def test_export_functions_take_the_same_keyword_options():
    """Catches: ``export_onnx`` and ``export_model`` ordering their options differently."""
    options = ["opset", "full_covariance", "atol", "rtol"]
    for function in (export_onnx, export_model):
        parameters = inspect.signature(function).parameters
        keyword_only = [n for n, p in parameters.items() if p.kind is p.KEYWORD_ONLY]
        assert keyword_only[: len(options)] == options, function.__name__


@pytest.mark.slow
@pytest.mark.parametrize(
    "head",
    [k for k in HEAD_KINDS if HEADS[k].predicts_uncertainty and k != "ours"],  # fmt: skip
)
def test_other_heads_export(tmp_path, head):
    report = export_model(_tiny(head), tmp_path / f"{head}.onnx", full_covariance=head == "full")
    assert set(report.max_abs_diff) == set(report.output_names)
    for name in report.output_names:
        assert report.max_abs_diff[name] <= 1e-4 * report.max_abs_value[name]


@pytest.mark.slow
def test_mismatch_writes_nothing(tmp_path):
    with pytest.raises(OnnxMismatchError):
        export_model(_tiny("ours"), tmp_path / "never.onnx", rtol=-1.0)
    assert list(tmp_path.iterdir()) == []
