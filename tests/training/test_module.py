"""The LightningModule in-process: optimiser coverage, the NaN stop, checkpoints, learning."""

from __future__ import annotations

import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset
from training_helpers import global_step, model_weights

from handuq.cli import main
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.evaluation.pose import pose_metrics
from handuq.models import build_model, load_model
from handuq.training.config import config_to_dict, load_config
from handuq.training.datamodule import HandDataModule
from handuq.training.module import HandPoseLightning, NonFiniteLossError
from handuq.training.run import train
from handuq.uncertainty.heads import HEAD_KINDS


def _optimised(module: HandPoseLightning) -> set[int]:
    optimiser = module.configure_optimizers()
    return {id(p) for group in optimiser.param_groups for p in group["params"]}


@pytest.mark.parametrize("head", HEAD_KINDS)
def test_optimiser_holds_every_trainable_parameter(head):
    config = load_config(None, [f"model.head={head}"])
    model = build_model("tiny", head=head)
    module = HandPoseLightning(model, config)
    trainable = {id(p) for p in module.parameters() if p.requires_grad}
    assert _optimised(module) == trainable
    # the paper's release left these out: the uncertainty readouts and the shared W
    head_params = {
        id(p) for n, p in module.named_parameters() if n.startswith("model.uncertainty_head.")
    }
    if head != "deterministic":
        assert head_params and head_params <= _optimised(module)
    if head == "ours":
        weights = [
            p for n, p in module.named_parameters() if n.endswith(".weight") and p.shape == (63, 63)
        ]
        assert weights and all(id(p) in _optimised(module) for p in weights)


def test_optimiser_includes_the_discriminator_when_adversarial():
    config = load_config(None, ["loss.adversarial=0.0005"])
    module = HandPoseLightning(build_model("tiny", head="diagonal"), config)
    disc = {id(p) for p in module.discriminator.parameters()}
    assert disc and disc <= _optimised(module)
    optimiser = module.configure_optimizers()
    group = optimiser.param_groups[0]
    assert (group["lr"], group["weight_decay"], group["betas"]) == (
        config.optim.lr,
        config.optim.weight_decay,
        config.optim.betas,
    )


def test_the_uncertainty_head_learns_at_its_scaled_rate():
    config = load_config(None, ["optim.lr=1e-3", "optim.head_lr_scale=10"])
    module = HandPoseLightning(build_model("tiny", head="ours"), config)
    rest, head = module.configure_optimizers().param_groups
    in_head = {id(p) for p in module.model.uncertainty_head.parameters()}
    assert {id(p) for p in head["params"]} == in_head
    assert not in_head & {id(p) for p in rest["params"]}
    assert (rest["lr"], head["lr"]) == pytest.approx((1e-3, 1e-2))


@pytest.mark.parametrize("start", ["fresh", "pose_decoder"])
def test_the_uncertainty_decoder_starts_as_configured(synth_root, tmp_path, start):
    """From a deterministic checkpoint (no uncertainty decoder), ``pose_decoder`` starts the
    uncertainty decoder as a copy of the loaded pose decoder, ``fresh`` leaves it random."""
    from handuq.models import save_model_checkpoint

    init = tmp_path / "deterministic.ckpt"
    save_model_checkpoint(build_model("tiny", head="deterministic"), init)
    seen = {}

    class Look(pl.Callback):
        def on_fit_start(self, trainer, pl_module):  # noqa: ANN001
            model = pl_module.model
            pose = model.mano_head.transformer.state_dict()
            seen["copied"] = all(
                torch.equal(value, pose[key])
                for key, value in model.uncertainty_head.transformer.state_dict().items()
            )

    config = load_config(None, [f"data.train.0.root={synth_root}", "model.head=diagonal",
                                f"model.init_checkpoint={init}",
                                f"model.uncertainty_init={start}", "trainer.max_steps=1",
                                "data.batch_size=2", "trainer.progress_bar=false"])  # fmt: skip
    train(config, tmp_path / "run", callbacks=[Look()])
    assert seen["copied"] == (start == "pose_decoder")


def test_a_checkpoints_own_uncertainty_decoder_is_kept(tmp_path):
    from handuq.models import save_model_checkpoint
    from handuq.models.checkpoint import init_from_checkpoint
    from handuq.training.run import start_uncertainty_decoder_from_pose_decoder

    trained = build_model("tiny", head="diagonal")
    save_model_checkpoint(trained, tmp_path / "diagonal.ckpt")
    model = build_model("tiny", head="diagonal")
    missing = init_from_checkpoint(model, tmp_path / "diagonal.ckpt")
    assert not start_uncertainty_decoder_from_pose_decoder(model, missing)
    for key, value in trained.uncertainty_head.state_dict().items():
        torch.testing.assert_close(model.uncertainty_head.state_dict()[key], value)


