"""Checkpoints kept in the repository still load: every shipped backbone (its file matches its
manifest, and it still scores what the manifest says on freshly rendered held-out hands: a
corrupted, truncated or swapped file fails), the shipped tracking checkpoint, and a resumable
pre-training run of checkpoint format 1 (``tests/weights/format1_run``, read only, never
written). The pre-training states kept under ``benchmarks/pretrain_runs`` are checked by
``benchmarks/check_pretrain_runs.py``."""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath, PureWindowsPath

import pytest
import torch

from handuq.demo.presets import SHIPPED_BACKBONE
from handuq.fileio import read_json, sha256_file
from handuq.models import build_model, load_model
from handuq.models.checkpoint import init_from_checkpoint
from handuq.training.callbacks import AtomicCheckpointIO
from handuq.training.config import load_config
from handuq.training.pretrain import heldout_metrics
from handuq.training.run import check_resumable, check_resumed_config
from handuq.weights import SHIPPED_DIR, manifest, shipped_names

PRESETS = {"handuq-tiny-synth": "tiny-cnn", "handuq-wide-synth": "wide-cnn"}  # backbones
TRACKING = {"handuq-wide-synth-tree": ("wide-cnn", "kinematic_tree")}  # uncertainty heads
BACKBONES = [name for name in shipped_names() if name in PRESETS]
FORMAT1_RUN = Path(__file__).resolve().parent / "format1_run"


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


def test_a_committed_format_1_pretraining_run_is_accepted_by_the_resume_reader():
    """The state of a run written before the config's format 2 (``num_samples`` under
    ``model``): a run in progress stays resumable across format changes."""
    last = FORMAT1_RUN / "last.ckpt"
    check_resumable(last)
    config = load_config(FORMAT1_RUN / "config.yaml", [])
    assert config.preset == "pretrain" and config.loss.num_samples == 25
    check_resumed_config(config, FORMAT1_RUN, last)
    checkpoint = AtomicCheckpointIO().load_checkpoint(last)
    assert checkpoint["global_step"] > 0 and checkpoint["optimizer_states"]
    assert checkpoint["handuq"]["config"] is not None
    model = load_model(last)
    assert (model.preset, model.head_kind) == (config.model.preset, config.model.head)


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


def _strings(value):
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, list):
        for item in value:
            yield from _strings(item)
    elif isinstance(value, str):
        yield value


def _absolute_paths(text):
    """The words of ``text`` (split at spaces and ``=``) that are absolute paths."""
    words = re.split(r"[\s=]+", text)
    return [w for w in words if PurePosixPath(w).is_absolute() or PureWindowsPath(w).is_absolute()
            or w.startswith("~")]  # fmt: skip


def test_absolute_paths_are_found_in_values_and_commands():
    command = "--set model.init_checkpoint=/work/run/step.ckpt"
    assert _absolute_paths(command) == ["/work/run/step.ckpt"]
    assert _absolute_paths(r"C:\runs\a.ckpt") and _absolute_paths("~/runs/a.ckpt")
    assert _absolute_paths("handuq pretrain --out RUN2 --set x=RUN1/checkpoints/s.ckpt") == []


MANIFESTS = sorted(SHIPPED_DIR.rglob("*.json"))


@pytest.mark.parametrize(
    "path", MANIFESTS, ids=[p.relative_to(SHIPPED_DIR).as_posix() for p in MANIFESTS]
)
def test_no_shipped_manifest_names_a_path_of_the_machine_it_was_made_on(path):
    """A manifest names what its weights came from by the project's names (a shipped name,
    ``RUN/...``, a path relative to the repository), in its values and in its commands.
    Catches: ``handuq-tiny-synth``'s stage 2 recording ``/work/pretrain_runs/...``."""
    found = [w for text in _strings(read_json(path)) for w in _absolute_paths(text)]
    assert found == []
