"""``handuq pretrain``: rendered data, the learning curve across a resume, and the export."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from handuq.cli import main
from handuq.fileio import sha256_file
from handuq.models import load_model
from handuq.training.curve import CURVE_COLUMNS, read_curve
from handuq.training.pretrain import portable_checkpoint_name
from handuq.weights import SHIPPED_DIR

SMALL = [
    "--set", "data.train.0.hands=64", "--set", "data.val.0.hands=8", "--set",
    "data.batch_size=4", "--set", "data.val_batch_size=8", "--set", "data.num_workers=0",
    "--set", "trainer.val_every_steps=2", "--set", "trainer.checkpoint_every_steps=2",
    "--set", "trainer.log_every_steps=1", "--set", "data.train.0.image_px=64",
    "--set", "data.val.0.image_px=64",
]  # fmt: skip


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain") / "run"
    assert main(["pretrain", "--out", str(out), "--max-steps", "4", *SMALL]) == 0
    return out


def test_the_curve_has_a_row_per_validation_with_both_constants(run):
    rows = read_curve(run / "curve.csv")
    assert [r["step"] for r in rows] == [2, 4]
    with open(run / "curve.csv") as handle:
        assert tuple(next(csv.reader(handle))) == CURVE_COLUMNS
    for row in rows:
        assert row["samples"] == 4 * row["step"]
        assert row["pa_ratio"] == pytest.approx(
            row["pa_mpjpe_mm"] / row["procrustes_mean_pa_mpjpe_mm"], rel=1e-3
        )
        assert row["mpjpe_ratio"] == pytest.approx(
            row["mpjpe_mm"] / row["mean_pose_mpjpe_mm"], rel=1e-3
        )
        assert 5 < row["procrustes_mean_pa_mpjpe_mm"] < row["mean_pose_mpjpe_mm"] < 60
    assert (run / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_preset_trains_on_unaugmented_hands(run):
    """Every pre-training hand is new, so the preset leaves HaMeR's augmentation off (it slowed
    learning in the side by side of benchmarks/pretrain_notes.md); the run records it."""
    from handuq.training.config import load_config
    from handuq.training.run import CONFIG_FILE

    assert load_config(run / CONFIG_FILE, []).data.augment is False


def test_a_resumed_run_continues_the_curve_and_its_hours(run, tmp_path):
    """Resuming keeps the rows before the checkpoint and adds to the hours (a resume that
    restarted the curve or the clock fails here)."""
    before = read_curve(run / "curve.csv")
    assert main(["pretrain", "--out", str(run), "--resume", "--max-steps", "6"]) == 0
    rows = read_curve(run / "curve.csv")
    assert [r["step"] for r in rows] == [2, 4, 6]
    assert rows[:2] == before
    assert rows[2]["hours"] > rows[1]["hours"]


def _three_steps_on_a_fast_clock(out, monkeypatch):
    """``out``, a run of 3 steps (checkpoints at steps 2 and 3, one validation row at step 3)
    trained on a clock where a second is an hour."""
    import time
    from types import SimpleNamespace

    import handuq.training.curve as curve

    with monkeypatch.context() as patch:
        patch.setattr(curve, "time", SimpleNamespace(monotonic=lambda: time.monotonic() * 3600))
        args = ["--max-steps", "3", *SMALL, "--set", "trainer.val_every_steps=4"]
        assert main(["pretrain", "--out", str(out), *args]) == 0
    return out


def test_a_resume_counts_the_hours_after_the_last_row(tmp_path, monkeypatch):
    """The hours continue from the moment the checkpoint was written, not from the last
    validation row before it, and rows after the checkpoint's step are dropped (those steps are
    trained again). The first sitting runs on a clock where a second is an hour; its
    ``last.ckpt`` is removed, as a crash after the step-2 checkpoint would leave the run."""
    out = _three_steps_on_a_fast_clock(tmp_path / "run", monkeypatch)
    assert [r["step"] for r in read_curve(out / "curve.csv")] == [3]
    (out / "checkpoints" / "last.ckpt").unlink()
    state = torch.load(out / "checkpoints" / "step-000002.ckpt", weights_only=True)
    hours = state["callbacks"]["LearningCurve"]["hours"]
    assert hours > 0.01
    assert main(["pretrain", "--out", str(out), "--resume", "--max-steps", "4"]) == 0
    (row,) = read_curve(out / "curve.csv")
    assert row["step"] == 4
    assert hours <= row["hours"] < hours + 0.01


def test_an_export_between_validations_gives_the_checkpoints_hours(tmp_path, monkeypatch):
    """The manifest's hours are those the exported checkpoint was written at, not the last
    validation row's before it (here there is none: the only row is at step 3, after the
    step-2 checkpoint). The run's clock counts a second as an hour."""
    out = _three_steps_on_a_fast_clock(tmp_path / "run", monkeypatch)
    checkpoint = out / "checkpoints" / "step-000002.ckpt"
    hours = torch.load(checkpoint, weights_only=True)["callbacks"]["LearningCurve"]["hours"]
    weights = tmp_path / "early.ckpt"
    assert main(["pretrain", "--out", str(out), "--export", str(weights),
                 "--checkpoint", str(checkpoint)]) == 0  # fmt: skip
    manifest = json.loads(weights.with_suffix(".json").read_text())
    assert manifest["steps"] == 2
    assert manifest["wall_hours"] == pytest.approx(hours, abs=1e-4)
    assert manifest["wall_hours"] < read_curve(out / "curve.csv")[-1]["hours"]


