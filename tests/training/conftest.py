"""Shared fixture: a small synthetic FreiHAND-layout set from the `handuq synth` generator."""

from __future__ import annotations

from pathlib import Path

import pytest

SYNTH_TRAIN = 96
SYNTH_EVAL = 32
SYNTH_SIZE_PX = 128


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """``handuq synth``'s output: 96 training and 32 evaluation renders of 128 px."""
    from handuq.data.synth import generate_dataset

    return generate_dataset(
        tmp_path_factory.mktemp("synth") / "set",
        n_train=SYNTH_TRAIN,
        n_eval=SYNTH_EVAL,
        seed=0,
        size_px=SYNTH_SIZE_PX,
    )
