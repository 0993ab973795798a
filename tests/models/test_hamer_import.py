"""Import of HaMeR and paper-release checkpoints.

Release state dicts are built from the reference list of names and shapes
(``hamer_state_dict_shapes.json``); the key mapping in ``_to_release`` below is written out
independently of :mod:`handuq.models.hamer_import`.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from checkpoint_helpers import assert_same_outputs

from handuq.cli import main
from handuq.errors import InputError
from handuq.models import (
    CheckpointImportError,
    build_model,
    get_preset,
    import_checkpoint,
    load_model,
    save_model_checkpoint,
)
from handuq.models.hamer_import import expected_state_shapes, map_state_dict
from handuq.uncertainty.heads import HEAD_KINDS

# A copy of the project's shared reference list (HaMeR's and the paper's release checkpoints:
# every parameter's name and shape), kept beside the test so that it runs on any clone.
REFERENCE = Path(__file__).with_name("hamer_state_dict_shapes.json")
RELEASE_HEADS = {"diagonal": "diag", "full": "full", "ours": "ours", "ours_wo_linear": "ours"}
# the heads a HaMeR or release checkpoint can hold (the others are handuq's own)
RELEASE_KINDS = tuple(k for k in HEAD_KINDS if k == "deterministic" or k in RELEASE_HEADS)
MANO_BUFFERS = {"mano.shapedirs": (778, 3, 10), "mano.faces_tensor": (1538, 3)}


class FakeCfgNode(dict):
    """Stands for HaMeR's yacs config pickled into ``hyper_parameters``."""


def _reference():
    return json.loads(REFERENCE.read_text())


def _release_shapes(kind):
    """Names and shapes of a HaMeR (``deterministic``) or release checkpoint of ``kind``."""
    reference = _reference()
    shapes = dict(reference["hamer"])
    if kind != "deterministic":
        head = reference["uncertainty_heads"][RELEASE_HEADS[kind]]
        shapes.update(head)
        if kind == "ours_wo_linear":
            del shapes["out_layer_keypoints_3d.weight"]
    shapes.update(MANO_BUFFERS)
    shapes["initialized"] = ()
    return shapes


@pytest.mark.parametrize("kind", RELEASE_KINDS)
def test_release_names_and_shapes_map_completely(kind):
    source = {k: torch.empty(s, device="meta") for k, s in _release_shapes(kind).items()}
    state, discriminator, report = map_state_dict(source, get_preset("hamer"), path="x.ckpt")
    assert report.ok, report.format()
    assert report.source_head == report.head == kind
    expected = expected_state_shapes(get_preset("hamer"), kind)
    assert state.keys() == expected.keys()
    assert {k: tuple(v.shape) for k, v in state.items()} == {
        k: tuple(v.shape) for k, v in expected.items()
    }
    assert len(discriminator) == sum(k.startswith("discriminator.") for k in source)
    ignored = {k for keys in report.ignored.values() for k in keys}
    expected_ignored = {*MANO_BUFFERS, "initialized"}
    expected_ignored |= {k for k in source if k.startswith("uncertainty_head.init_")}
    assert ignored == expected_ignored
    backbone = sum(v.numel() for k, v in state.items() if k.startswith("backbone."))
    assert backbone == 630_912_000  # ViT-H/16 at 256 x 192


@pytest.mark.parametrize("head", ["diagonal", "full", "ours", "ours_wo_linear"])
def test_plain_hamer_takes_any_head_freshly_initialised(head):
    source = {k: torch.empty(s, device="meta") for k, s in _release_shapes("deterministic").items()}
    state, _, report = map_state_dict(source, get_preset("hamer"), head=head)
    assert report.ok and report.source_head == "deterministic" and report.head == head
    expected = expected_state_shapes(get_preset("hamer"), head)
    assert set(report.fresh) == {k for k in expected if k.startswith("uncertainty_head.")}
    assert set(state) | set(report.fresh) == set(expected)


def _to_release(model):
    """The model's tensors under HaMeR / release names, with MANO and bookkeeping extras."""
    release = {}
    for key, value in model.state_dict().items():
        if key.startswith("hand_layer."):
            continue
        for ours, theirs in (
            ("uncertainty_head.readout.weight", "out_layer_keypoints_3d.weight"),
            ("uncertainty_head.readout.precision_diag.", "uncertainty_head.dec3dkeypoint_diag."),
            ("uncertainty_head.readout.precision_offdiag.", "uncertainty_head.dec3dkeypoint_cov."),
        ):
            key = key.replace(ours, theirs)
        if key.startswith("uncertainty_head.readout.log_var."):
            layout = "dec3dkeypoint.0." if model.head_kind == "diagonal" else "dec3dkeypoint."
            key = key.replace("readout.log_var.", layout)
        release[key] = value.clone()
    if model.predicts_uncertainty:
        for name in ("init_hand_pose", "init_betas", "init_cam"):
            release[f"uncertainty_head.{name}"] = getattr(model.mano_head, name).clone()
    release.update({k: torch.zeros(s) for k, s in MANO_BUFFERS.items()})
    release["initialized"] = torch.tensor(False)
    release["discriminator.betas_out.weight"] = torch.randn(1, 5)
    return release


