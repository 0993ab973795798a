"""Whole training runs through ``handuq train``: DDP, kill -9 and resume, SIGTERM, NaN.

Each run is a real subprocess (Lightning's DDP launcher re-executes the command per rank) on the
tiny model and a synthetic set, a few optimiser steps long.
"""

from __future__ import annotations

import math
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from training_helpers import (
    base_overrides,
    global_step,
    model_weights,
    run_train,
    subprocess_env,
    train_command,
)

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


def _start_and_signal(out: Path, overrides: list[str], signum: int) -> subprocess.Popen:
    """Start a run; send ``signum`` once its ``last.ckpt`` exists (after the first K steps)."""
    process = subprocess.Popen(
        train_command(out, overrides),
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first = out / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 240
    while not first.exists():
        assert process.poll() is None, process.communicate()[1][-4000:]
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.02)
    process.send_signal(signum)
    process.wait(timeout=240)
    return process


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_kill_9_then_resume_equals_an_uninterrupted_run(synth_root, tmp_path, uninterrupted):
    out = tmp_path / "run"
    overrides = _deterministic(synth_root)
    process = _start_and_signal(out, overrides, signal.SIGKILL)
    assert process.returncode == -signal.SIGKILL
    last = out / "checkpoints" / "last.ckpt"
    stopped_at = global_step(last)  # readable: written atomically
    assert RESUME_EVERY <= stopped_at < RESUME_STEPS
    assert not list((out / "checkpoints").glob(".*.tmp"))
    run_train(out, [], "--resume")  # config from the run folder
    assert global_step(last) == RESUME_STEPS
    _assert_same(model_weights(last), uninterrupted)


def test_sigterm_saves_a_checkpoint_and_exits_cleanly(synth_root, tmp_path, uninterrupted):
    out = tmp_path / "run"
    process = _start_and_signal(out, _deterministic(synth_root), signal.SIGTERM)
    stdout, stderr = process.communicate()
    assert process.returncode == 0, stderr[-4000:]
    assert "SIGTERM" in stderr
    last = out / "checkpoints" / "last.ckpt"
    stopped_at = global_step(last)
    assert RESUME_EVERY <= stopped_at < RESUME_STEPS
    assert f"step {stopped_at}" in stderr
    run_train(out, [], "--resume")
    _assert_same(model_weights(last), uninterrupted)