def test_a_moved_run_resumes_into_its_own_last_ckpt(run, tmp_path):
    """A run folder copied elsewhere (the checkpoint remembers the old folder) and resumed
    overwrites its ``last.ckpt``; a ``last-v1.ckpt`` beside it would leave ``--resume`` reading
    the stale one next time and lose the steps in between."""
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    assert main(["pretrain", "--out", str(moved), "--resume", "--max-steps", "8"]) == 0
    names = sorted(p.name for p in (moved / "checkpoints").iterdir())
    assert "last-v1.ckpt" not in names
    assert torch.load(moved / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 8


def test_export_writes_weights_and_a_manifest_that_describe_each_other(run, tmp_path):
    out = tmp_path / "weights.ckpt"
    assert main(["pretrain", "--out", str(run), "--export", str(out)]) == 0
    manifest = json.loads(out.with_suffix(".json").read_text())
    assert manifest["sha256"] == sha256_file(out)
    assert manifest["steps"] == 6 and manifest["seed"] == 0
    assert manifest["command"].endswith("--max-steps 6")
    assert manifest["checkpoint"] == "RUN/checkpoints/last.ckpt"
    assert manifest["training_data"]["scene"] == "front"
    held_out = manifest["heldout"]
    assert held_out["hands"] == 200 and held_out["split"] == "evaluation"
    assert manifest["heldout_freihand_views"]["scene"] == "freihand"
    model = load_model(out)
    original = load_model(run / "checkpoints" / "last.ckpt")
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, original.state_dict()[key], rtol=0, atol=0)
    # weights only: no optimiser state
    assert "optimizer_states" not in torch.load(out, weights_only=True)


def test_a_shipped_name_resolves_and_a_damaged_file_is_refused(run, tmp_path, monkeypatch):
    import handuq.weights as weights

    monkeypatch.setattr(weights, "SHIPPED_DIR", tmp_path)
    assert main(["pretrain", "--out", str(run), "--export", str(tmp_path / "mine.ckpt")]) == 0
    assert weights.shipped_names() == ["mine"]
    assert load_model("mine").crop_size == 128
    data = bytearray((tmp_path / "mine.ckpt").read_bytes())
    data[-100] ^= 1
    (tmp_path / "mine.ckpt").write_bytes(bytes(data))
    with pytest.raises(Exception, match="sha256 differs"):
        load_model("mine")


