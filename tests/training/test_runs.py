"""Whole training runs through ``handuq train``: DDP, kill -9 and resume, SIGTERM, NaN.

Each run is a real subprocess (Lightning's DDP launcher re-executes the command per rank) on the
tiny model and a synthetic set, a few optimiser steps long.
"""

from __future__ import annotations

import math
import shlex
import signal
from pathlib import Path

import pytest
import torch
from training_helpers import (
    base_overrides,
    global_step,
    logged_steps,
    model_weights,
    run_train,
    start_and_signal,
    train_command,
)

from handuq.training.run import SIGTERM_EXIT_CODE

RESUME_STEPS = 12
RESUME_EVERY = 3


def _distance(a: dict, b: dict) -> float:
    """Euclidean distance between two sets of weights."""
    return math.sqrt(sum(((a[k] - b[k]).double() ** 2).sum() for k in a))


def test_two_process_ddp_equals_one_process_with_the_same_global_batch(synth_root, tmp_path):
    # diagonal head, no sample MSE: the loss has no Monte Carlo noise that depends on the rank
    common = base_overrides(
        synth_root, **{"model.head": "diagonal", "loss.lambda_mse": 0.0, "optim.lr": 1e-3}
    )
    run_train(tmp_path / "one", common)
    run_train(tmp_path / "ddp", common, "--devices", "2", "--strategy", "ddp")
    run_train(tmp_path / "other", [*common, "trainer.seed=5"])
    one = model_weights(tmp_path / "one" / "checkpoints" / "last.ckpt")
    ddp = model_weights(tmp_path / "ddp" / "checkpoints" / "last.ckpt")
    other = model_weights(tmp_path / "other" / "checkpoints" / "last.ckpt")
    assert global_step(tmp_path / "ddp" / "checkpoints" / "last.ckpt") == 6
    # the scale of a real difference: the same run with another sample order
    assert _distance(one, ddp) < 1e-3 * _distance(one, other)


def _deterministic(root: Path) -> list[str]:
    return base_overrides(
        root,
        **{
            "trainer.max_steps": RESUME_STEPS,
            "trainer.checkpoint_every_steps": RESUME_EVERY,
            "trainer.deterministic": "true",
            "model.head": "ours",
        },
    )


@pytest.fixture(scope="module")
def uninterrupted(synth_root, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    run_train(out, _deterministic(synth_root))
    return model_weights(out / "checkpoints" / "last.ckpt")


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_kill_9_then_resume_equals_an_uninterrupted_run(synth_root, tmp_path, uninterrupted):
    """kill -9 after the first checkpoint, then ``--resume``: the same weights as a run never
    stopped, from the resumed launch running only the steps that were left.

    Catches a resume that ignores the checkpoint (``ckpt_path=None`` in ``train``'s
    ``trainer.fit``): seeded, it reproduces the same weights from step 0, but its launch logs
    steps 0..11 instead of ``stopped_at``..11. Catches a resume that restores the step but not
    the weights, optimiser or sample order: the weights differ.
    """
    out = tmp_path / "run"
    overrides = _deterministic(synth_root)
    process = start_and_signal(train_command(out, overrides), out, signal.SIGKILL)
    assert process.returncode == -signal.SIGKILL
    last = out / "checkpoints" / "last.ckpt"
    stopped_at = global_step(last)  # readable: written atomically
    assert RESUME_EVERY <= stopped_at < RESUME_STEPS
    assert not list((out / "checkpoints").glob(".*.tmp"))
    run_train(out, [], "--resume")  # config from the run folder
    assert logged_steps(out) == list(range(stopped_at, RESUME_STEPS))
    assert global_step(last) == RESUME_STEPS
    _assert_same(model_weights(last), uninterrupted)


def test_sigterm_saves_a_checkpoint_and_exits_143(synth_root, tmp_path, uninterrupted):
    """SIGTERM: ``last.ckpt`` at the step reached, exit 143 (not 0: ``train && infer`` must not
    go on with an unfinished model), one line naming the step, the checkpoint and the
    ``--resume`` command; resuming then runs only the steps left and ends where an
    uninterrupted run does.

    Catches exit 0 (or 3) after SIGTERM, a changed message, and a resume that ignores the
    checkpoint (``ckpt_path=None``: the resumed launch logs steps from 0).
    """
    out = tmp_path / "run"
    process = start_and_signal(train_command(out, _deterministic(synth_root)), out, signal.SIGTERM)
    stdout, stderr = process.communicate()
    assert process.returncode == SIGTERM_EXIT_CODE == 143, stderr[-4000:]
    last = out / "checkpoints" / "last.ckpt"
    stopped_at = global_step(last)
    assert RESUME_EVERY <= stopped_at < RESUME_STEPS
    assert (
        f"handuq train: stopped by SIGTERM at step {stopped_at}; saved {last}; "
        f"resume: handuq train --out {shlex.quote(str(out))} --resume"
    ) in stderr.splitlines()
    assert stdout == ""  # no checkpoint path: the run did not finish
    run_train(out, [], "--resume")
    assert logged_steps(out) == list(range(stopped_at, RESUME_STEPS))
    _assert_same(model_weights(last), uninterrupted)
