"""handuq's checkpoint format: save / load, the format check, and fitting tensors to a model."""

from pathlib import Path

import pytest
import torch
from checkpoint_helpers import assert_same_outputs

from handuq.errors import InputError
from handuq.models import build_model, load_model, save_model_checkpoint
from handuq.models.checkpoint import (
    checkpoint_model_spec,
    init_from_checkpoint,
    read_handuq_checkpoint,
)


class FakeCfgNode(dict):
    """Stands for HaMeR's yacs config pickled into ``hyper_parameters``."""


def test_save_load_round_trip_gives_identical_outputs(tmp_path, hand_layer, img):
    torch.manual_seed(6)
    model = build_model("tiny", head="ours", hand_layer=hand_layer)
    path = tmp_path / "run" / "model.ckpt"
    save_model_checkpoint(model, path, config={"lr": 1e-6})
    saved = torch.load(path, weights_only=True)
    assert saved["handuq"]["format_version"] == 1
    assert saved["handuq"]["config"] == {"lr": 1e-6}
    assert saved["handuq"]["model"] == checkpoint_model_spec(path)
    assert checkpoint_model_spec(path)["preset"] == "tiny"
    assert all(k.startswith("model.") for k in saved["state_dict"])
    assert not any(k.startswith("model.hand_layer.") for k in saved["state_dict"])
    assert_same_outputs(model, load_model(path), img)
    assert [p.name for p in path.parent.iterdir()] == ["model.ckpt"]  # no temporary left


def test_the_same_model_saves_to_the_same_bytes(tmp_path, hand_layer):
    """Two saves of one model, under different names and temporary files, are byte-identical
    (a re-export reproduces the shipped file's sha256)."""
    torch.manual_seed(6)
    model = build_model("tiny", head="diagonal", hand_layer=hand_layer)
    first, second = tmp_path / "a" / "model.ckpt", tmp_path / "b" / "other.ckpt"
    save_model_checkpoint(model, first)
    save_model_checkpoint(model, second)
    assert first.read_bytes() == second.read_bytes()


def test_foreign_files_are_refused_by_name(tmp_path, hand_layer):
    hamer = tmp_path / "hamer.ckpt"
    hyper = {"cfg": FakeCfgNode(MODEL={"IMAGE_SIZE": 256}), "path": Path("/data")}
    torch.save({"state_dict": {"backbone.w": torch.zeros(2)}, "hyper_parameters": hyper}, hamer)
    for read in (load_model, checkpoint_model_spec, read_handuq_checkpoint):
        with pytest.raises(InputError, match="not a handuq checkpoint.*import-check") as caught:
            read(hamer)
        assert str(hamer) in str(caught.value)
    with pytest.raises(InputError, match=f"{hamer}: not a handuq checkpoint.*; cannot resume"):
        read_handuq_checkpoint(hamer, hint="cannot resume from it")
    path = tmp_path / "model.ckpt"
    save_model_checkpoint(build_model("tiny", head="diagonal", hand_layer=hand_layer), path)
    checkpoint = torch.load(path, weights_only=True)
    checkpoint["handuq"]["format_version"] = 2
    torch.save(checkpoint, path)
    for read in (load_model, checkpoint_model_spec):
        with pytest.raises(InputError, match="format_version 2, expected 1"):
            read(path)
    with pytest.raises(InputError, match="missing.ckpt: file not found"):
        load_model(tmp_path / "missing.ckpt")
    (tmp_path / "junk.ckpt").write_text("not a checkpoint")
    with pytest.raises(InputError, match="not a readable torch checkpoint"):
        load_model(tmp_path / "junk.ckpt")


def test_tensors_that_do_not_fit_are_listed(tmp_path, hand_layer):
    path = tmp_path / "model.ckpt"
    save_model_checkpoint(build_model("tiny", head="diagonal", hand_layer=hand_layer), path)
    checkpoint = torch.load(path, weights_only=True)
    state = checkpoint["state_dict"]
    del state["model.mano_head.decshape.bias"]
    state["model.backbone.extra"] = torch.zeros(3)
    state["model.mano_head.decshape.weight"] = torch.zeros(11, 128)
    torch.save(checkpoint, path)
    with pytest.raises(InputError) as caught:
        load_model(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: tensors do not fit a tiny/diagonal model: ")
    for part in (
        "1 missing: mano_head.decshape.bias",
        "1 unexpected: backbone.extra",
        "1 shape-mismatched: mano_head.decshape.weight [11, 128] vs [10, 128]",
    ):
        assert part in message
    checkpoint["state_dict"] = {}
    torch.save(checkpoint, path)
    with pytest.raises(InputError, match="holds no model weights"):
        load_model(path)


def test_init_from_checkpoint_copies_weights_and_rejects_another_preset(tmp_path):
    source = build_model("tiny", head="deterministic")
    save_model_checkpoint(source, tmp_path / "init.ckpt")
    target = build_model("tiny", head="ours")
    missing = init_from_checkpoint(target, tmp_path / "init.ckpt")
    assert missing and all(k.startswith("uncertainty_head.") for k in missing)
    for name, value in source.state_dict().items():
        if not name.startswith(("uncertainty_head.", "hand_layer.")):
            assert torch.equal(target.state_dict()[name], value), name
    with pytest.raises(InputError, match="tensors do not fit a small/ours model: .*mismatched"
                       r".*; it holds a tiny model \(model.preset=tiny\)$"):  # fmt: skip
        init_from_checkpoint(build_model("small", head="ours"), tmp_path / "init.ckpt")