class _NaNFromSecondPass(Dataset):
    """The wrapped set, with NaN images from the second pass over it on."""

    def __init__(self, dataset: HandDataset) -> None:
        self.dataset = dataset
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        sample = self.dataset[i]
        if self.epoch >= 1:
            sample["img"] = torch.full_like(sample["img"], float("nan"))
        return sample


def _tiny_config(root, *extra: str):
    return load_config(
        None,
        [
            f"data.train.0.root={root}",
            "data.batch_size=4",
            "trainer.accelerator=cpu",
            "trainer.progress_bar=false",
            "loss.num_samples=4",
            *extra,
        ],
    )


def test_non_finite_loss_stops_with_a_message_and_keeps_the_last_good_checkpoint(
    synth_root, tmp_path
):
    config = _tiny_config(synth_root, "trainer.max_steps=6", "trainer.checkpoint_every_steps=1")
    train_set = _NaNFromSecondPass(
        HandDataset(FreiHAND(synth_root, subset=8), crop_size=128, train=True)
    )
    data = HandDataModule(train_set, None, batch_size=4, val_batch_size=4, max_steps=6)
    # 8 items, 4 per step: steps 0 and 1 are the first pass, step 2 reads NaN images
    with pytest.raises(NonFiniteLossError, match="non-finite training loss at step 2") as info:
        train(config, tmp_path / "run", datamodule=data)
    assert "last checkpoint" in str(info.value)
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert global_step(last) == 2
    weights = model_weights(last)
    assert all(torch.isfinite(v).all() for v in weights.values())
    step_2 = model_weights(tmp_path / "run" / "checkpoints" / "step-000002.ckpt")
    assert all(torch.equal(weights[k], step_2[k]) for k in weights)


def test_checkpoint_loads_as_a_model_and_carries_the_resolved_config(synth_root, tmp_path):
    config = _tiny_config(
        synth_root,
        "data.train.0.subset=8",
        "trainer.max_steps=2",
        "trainer.log_every_steps=1",
        "model.head=full",
    )
    last = train(config, tmp_path / "run")
    checkpoint = torch.load(last, map_location="cpu", weights_only=False)
    assert checkpoint["handuq"]["config"] == config_to_dict(config)
    assert checkpoint["handuq"]["model"]["head"] == "full"
    model = load_model(last)
    assert model.head_kind == "full" and model.preset == "tiny"
    saved = model_weights(last)
    for name, value in model.state_dict().items():
        if f"model.{name}" in saved:
            assert torch.equal(value, saved[f"model.{name}"])
    assert load_config(tmp_path / "run" / "config.yaml") == config
    assert (tmp_path / "run" / "csv" / "version_0" / "metrics.csv").is_file()
    assert list((tmp_path / "run" / "tensorboard" / "version_0").glob("events.out.tfevents.*"))


def _predict(model, dataset) -> np.ndarray:
    model.eval()
    with torch.no_grad():
        return np.concatenate(
            [model(b["img"]).joints_m.double().numpy() for b in DataLoader(dataset, batch_size=16)]
        )


def test_tiny_preset_learns_on_synthetic_data(synth_root, tmp_path):
    """PA-MPJPE on its 16 training renders after 250 steps (about a minute on one core) is at
    most half that of always predicting the mean training pose."""
    torch.set_num_threads(1)
    config = _tiny_config(
        synth_root,
        "data.train.0.subset=16",
        "data.batch_size=8",
        "data.augment=false",
        "optim.lr=3e-4",
        "trainer.max_steps=250",
        "trainer.checkpoint_every_steps=250",
    )
    model = load_model(train(config, tmp_path / "run"))
    source = FreiHAND(synth_root, subset=16)
    gt = np.stack([s.joints_m for s in source])
    mean_pose = (gt - gt[:, :1]).mean(axis=0)
    baseline = pose_metrics(gt, np.broadcast_to(mean_pose, gt.shape))["metrics"]
    predicted = _predict(model, HandDataset(source, crop_size=model.crop_size))
    learned = pose_metrics(gt, predicted)["metrics"]
    assert learned["pa_mpjpe_mm"] <= 0.5 * baseline["pa_mpjpe_mm"], (learned, baseline)


