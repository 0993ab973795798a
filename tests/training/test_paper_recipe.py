"""The README's GPU recipe (the ``paper`` preset on HaMeR's data mix) for two steps on tars
written in HaMeR's layout: every shard the preset names, its mocap set, the release's loss."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from handuq.cli import main
from handuq.data.hamer_tars import expand_braces
from handuq.data.mocap import MocapPoses
from handuq.training.config import preset_config

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))
from hamer_tar_files import random_shards, write_tar  # noqa: E402


@pytest.fixture(scope="module")
def hamer_training_data(tmp_path_factory) -> Path:
    """``hamer_training_data/`` as HaMeR's download lays it out: ``dataset_tars/<name>/`` with
    every shard of ``datasets_tar.yaml`` (the first of each holds two images of one or two
    hands, the others are empty archives) and ``freihand_mocap.npz``."""
    root = tmp_path_factory.mktemp("hamer") / "hamer_training_data"
    for number, dataset in enumerate(preset_config("paper").data.train):
        shards = expand_braces(dataset.root)
        random_shards(root / Path(shards[0]).parent, 1, 2, seed=number)
        for shard in shards[1:]:
            write_tar(root / shard, [])
    rng = np.random.default_rng(0)
    np.savez(
        root / "freihand_mocap.npz",
        hand_pose=rng.normal(0.0, 0.3, (40, 48)),
        betas=rng.normal(0.0, 1.0, (40, 10)),
    )
    return root


def test_the_paper_recipe_trains_on_hamers_mix_with_its_mocap(hamer_training_data, tmp_path,
                                                              monkeypatch):  # fmt: skip
    """``handuq train --preset paper --set data.root_dir=hamer_training_data`` (a tiny model,
    batch 4, 2 steps on a CPU): the ten datasets of ``mix_all`` are read, the discriminator's
    real hands are 2 mocap hands per image drawn for each step, and the logged terms are the
    release's (the NLL, the sample MSE, the adversarial pair). Catches the preset's data, its
    mocap or its adversarial term not reaching training."""
    drawn: list[tuple[int, int]] = []
    batch = MocapPoses.batch

    def recording(self, count, seed, step, rank=0, world_size=1):  # noqa: ANN001, ANN202
        drawn.append((count, step))
        return batch(self, count, seed, step, rank, world_size)

    monkeypatch.setattr(MocapPoses, "batch", recording)
    out = tmp_path / "run"
    overrides = [
        f"data.root_dir={hamer_training_data}", "model.preset=tiny", "data.batch_size=4",
        "data.num_workers=0", "trainer.accelerator=cpu", "trainer.precision=32-true",
        "trainer.progress_bar=false", "trainer.log_every_steps=1", "loss.num_samples=4",
    ]  # fmt: skip
    argv = ["train", "--preset", "paper", "--max-steps", "2", "--out", str(out)]
    for override in overrides:
        argv += ["--set", override]
    assert main(argv) == 0
    assert drawn == [(8, 0), (8, 1)]
    (log,) = out.glob("csv/version_*/metrics.csv")
    rows = [row for row in csv.DictReader(log.open()) if row.get("train/loss")]
    assert len(rows) == 2
    for name in ("uncertainty/nll", "uncertainty/mse", "adv/adversarial", "adv/discriminator"):
        assert all(np.isfinite(float(row[f"train/{name}"])) for row in rows), name
    saved = (out / "config.yaml").read_text()
    for line in ("nll: release", "uncertainty_target: none", "discriminator_norm: batch"):
        assert line in saved