def test_an_export_lists_every_stage_even_after_its_start_was_replaced(run, tmp_path):
    """A run from an exported checkpoint records that file (sha256 and its manifest's stages)
    when it starts; its export lists both stages with the totals, also when it is written over
    the file the run started from, and a resume or a second export adds no stage."""
    first = tmp_path / "weights.ckpt"
    assert main(["pretrain", "--out", str(run), "--export", str(first)]) == 0
    before = json.loads(first.with_suffix(".json").read_text())
    assert [s["stage"] for s in before["stages"]] == [1]
    second = tmp_path / "second"
    start = ["--set", f"model.init_checkpoint={first}", "--set", "trainer.seed=1"]
    assert main(["pretrain", "--out", str(second), "--max-steps", "2", *start, *SMALL]) == 0
    assert json.loads((second / "lineage.json").read_text())["sha256"] == before["sha256"]
    for _ in range(2):  # the second export reads the same lineage, not the replaced file
        assert main(["pretrain", "--out", str(second), "--export", str(first)]) == 0
        after = json.loads(first.with_suffix(".json").read_text())
        assert [s["stage"] for s in after["stages"]] == [1, 2]
    assert main(["pretrain", "--out", str(second), "--resume", "--max-steps", "4"]) == 0
    assert json.loads((second / "lineage.json").read_text())["sha256"] == before["sha256"]
    one, two = after["stages"]
    assert {k: one[k] for k in ("seed", "steps", "config")} == {
        k: before[k] for k in ("seed", "steps", "config")
    }
    assert (two["seed"], two["steps"], two["init_checkpoint_sha256"]) == (1, 2, before["sha256"])
    assert two["config"]["model"]["init_checkpoint"] == first.name  # not this machine's path
    assert after["total_steps"] == before["steps"] + 2
    assert after["total_cpu_hours"] == pytest.approx(one["cpu_hours"] + two["cpu_hours"], abs=2e-3)
    # an earlier checkpoint: the run's whole command, and which of its checkpoints
    early = tmp_path / "early.ckpt"
    step_2 = second / "checkpoints" / "step-000002.ckpt"
    assert main(["pretrain", "--out", str(second), "--export", str(early), "--checkpoint",
                 str(step_2)]) == 0  # fmt: skip
    manifest = json.loads(early.with_suffix(".json").read_text())
    assert manifest["steps"] == 2 and manifest["command"].endswith("--max-steps 4")
    assert manifest["checkpoint"] == manifest["stages"][-1]["checkpoint"]
    assert manifest["checkpoint"] == "RUN/checkpoints/step-000002.ckpt"


def test_a_missing_start_checkpoint_is_refused_before_any_folder_is_made(tmp_path, capsys):
    out = tmp_path / "run"
    missing = tmp_path / "nothing.ckpt"
    code = main(["pretrain", "--out", str(out), "--set", f"model.init_checkpoint={missing}",
                 *SMALL])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and str(missing) in err, err
    assert not out.exists()


def test_export_refuses_a_checkpoint_outside_a_run_or_without_a_step(run, tmp_path, capsys):
    """``--export --checkpoint`` with a file outside any run folder (``config.yaml`` was looked
    for two folders up and reported missing, naming neither the checkpoint nor the cause) and
    with a model-only checkpoint inside the run (``unexpected KeyError: 'global_step'``): one
    line naming the checkpoint, exit 2, nothing written. Catches either check dropped."""
    outside = tmp_path / "loose.ckpt"
    inside = run / "checkpoints" / "weights-only.ckpt"
    torch.save({"state_dict": {}}, outside)
    torch.save({"state_dict": {}}, inside)
    try:
        for checkpoint, problem in [
            (outside, f"not in a run folder: no {tmp_path.parent / 'config.yaml'}"),
            (inside, "not a training checkpoint: it holds no global_step"),
        ]:
            out = tmp_path / "exported.ckpt"
            code = main(["pretrain", "--out", str(run), "--export", str(out),
                         "--checkpoint", str(checkpoint)])  # fmt: skip
            (line,) = capsys.readouterr().err.splitlines()
            assert code == 2
            assert line.startswith(f"handuq pretrain: error: {checkpoint}: {problem}"), line
            assert not out.exists() and not out.with_suffix(".json").exists()
    finally:
        inside.unlink()


def test_a_manifest_names_the_start_by_the_projects_names(tmp_path):
    """Catches: a stage's ``model.init_checkpoint`` written into a manifest as the absolute path
    of the machine it ran on (``/work/pretrain_runs/...`` in ``handuq-tiny-synth``)."""
    assert portable_checkpoint_name(None) is None
    assert portable_checkpoint_name("handuq-tiny-synth") == "handuq-tiny-synth"
    assert portable_checkpoint_name(str(SHIPPED_DIR / "handuq-tiny-synth.ckpt")) == (
        "handuq-tiny-synth"
    )
    assert portable_checkpoint_name("RUN1/checkpoints/step-008000.ckpt") == (
        "RUN1/checkpoints/step-008000.ckpt"
    )
    inside = tmp_path / "runs" / "a" / "checkpoints" / "last.ckpt"
    assert portable_checkpoint_name(str(inside), root=tmp_path) == "runs/a/checkpoints/last.ckpt"
    assert portable_checkpoint_name(str(inside), root=tmp_path / "elsewhere") == "last.ckpt"
