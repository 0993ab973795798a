"""Checkpoints kept in the repository still load: every shipped backbone (its file matches its
manifest, and it still scores what the manifest says on freshly rendered held-out hands: a
corrupted, truncated or swapped file fails) and the committed resumable pre-training runs
``benchmarks/pretrain_runs/stage2`` and ``stage4`` (read only, never written)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from handuq.demo.presets import SHIPPED_BACKBONE
from handuq.models import build_model, load_model
from handuq.models.checkpoint import init_from_checkpoint
from handuq.training.callbacks import AtomicCheckpointIO
from handuq.training.config import load_config
from handuq.training.pretrain import heldout_metrics
from handuq.training.run import check_resumable, check_resumed_config
from handuq.weights import SHIPPED_DIR, manifest, sha256_file, shipped_names

PRESETS = {"handuq-tiny-synth": "tiny-cnn", "handuq-wide-synth": "wide-cnn"}  # backbones
TRACKING = {"handuq-wide-synth-tree": ("wide-cnn", "kinematic_tree")}  # uncertainty heads
BACKBONES = [name for name in shipped_names() if name in PRESETS]
RUNS = Path(__file__).resolve().parents[1] / "benchmarks" / "pretrain_runs"


def test_the_demos_backbone_and_no_unknown_one_is_shipped():
    assert SHIPPED_BACKBONE in shipped_names()
    assert set(shipped_names()) == set(PRESETS) | set(TRACKING)


@pytest.mark.parametrize("name", BACKBONES)
def test_the_backbone_is_shipped_with_a_complete_manifest(name):
    m = manifest(name)
    assert m["sha256"] == sha256_file(SHIPPED_DIR / m["file"])
    assert (SHIPPED_DIR / m["file"]).stat().st_size == m["bytes"] <= 25 * 2**20
    for key in ("command", "config", "seed", "steps", "wall_hours", "cpu_hours", "heldout"):
        assert key in m, key
    assert m["model"] == {"preset": PRESETS[name], "head": "deterministic"}
    stages = m["stages"]
    assert [s["stage"] for s in stages] == list(range(1, len(stages) + 1))
    assert (stages[-1]["steps"], stages[-1]["seed"]) == (m["steps"], m["seed"])
    assert m["total_steps"] == sum(s["steps"] for s in stages)
    assert m["total_cpu_hours"] == pytest.approx(sum(s["cpu_hours"] for s in stages), abs=2e-3)


@pytest.mark.parametrize("name", BACKBONES)
def test_it_scores_its_manifests_pa_mpjpe_on_200_fresh_held_out_hands(name):
    m = manifest(name)["heldout"]
    model = load_model(name).eval()
    with torch.no_grad():
        fresh = heldout_metrics(model, 200, seed=m["seed"], scene=m["scene"],
                                image_px=m["image_px"])  # fmt: skip
    assert fresh["hands"] == 200
    assert fresh["pa_mpjpe_mm"] == pytest.approx(m["pa_mpjpe_mm"], rel=0.10)
    assert fresh["mpjpe_mm"] == pytest.approx(m["mpjpe_mm"], rel=0.10)


@pytest.mark.parametrize("name", BACKBONES)
def test_a_training_config_loads_it_by_name(name):
    config = load_config(None, [f"model.init_checkpoint={name}", f"model.preset={PRESETS[name]}"])
    assert config.model.init_checkpoint == name
    model = build_model(PRESETS[name], head="diagonal")
    missing = init_from_checkpoint(model, name)
    assert missing and all(k.startswith("uncertainty_head.") for k in missing)
    shipped = load_model(name).state_dict()
    for key, value in model.backbone.state_dict().items():
        assert torch.equal(value, shipped[f"backbone.{key}"])


@pytest.mark.parametrize("stage", ["stage2", "stage4"])
def test_the_committed_pretraining_run_is_accepted_by_the_resume_reader(stage):
    folder = RUNS / stage
    last = folder / "last.ckpt"
    check_resumable(last)
    config = load_config(folder / "config.yaml", [])
    check_resumed_config(config, folder, last)
    checkpoint = AtomicCheckpointIO().load_checkpoint(last)
    assert checkpoint["global_step"] > 0 and checkpoint["optimizer_states"]
    assert checkpoint["handuq"]["config"] is not None
    model = load_model(last)
    assert (model.preset, model.head_kind) == (config.model.preset, config.model.head)


def test_the_committed_start_of_the_wide_backbones_last_stage_is_the_file_it_started_from():
    """``benchmarks/pretrain_runs/wide-cnn/step-007500-export.ckpt`` is what stage 2 of
    ``handuq-wide-synth`` started from (its manifest's ``init_checkpoint_sha256``), so that
    stage can be rerun from the repository."""
    start = RUNS / "wide-cnn" / "step-007500-export.ckpt"
    shipped = manifest("handuq-wide-synth")
    assert sha256_file(start) == shipped["init_checkpoint_sha256"]
    assert [s["steps"] for s in shipped["stages"]] == [7500, 10000]


@pytest.mark.parametrize("name", sorted(TRACKING))
def test_the_tracking_checkpoint_is_shipped_with_its_motion_models_and_scores_its_manifest(name):
    """The default checkpoint of ``track`` and ``predict``: its file matches its manifest,
    its motion models load, and it still scores its manifest's numbers on 200 fresh hands."""
    from handuq.inference.tracker import TrackMotion

    m = manifest(name)
    assert m["sha256"] == sha256_file(SHIPPED_DIR / m["file"])
    assert (SHIPPED_DIR / m["file"]).stat().st_size == m["bytes"] <= 25 * 2**20
    assert (m["model"]["preset"], m["model"]["head"]) == TRACKING[name]
    assert sorted(m["motion"]) == ["causal", "offline"]
    for fit in m["motion"].values():
        motion = TrackMotion.from_dict(fit)
        assert (motion.hand.dim, motion.wrist.dim) == (60, 3)
    expected = m["heldout_rendered"]
    model = load_model(name).eval()
    with torch.no_grad():
        fresh = heldout_metrics(model, expected["hands"], seed=expected["seed"],
                                scene=expected["scene"], image_px=expected["image_px"])  # fmt: skip
    assert fresh["pa_mpjpe_mm"] == pytest.approx(expected["pa_mpjpe_mm"], rel=0.02)
    assert fresh["mpjpe_mm"] == pytest.approx(expected["mpjpe_mm"], rel=0.02)