def _save_lightning(state, path):
    hyper = {"cfg": FakeCfgNode(MODEL={"IMAGE_SIZE": 256}), "path": Path("/data")}
    torch.save({"state_dict": state, "hyper_parameters": hyper, "epoch": 3}, path)


def _release_covariance(release, model, img):
    """The release's covariance from its own tensors (float64): diag: exp(a); full: the
    precision factor with diagonal 1/exp(a) and numpy's tril_indices(63, -1) below it;
    ours: W diag(exp(a)) W^T with W the out layer's weight."""
    with torch.no_grad():
        token = model.uncertainty_head.transformer(model.forward_features(img)).double()

    def linear(name):
        return token @ release[f"{name}.weight"].double().T + release[f"{name}.bias"].double()

    kind = model.head_kind
    if kind == "diagonal":
        return torch.diag_embed(linear("uncertainty_head.dec3dkeypoint.0").exp())
    if kind == "ours_wo_linear":
        return torch.diag_embed(linear("uncertainty_head.dec3dkeypoint").exp())
    if kind == "ours":
        w = release["out_layer_keypoints_3d.weight"].double()
        return w @ torch.diag_embed(linear("uncertainty_head.dec3dkeypoint").exp()) @ w.T
    rows, cols = np.tril_indices(63, -1)
    tril = torch.zeros(token.shape[0], 63, 63, dtype=torch.float64)
    tril[:, rows, cols] = linear("uncertainty_head.dec3dkeypoint_cov")
    tril[:, range(63), range(63)] = 1.0 / linear("uncertainty_head.dec3dkeypoint_diag").exp()
    return torch.linalg.inv(tril @ tril.transpose(1, 2))


@pytest.mark.parametrize("head", RELEASE_KINDS)
def test_release_import_round_trip_on_tiny(head, tmp_path, hand_layer, img):
    torch.manual_seed(5)
    original = build_model("tiny", head=head, hand_layer=hand_layer)
    with torch.no_grad():  # scale the readouts down so the full head is well conditioned
        for name, param in original.named_parameters():
            if "readout" in name:
                param.mul_(0.05)
    release = _to_release(original)
    src, out = tmp_path / "release.ckpt", tmp_path / "model.ckpt"
    _save_lightning(release, src)

    report = import_checkpoint(src, out, preset="tiny")
    assert report.ok and report.head == head and not report.fresh
    assert report.discriminator == ["discriminator.betas_out.weight"]
    saved = torch.load(out, weights_only=True)
    assert saved["handuq"]["model"] == {"preset": "tiny", "head": head, "mano": None}
    assert saved["discriminator_state_dict"].keys() == {"betas_out.weight"}
    loaded = load_model(out)
    assert loaded.head_kind == head
    out_loaded = assert_same_outputs(original, loaded, img)
    if head != "deterministic":
        expected = _release_covariance(release, loaded, img)
        got = out_loaded.distribution.covariance.double()
        torch.testing.assert_close(got, expected, rtol=2e-3, atol=1e-6)


def test_plain_hamer_import_adds_a_fresh_head_and_keeps_the_pose(tmp_path, hand_layer, img):
    torch.manual_seed(9)
    hamer = build_model("tiny", head="deterministic", hand_layer=hand_layer)
    src, out = tmp_path / "hamer.ckpt", tmp_path / "model.ckpt"
    _save_lightning(_to_release(hamer), src)
    report = import_checkpoint(src, out, preset="tiny", head="ours")
    assert report.ok and report.source_head == "deterministic" and report.head == "ours"
    assert "uncertainty_head.readout.weight" in report.fresh
    model = load_model(out).eval()
    with torch.no_grad():
        before, after = hamer.eval()(img), model(img)
    assert torch.equal(before.joints_m, after.joints_m)
    assert before.distribution is None and torch.isfinite(after.distribution.covariance).all()


def _tiny_release(tmp_path, hand_layer, head="ours"):
    torch.manual_seed(7)
    release = _to_release(build_model("tiny", head=head, hand_layer=hand_layer))
    src = tmp_path / f"hamer_{head}.ckpt"
    _save_lightning(release, src)
    return release, src


