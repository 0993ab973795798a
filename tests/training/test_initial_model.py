"""``initial_model`` replays the initialisation a run starts from (the demo's W control)."""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from training_helpers import base_overrides

from handuq.training.config import load_config
from handuq.training.run import initial_model, train


class _FirstWeights(pl.Callback):
    """Records the paper head's W as the trainer starts, before any update."""

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.weight = pl_module.model.uncertainty_head.readout.weight.detach().clone()


def test_initial_model_is_the_weights_a_run_starts_from(synth_root, tmp_path):
    config = load_config(
        preset="tiny",
        overrides=base_overrides(synth_root, **{"trainer.max_steps": 2, "model.head": "ours"}),
    )
    assert config.model.head == "ours"  # its shared W: a weight that only the start sets
    first = _FirstWeights()
    last = train(config, tmp_path / "run", callbacks=[first])
    replayed = initial_model(config).uncertainty_head.readout.weight
    torch.testing.assert_close(replayed, first.weight, rtol=0, atol=0)
    trained = torch.load(last, weights_only=True)["state_dict"]
    moved = trained["model.uncertainty_head.readout.weight"] - replayed
    assert moved.abs().max() > 0  # the run did train W, so the replay is not the end state
    other = load_config(
        preset="tiny",
        overrides=base_overrides(synth_root, **{"trainer.seed": 1, "model.head": "ours"}),
    )
    assert not torch.equal(initial_model(other).uncertainty_head.readout.weight, replayed)