def test_adversarial_training_updates_the_discriminator(synth_root, tmp_path):
    config = _tiny_config(
        synth_root,
        "data.train.0.subset=8",
        "trainer.max_steps=2",
        "loss.adversarial=0.0005",
        "model.head=diagonal",
    )
    last = train(config, tmp_path / "run")
    state = torch.load(last, map_location="cpu", weights_only=False)["state_dict"]
    # train() seeds, builds the model, then the module (and its discriminator): replay that
    pl.seed_everything(config.trainer.seed, verbose=False)
    model = build_model("tiny", head="diagonal")
    initial = HandPoseLightning(model, config).discriminator.state_dict()
    assert {k for k in state if k.startswith("discriminator.")} == {
        f"discriminator.{k}" for k in initial
    }
    changed = [k for k, v in initial.items() if not torch.equal(v, state[f"discriminator.{k}"])]
    assert len(changed) == len(initial)  # every discriminator tensor took AdamW steps
    assert load_model(last).head_kind == "diagonal"  # extra keys do not disturb the model


def test_cli_reports_bad_runs_in_one_line(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "no checkpoint to resume from" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "x"), "--set", "optim.lrr=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'lrr'" in err and len(err.strip().splitlines()) == 1


def test_uncertainty_target_removes_only_the_translation():
    from handuq.training.module import uncertainty_target

    torch.manual_seed(0)
    pred = torch.randn(4, 21, 3, requires_grad=True)
    gt = torch.randn(4, 21, 3)
    mask = torch.ones(4, 21)
    mask[1, 5] = 0.0  # an unannotated joint takes no part in the shift
    shift = torch.tensor([0.1, -0.2, 2.5])
    target = uncertainty_target(pred, gt + shift, mask)
    torch.testing.assert_close(target, uncertainty_target(pred, gt, mask))  # any translation
    residual = (pred - target).detach()
    for b in range(4):
        kept = mask[b] > 0
        torch.testing.assert_close(residual[b, kept].mean(0), torch.zeros(3), atol=1e-6, rtol=0)
    # the shape of the ground truth is kept exactly
    torch.testing.assert_close(target - target[:, :1], gt - gt[:, :1])
    assert not target.requires_grad


def test_uncertainty_loss_ignores_the_camera_translation(tmp_path):
    """The step's uncertainty terms are the same when every label is moved by a translation."""
    from handuq.models import build_model
    from handuq.training.config import preset_config
    from handuq.training.module import HandPoseLightning

    torch.manual_seed(0)
    module = HandPoseLightning(build_model("tiny", head="diagonal"), preset_config("tiny")).eval()
    batch = {
        "img": torch.randn(2, 3, 128, 128),
        "joints_m": torch.randn(2, 21, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.6]),
        "mask_joints_3d": torch.ones(2, 21),
    }
    from handuq.training.module import uncertainty_target
    from handuq.uncertainty.losses import UncertaintyLoss

    loss = UncertaintyLoss()
    with torch.no_grad():
        output = module.model(batch["img"])
        terms = [
            loss(
                output.distribution,
                uncertainty_target(output.joints_m, joints, batch["mask_joints_3d"]),
            )
            for joints in (batch["joints_m"], batch["joints_m"] + torch.tensor([0.3, -0.1, 1.0]))
        ]
    torch.testing.assert_close(terms[0]["nll"], terms[1]["nll"])


def test_cosine_schedule_factor_by_hand():
    """Warm-up, the cosine's midpoint and end, and the floor (hand-computed values)."""
    from handuq.training.module import lr_factor

    assert lr_factor(0, 110, 10, 0.0) == pytest.approx(0.1)
    assert lr_factor(9, 110, 10, 0.0) == pytest.approx(1.0)
    assert lr_factor(10, 110, 10, 0.0) == pytest.approx(1.0)
    assert lr_factor(60, 110, 10, 0.0) == pytest.approx(0.5)
    assert lr_factor(110, 110, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(500, 110, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(35, 110, 10, 0.2) == pytest.approx(
        0.2 + 0.8 * 0.5 * (1 + math.cos(math.pi / 4))
    )


def test_a_cosine_run_sets_each_steps_learning_rate(synth_root, tmp_path):
    """The optimiser's lr follows the schedule step by step through a real Lightning run (a
    schedule that was built but never stepped, or stepped per epoch, fails)."""
    from handuq.training.module import lr_factor

    seen: list[float] = []

    class Record(pl.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):  # noqa: ANN001
            seen.extend(group["lr"] for group in trainer.optimizers[0].param_groups)

    config = load_config(None, [f"data.train.0.root={synth_root}", "trainer.max_steps=6",
                                "optim.schedule=cosine", "optim.warmup_steps=2", "optim.lr=1e-3",
                                "optim.head_lr_scale=10", "data.batch_size=2",
                                "trainer.progress_bar=false"])  # fmt: skip
    train(config, tmp_path / "run", callbacks=[Record()])
    expected = [1e-3 * lr_factor(k, 6, 2, 0.0) for k in range(6)]
    assert seen == pytest.approx([lr for f in expected for lr in (f, 10 * f)])