def test_strict_import_reports_missing_unexpected_and_mismatched(tmp_path, hand_layer):
    release, src = _tiny_release(tmp_path, hand_layer)
    del release["backbone.blocks.0.norm1.bias"]
    release["backbone.extra_token"] = torch.zeros(3)
    release["mano_head.decshape.weight"] = torch.zeros(11, 128)
    _save_lightning(release, src)
    out = tmp_path / "model.ckpt"
    with pytest.raises(CheckpointImportError) as caught:
        import_checkpoint(src, out, preset="tiny")
    report = caught.value.report
    assert report.missing == ["backbone.blocks.0.norm1.bias"]
    assert report.unexpected == ["backbone.extra_token"]
    assert report.mismatched == [
        ("mano_head.decshape.weight", "mano_head.decshape.weight", (11, 128), (10, 128))
    ]
    message = str(caught.value)
    assert "\n" not in message and str(src) in message
    for part in ("1 missing", "1 unexpected", "1 shape-mismatched", "[11, 128] vs [10, 128]"):
        assert part in message
    assert "MISSING: 1" in report.format() and not out.exists()

    relaxed = import_checkpoint(src, out, preset="tiny", strict=False)
    assert relaxed.missing == report.missing
    model = load_model(out)
    assert model.mano_head.decshape.weight.shape == (10, 128)


def test_import_command(tmp_path, hand_layer, capsys):
    _, src = _tiny_release(tmp_path, hand_layer, head="full")
    out = tmp_path / "imported.ckpt"
    assert main(["import-checkpoint", str(src), "--out", str(out), "--preset", "tiny"]) == 0
    assert "source head 'full' -> head 'full'" in capsys.readouterr().out
    assert load_model(out).head_kind == "full"


def test_strict_failure_through_the_command(tmp_path, hand_layer, capsys):
    release, src = _tiny_release(tmp_path, hand_layer)
    release["backbone.extra_token"] = torch.zeros(3)
    _save_lightning(release, src)
    args = ["import-checkpoint", str(src), "--out", str(tmp_path / "m.ckpt"), "--preset", "tiny"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "UNEXPECTED: 1\n    backbone.extra_token" in err
    assert err.strip().splitlines()[-1].startswith(f"handuq import-checkpoint: error: {src}:")
    assert main([*args, "--no-strict"]) == 0


def test_wrong_kind_is_refused_in_one_line(tmp_path, hand_layer, capsys):
    _, src = _tiny_release(tmp_path, hand_layer, head="ours")
    out = tmp_path / "m.ckpt"
    with pytest.raises(InputError, match="holds a 'ours' uncertainty head, cannot import it as"):
        import_checkpoint(src, out, preset="tiny", head="full")
    args = ["import-checkpoint", str(src), "--out", str(out), "--preset", "tiny", "--head", "full"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(src) in err and not out.exists()


def test_an_unknown_head_kind_is_refused_before_the_file_is_read(tmp_path, capsys):
    """The registry's one message, before a (possibly multi-GB) checkpoint is opened: the
    source here does not even exist."""
    src, out = tmp_path / "absent.ckpt", tmp_path / "m.ckpt"
    assert main(["import-checkpoint", str(src), "--out", str(out), "--head", "banana"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"unknown head kind 'banana'; valid: {HEAD_KINDS[0]}" in err
    assert not out.exists()


def test_a_handuq_checkpoint_is_not_imported_again(tmp_path, hand_layer):
    path = tmp_path / "model.ckpt"
    save_model_checkpoint(build_model("tiny", head="diagonal", hand_layer=hand_layer), path)
    with pytest.raises(InputError, match="is already a handuq checkpoint"):
        import_checkpoint(path, tmp_path / "again.ckpt", preset="tiny")
    assert not (tmp_path / "again.ckpt").exists()


@pytest.mark.slow
def test_full_size_release_round_trip(tmp_path):
    """Opt-in (``-m slow``): the ``hamer`` preset from random release-shaped tensors."""
    generator = torch.Generator().manual_seed(8)
    release = {
        k: torch.randn(s, generator=generator) * 0.02 for k, s in _release_shapes("ours").items()
    }
    release["initialized"] = torch.tensor(False)
    src, out = tmp_path / "hamer_ours.ckpt", tmp_path / "model.ckpt"
    _save_lightning(release, src)
    report = import_checkpoint(src, out)
    assert report.ok and report.head == "ours"
    del release
    os.remove(src)
    model = load_model(out).eval()
    for key in ("backbone.blocks.31.mlp.fc2.weight", "uncertainty_head.readout.weight"):
        assert torch.equal(
            model.state_dict()[key], torch.load(out, mmap=True)["state_dict"]["model." + key]
        )
    with torch.no_grad():
        output = model(torch.randn(1, 3, 256, 256, generator=generator))
    assert torch.isfinite(output.joints_m).all()
    assert torch.isfinite(output.distribution.covariance).all()
