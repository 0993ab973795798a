"""Run config: presets, YAML round trip, overrides and their errors."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from handuq.errors import InputError
from handuq.training.config import (
    TRAINING_PRESETS,
    DatasetConfig,
    config_from_dict,
    config_to_dict,
    from_format_1,
    load_config,
    preset_config,
    save_config,
)


@pytest.mark.parametrize("name", sorted(TRAINING_PRESETS))
def test_yaml_round_trip_of_every_preset(tmp_path, name):
    config = preset_config(name)
    save_config(config, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == config
    # the file is plain YAML (no python tags), readable by any tool
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["preset"] == name


def test_paper_preset_is_the_papers_recipe():
    paper = preset_config("paper")
    assert paper.optim.lr == 1e-6
    assert paper.optim.weight_decay == 1e-4
    assert paper.optim.betas == (0.9, 0.999)
    assert paper.data.batch_size == 64
    assert paper.trainer.max_steps == 550_000
    assert paper.loss.num_samples == 25
    assert paper.model.preset == "hamer"
    assert paper.loss.lambda_nll == 5e-4 and paper.loss.lambda_mse == 5e-4
    weights = (
        paper.loss.keypoints_3d,
        paper.loss.keypoints_2d,
        paper.loss.global_orient,
        paper.loss.hand_pose,
        paper.loss.betas,
    )
    assert weights == (0.05, 0.01, 0.001, 0.001, 0.0005)


def test_partial_yaml_updates_its_preset(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(
        "preset: paper\n"
        "model: {init_checkpoint: hamer.ckpt}\n"
        "data:\n  train: [{kind: hamer_tar, root: /data/freihand-train}]\n"
    )
    config = load_config(path)
    expected = preset_config("paper")
    expected.model.init_checkpoint = "hamer.ckpt"
    expected.data.train = [DatasetConfig(kind="hamer_tar", root="/data/freihand-train")]
    assert config == expected


def test_labels_as_they_are_need_labels_outside_the_camera_frame(tmp_path):
    """The ``paper`` preset compares the release's way (``loss.uncertainty_target: none``); on
    FreiHAND's camera-frame joints that would train every variance on the camera translation.
    Refused in one line naming the file and the dataset; ``centroid`` accepts it. Catches the
    check dropped."""
    path = tmp_path / "run.yaml"
    path.write_text("preset: paper\ndata:\n  train: [{kind: freihand, root: /data/frei}]\n")
    with pytest.raises(InputError) as info:
        load_config(path)
    assert str(info.value) == (
        f"{path}: loss.uncertainty_target: none compares the prediction (MANO's frame) with the "
        "labels as they are, but data.train.0 (freihand) labels joints in the camera frame: "
        "every residual would hold the camera translation; use centroid"
    )
    config = load_config(path, ["loss.uncertainty_target=centroid"])
    assert config.data.train[0].kind == "freihand"


def test_overrides_are_typed_and_dotted(tmp_path):
    config = load_config(
        None,
        [
            "optim.lr=1e-5",  # YAML 1.1 reads this as a string; the field type makes it a float
            "optim.betas=[0.8, 0.95]",
            "trainer.deterministic=true",
            "trainer.max_steps=7",
            "data.train.0.root=/tmp/a",
            "data.train.1.kind=ho3d",
            "data.train.1.root=/tmp/b",
            "data.max_val_samples=null",
            "model.mano=none",
        ],
    )
    assert config.optim.lr == 1e-5 and isinstance(config.optim.lr, float)
    assert config.optim.betas == (0.8, 0.95)
    assert config.trainer.deterministic is True
    assert config.trainer.max_steps == 7
    assert config.data.train == [
        DatasetConfig(root="/tmp/a"),
        DatasetConfig(kind="ho3d", root="/tmp/b"),
    ]
    assert config.model.mano is None


def test_override_beats_file_and_preset_flag_beats_file(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("preset: small\noptim: {lr: 0.5}\n")
    assert load_config(path, ["optim.lr=0.25"]).optim.lr == 0.25
    assert load_config(path, preset="tiny").model.preset == "tiny"
    assert load_config(path, ["preset=tiny"]).preset == "tiny"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.learning_rate=1", "unknown key 'learning_rate'"),
        ("trainer.max_steps=abc", "trainer.max_steps: expected int"),
        ("trainer.deterministic=maybe", "trainer.deterministic: expected true or false"),
        ("data.train.5.root=x", "no list item '5'"),
        ("data.train.0.kind=coco", "unknown dataset kind 'coco'"),
        ("trainer.devices=3", "divisible by devices x num_nodes"),
        ("optim.lr", "key=value"),
        ("preset=huge", "unknown training preset 'huge'; valid: tiny, small, paper, pretrain"),
    ],
)
def test_bad_overrides_raise_input_error_naming_the_key(override, message):
    with pytest.raises(InputError, match=message):
        load_config(None, [override])


def test_a_bad_value_is_shown_in_a_few_characters():
    """A 10,000-item list where two numbers belong: the message shows its start, not the
    whole value (a value built from YAML aliases printed 1.4 GB). Catches ``{value!r}``."""
    big = "[" + ", ".join(["[1, 2, 3, 4, 5, 6, 7, 8]"] * 10_000) + "]"
    with pytest.raises(InputError) as info:
        load_config(None, [f"optim.betas={big}"])
    message = str(info.value)
    assert message.startswith("override 'optim.betas=[[1, 2, 3, 4, 5,")
    assert "expected 2 values, got [[1, 2, 3, 4, 5, 6, ...], " in message
    assert len(message) < 2000


def test_unknown_key_in_file_names_the_file(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("optim: {lrr: 1}\n")
    with pytest.raises(InputError) as info:
        load_config(path)
    assert str(path) in str(info.value) and "optim.lrr" in str(info.value)


def test_config_dict_is_plain_and_resolves_back():
    config = preset_config("small")
    values = config_to_dict(config)
    assert values["optim"]["betas"] == [0.9, 0.999]
    assert config_from_dict(values) == config
    assert config_from_dict({}) == preset_config("tiny")  # the default preset


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.head=banana", "model.head: unknown head kind 'banana'; valid: deterministic,"),
        ("model.preset=banana", "model.preset: unknown model preset 'banana'; valid: hamer,"),
        ("optim.lr=nan", "optim.lr must be a finite number > 0, got nan"),
        ("optim.lr=inf", "optim.lr must be a finite number > 0, got inf"),
        ("optim.lr=0", "optim.lr must be a finite number > 0, got 0.0"),
        ("optim.lr=-1e-4", "optim.lr must be a finite number > 0, got -0.0001"),
        ("optim.weight_decay=-1", "optim.weight_decay must be a finite number >= 0, got -1.0"),
        ("optim.weight_decay=nan", "optim.weight_decay must be a finite number >= 0, got nan"),
        ("optim.grad_clip=-1", "optim.grad_clip must be a finite number >= 0, got -1.0"),
        ("optim.grad_clip=inf", "optim.grad_clip must be a finite number >= 0, got inf"),
        ("optim.betas=[0.9, 1.0]", "optim.betas.1 must be in [0, 1), got 1.0"),
        ("loss.keypoints_3d=nan", "loss.keypoints_3d must be a finite number >= 0, got nan"),
        ("loss.lambda_nll=inf", "loss.lambda_nll must be a finite number >= 0, got inf"),
        ("loss.adversarial=-1", "loss.adversarial must be a finite number >= 0, got -1.0"),
        ("loss.mse=exact", "loss.mse: unknown MSE estimator 'exact'; valid: mc, closed_form"),
        ("loss.nll=mc", "loss.nll: unknown NLL 'mc'; valid: paper, exact"),
        ("trainer.precision=bogus", "trainer.precision: unknown precision 'bogus'; valid: auto,"),
        ("trainer.accelerator=tpu9", "trainer.accelerator: unknown accelerator 'tpu9'; valid:"),
        ("trainer.strategy=ddpp", "trainer.strategy: unknown strategy 'ddpp'; valid: auto, ddp,"),
        ("trainer.seed=-1", "trainer.seed must be in [0, 4294967295], got -1"),
        ("data.num_workers=-1", "data.num_workers must be in [0, 2147483647], got -1"),
        ("data.train.0.weight=nan", "data.train.0.weight must be a finite number > 0, got nan"),
        ("data.train.0.subset=0", "data.train.0.subset must be in [1, 2147483647] or null"),
        ("data.max_val_samples=0", "data.max_val_samples must be in [1, 2147483647] or null"),
        (
            "data.batch_size=100000000000000000000",
            "data.batch_size must be in [1, 2147483647], got 100000000000000000000",
        ),
        (
            "trainer.max_steps=2147483648",
            "trainer.max_steps must be in [1, 2147483647], got 2147483648",
        ),
        ("loss.num_samples=0", "loss.num_samples must be in [1, 10000], got 0"),
        ("loss.nll=bogus", "loss.nll: unknown NLL 'bogus'; valid: paper, exact, release"),
        (
            "loss.uncertainty_target=wrist",
            "loss.uncertainty_target: unknown uncertainty target 'wrist'; valid: centroid, none",
        ),
        (
            "loss.discriminator_norm=mean",
            "loss.discriminator_norm: unknown discriminator normalisation 'mean'; valid: real, "
            "batch",
        ),
    ],
)
def test_values_training_would_refuse_raise_input_error_naming_the_override(override, message):
    """Each bad value is refused at load with one line: the override, the key, what is valid.

    Catches any one check dropped from ``_validate`` (the value then loads, and training
    fails later or, for ``optim.lr=inf``, writes non-finite checkpoints) and an error that
    names the file instead of the override.
    """
    with pytest.raises(InputError) as info:
        load_config(None, [override])
    assert str(info.value).startswith(f"override {override!r}: {message}")


def test_a_bad_value_names_the_file_unless_an_override_set_it(tmp_path):
    """A file's bad value names the file; an override of that key (or of a key of the same
    check, such as ``trainer.devices`` for the batch) is named instead, and an override that
    fixes the value wins.

    Catches errors naming the file for an override's value (or the reverse).
    """
    path = tmp_path / "run.yaml"
    path.write_text("optim: {lr: .nan}\ndata: {batch_size: 6}\n")
    with pytest.raises(InputError) as info:
        load_config(path, ["optim.weight_decay=0"])
    assert str(info.value) == f"{path}: optim.lr must be a finite number > 0, got nan"
    with pytest.raises(InputError, match=r"^override 'trainer.devices=4': data.batch_size \(6\)"):
        load_config(path, ["optim.lr=1e-3", "trainer.devices=4"])
    assert load_config(path, ["optim.lr=1e-3"]).optim.lr == 1e-3


def test_format_1_configs_hold_num_samples_in_the_loss_section(tmp_path):
    """A format 1 config (``model.num_samples``) reads as ``loss.num_samples``, from a file,
    from a dict and from the committed pre-training run; a dict without the key is unchanged."""
    old = {"preset": "tiny", "model": {"head": "ours", "num_samples": 3}}
    assert from_format_1(old) == {"preset": "tiny", "model": {"head": "ours"},
                                  "loss": {"num_samples": 3}}  # fmt: skip
    assert old["model"]["num_samples"] == 3  # the argument is not changed
    new = {"model": {"head": "ours"}, "loss": {"num_samples": 5}}
    assert from_format_1(new) is new
    assert config_from_dict(old).loss.num_samples == 3
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(old))
    assert load_config(path).loss.num_samples == 3
    assert load_config(path, ["loss.num_samples=7"]).loss.num_samples == 7


def test_a_saved_config_with_a_preset_label_of_its_own_loads(tmp_path):
    """The demo labels its fine-tunes ``preset: demo-quick``; a demo stopped after a
    variant's first checkpoint could not resume (``unknown training preset 'demo-quick'``).
    Catches a complete config resolved over its preset's name; a partial one still names it."""
    config = dataclasses.replace(load_config(None, ["optim.lr=3e-4"]), preset="demo-quick")
    save_config(config, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == config
    (tmp_path / "partial.yaml").write_text("preset: demo-quick\noptim: {lr: 1.0e-4}\n")
    with pytest.raises(InputError, match="unknown training preset 'demo-quick'"):
        load_config(tmp_path / "partial.yaml")


def test_the_release_nll_needs_a_head_of_the_release():
    """``loss.nll: release`` with a head the release has not (``low_rank``) is refused at load,
    naming the heads it has. Catches the check dropped (the run then fails at its first step)."""
    with pytest.raises(InputError) as info:
        load_config(None, ["loss.nll=release", "model.head=low_rank"])
    assert str(info.value) == (
        "override 'model.head=low_rank': loss.nll: release needs a head of the paper's release "
        "(deterministic, diagonal, full, ours, ours_wo_linear), not 'low_rank'"
    )
    assert load_config(None, ["loss.nll=release", "model.head=full"]).loss.nll == "release"


def test_a_new_run_gets_the_recommended_head_unless_its_preset_says_otherwise():
    from handuq.uncertainty.heads import recommended_kind

    assert recommended_kind() == "kinematic_tree"
    for name in ("tiny", "small"):
        assert preset_config(name).model.head == recommended_kind(), name
    assert preset_config("paper").model.head == "ours"  # the paper's recipe trains its head


def test_the_strategies_accepted_without_lightning_are_lightnings_own():
    from lightning.pytorch.strategies import StrategyRegistry

    from handuq.training.config import COMMON_STRATEGIES

    assert set(COMMON_STRATEGIES) <= {"auto", *StrategyRegistry.available_strategies()}
