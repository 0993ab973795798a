"""The demo end to end on its ``tiny`` preset (the CI smoke test), and its gates."""

import json
import math
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handuq.cli import main
from handuq.data.scenes import SCENES
from handuq.demo.layout import DemoLayout
from handuq.demo.presets import SHIPPED_BACKBONE, VARIANTS, get_demo_preset
from handuq.demo.run import check_gates, check_settings
from handuq.errors import HandUQError
from handuq.evaluation.baselines import procrustes_mean_pose
from handuq.evaluation.pose import pose_metrics
from handuq.models import load_model
from handuq.uncertainty.heads import HEADS


def test_demo_writes_every_artefact(demo_out):
    for variant in VARIANTS:
        assert (demo_out / "checkpoints" / f"{variant.name}.ckpt").is_file()
        metrics = json.loads((demo_out / "eval" / variant.name / "metrics.json").read_text())
        assert metrics["n_samples"] == get_demo_preset("tiny").n_eval
        assert math.isfinite(metrics["pa_mpjpe_mm"])
        if variant.head != "deterministic":
            assert {"ausc", "ause", "pearson", "nll", "coverage", "recalibration"} <= set(metrics)
    report = (demo_out / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "Tables 4 and 5", "Table 7", "Calibration"):
        assert heading in report
    for figure in ("sparsification.png", "calibration.png", "qualitative.png", "pck.png"):
        assert (demo_out / "figures" / figure).stat().st_size > 1000
    summary = json.loads((demo_out / "summary.json").read_text())
    assert summary["preset"] == "tiny" and summary["gates"]
    assert summary["backbone"] == SHIPPED_BACKBONE and summary["freeze_backbone"]
    assert all(math.isfinite(v) for v in summary["constants_mm"].values())
    assert "Procrustes mean of the training poses" in report
    assert f"fine-tuned from the backbone `{SHIPPED_BACKBONE}` with the backbone frozen" in report
    assert "FreiHAND-like views" in report  # the shipped backbone's ratio there
    assert (demo_out / "features" / "training.pt").is_file()


def _layout_files(layout: DemoLayout) -> list:
    shared = [v.name for v in VARIANTS if HEADS[v.head].has_shared_weight]
    return layout.files([v.name for v in VARIANTS], shared, get_demo_preset("tiny").video.n_eval)


def test_the_layout_lists_every_file_the_demo_writes(demo_out):
    """The files checked before the demo starts are the files it writes, below its data (the
    video data too), run folders and figures. Catches a new output left out of
    :meth:`DemoLayout.files` (a folder in its place would then be found only when the demo
    writes it, minutes in)."""
    own = ("data", "runs", "figures", "video/data")
    written = {
        path for path in demo_out.rglob("*")
        if path.is_file() and not any(path.relative_to(demo_out).is_relative_to(o) for o in own)
    }  # fmt: skip
    assert written == set(_layout_files(DemoLayout(demo_out)))


@pytest.mark.parametrize(
    "taken",
    ["summary.json", "report.md", "eval/ours/shared_weight.json", "checkpoints/full.ckpt",
     "video/study.json", "video/tracks/kalman_full_offline/00000.jsonl"],
)  # fmt: skip
def test_a_folder_where_a_demo_file_goes_is_refused_before_any_work(tmp_path, capsys, taken):
    """A folder where one of the demo's files goes: one line naming it, exit 2, at once (for
    ``summary.json`` the whole demo ran, 3 minutes, before its write failed) and nothing
    made. Catches the up-front check of :meth:`DemoLayout.files` dropped from ``run_demo``."""
    out = tmp_path / "demo"
    (out / taken).mkdir(parents=True)
    code = main(["demo", "--preset", "tiny", "--out", str(out), "--no-progress"])
    assert code == 2
    assert capsys.readouterr().err.splitlines() == [
        f"handuq demo: error: {out / taken}: is a folder; give the path of the file to write"
    ]
    assert [p.relative_to(out) for p in out.rglob("*") if p.is_file()] == []
    assert not (out / "data").exists()


def test_a_demo_into_a_system_folder_creates_nothing(capsys):
    """``demo --out /dev/NAME`` (writable for root) was refused only after the folder was
    made. Catches the folder's check coming after ``mkdir``."""
    out = Path("/dev/handuq-test-demo")
    assert not out.exists()
    code = main(["demo", "--preset", "tiny", "--out", str(out), "--no-progress"])
    assert code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("handuq demo: error: /dev/handuq-test-demo")
    assert not out.exists()


def test_every_variant_starts_from_the_shipped_backbone_and_keeps_it(demo_out):
    """The backbone is frozen: every fine-tuned checkpoint holds the shipped backbone's
    weights unchanged (a fine-tune that trained it, or started from scratch, fails)."""
    shipped = load_model(SHIPPED_BACKBONE).backbone.state_dict()
    for variant in VARIANTS:
        tuned = load_model(demo_out / "checkpoints" / f"{variant.name}.ckpt")
        for key, value in tuned.backbone.state_dict().items():
            assert np.array_equal(value.numpy(), shipped[key].numpy()), (variant.name, key)
        assert tuned.head_kind == variant.head


def test_the_fine_tunes_run_the_presets_head_protocol(demo_out):
    """Each uncertainty head starts from the pose decoder and learns at the preset's scaled
    rate; the run configs and the report say so."""
    import yaml

    from handuq.demo.layout import DemoLayout
    from handuq.training.run import CONFIG_FILE

    preset = get_demo_preset("tiny")
    assert (preset.uncertainty_init, preset.head_lr_scale) == ("pose_decoder", 10.0)
    for variant in VARIANTS:
        path = DemoLayout(demo_out).run_dir(variant.name) / CONFIG_FILE
        config = yaml.safe_load(path.read_text())
        assert config["model"]["uncertainty_init"] == "pose_decoder"
        assert config["optim"]["head_lr_scale"] == 10.0
    report = (demo_out / "report.md").read_text()
    assert "AdamW lr 0.0003, the uncertainty head at 10 times that;" in report
    assert "each uncertainty decoder starts as a copy of the backbone's pose decoder." in report


def test_rerun_skips_finished_stages(demo_out):
    """Catches a stage redone on a rerun: the checkpoints, the metrics and the video stage's
    files (its data, tracks, study, overlay and GIF) keep their time stamps."""
    layout = DemoLayout(demo_out)
    video = [p for p in layout.video.rglob("*") if p.is_file()] + [layout.video_gif]
    paths = [*(demo_out / "checkpoints").glob("*.ckpt"), layout.metrics("ours"), *video]
    assert layout.video_study in paths and layout.video_overlay in paths
    stamps = {p: p.stat().st_mtime_ns for p in paths}
    assert main(["demo", "--preset", "tiny", "--out", str(demo_out), "--no-progress"]) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_gates_follow_the_numbers():
    constants = {"procrustes_mean_pa_mpjpe_mm": 10.0, "mean_pose_mpjpe_mm": 20.0}
    metrics = {
        "deterministic": {"pa_mpjpe_mm": 5.9, "mpjpe_mm": 12.1},
        "diagonal": {"pa_mpjpe_mm": 4.0, "pearson": 0.9, "pearson_within_joint": 0.25},
    }
    gates = {g.name: g for g in check_gates(metrics, constants)}
    assert gates["deterministic pa_mpjpe_mm"].passed  # 5.9 <= 0.6 x 10
    assert not gates["deterministic mpjpe_mm"].passed  # 12.1 > 0.6 x 20
    assert not gates["diagonal rho within joints"].passed  # 0.25 < 0.3, pooled rho not used
    metrics["deterministic"]["mpjpe_mm"] = 11.9
    metrics["diagonal"]["pearson_within_joint"] = 0.31
    assert all(g.passed for g in check_gates(metrics, constants))
    metrics["diagonal"]["pa_mpjpe_mm"] = float("nan")
    gates = {g.name: g for g in check_gates(metrics, constants)}
    assert not gates["diagonal: finite metrics"].passed


def test_other_settings_do_not_reuse_the_run(demo_out, capsys):
    code = main(
        ["demo", "--preset", "tiny", "--seed", "7", "--out", str(demo_out), "--no-progress"]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seed" in err[0]


def test_a_changed_scene_is_named_in_the_refusal(tmp_path):
    layout = DemoLayout(tmp_path)
    settings = {"preset": asdict(get_demo_preset("quick")), "seed": 0, "mano": None}
    check_settings(layout, settings)
    check_settings(layout, settings)  # the same settings: reused
    settings["preset"]["scene"]["occluder_scale"] = 1.0
    settings["seed"] = 1
    with pytest.raises(
        HandUQError, match=r"other settings \(preset\.scene\.occluder_scale, seed\)"
    ):
        check_settings(layout, settings)


def test_the_demo_draws_the_front_occluded_scene():
    assert SCENES["front-occluded"] == replace(
        SCENES["front"], clean_fraction=0.7, occluder_scale=2.0
    )
    for name in ("tiny", "quick", "full"):
        assert get_demo_preset(name).scene == SCENES["front-occluded"]


def test_the_procrustes_mean_recovers_a_pose_seen_in_every_orientation():
    rng = np.random.default_rng(0)
    base = rng.normal(0.0, 0.05, (21, 3))
    rotations = Rotation.random(400, random_state=1).as_matrix()
    scales = rng.uniform(0.8, 1.2, (400, 1, 1))
    poses = scales * base @ rotations.transpose(0, 2, 1) + rng.normal(0.0, 0.3, (400, 1, 3))
    poses = poses + rng.normal(0.0, 1e-3, poses.shape)  # 1 mm of noise per coordinate

    def constant_error_mm(pose):
        return pose_metrics(base[None], np.broadcast_to(pose, (1, 21, 3)))["metrics"]["pa_mpjpe_mm"]

    assert constant_error_mm(procrustes_mean_pose(poses)) < 0.2  # noise averages out
    # the plain mean of root-relative poses blurs the hand over its orientations
    assert constant_error_mm((poses - poses[:, :1]).mean(axis=0)) > 10.0


def _correlation(nll_full: float, bone_coverage: float) -> dict:
    return {"nll_full": nll_full, "derived": {"bones": {"coverage": {"0.95": bone_coverage}}}}


def test_correlation_gates_read_the_recommended_head():
    from handuq.demo.presets import RECOMMENDED

    constants = {"procrustes_mean_pa_mpjpe_mm": 10.0, "mean_pose_mpjpe_mm": 20.0}
    metrics = {
        "diagonal": {"pearson_within_joint": 0.4, "correlation": _correlation(190.0, 0.99)},
        RECOMMENDED: {"correlation": _correlation(150.0, 0.95)},
    }
    gates = {g.name: g for g in check_gates(metrics, constants)}
    nll, bones = (f"{RECOMMENDED} full-covariance NLL",
                  f"{RECOMMENDED} bone-vector coverage at 95 %")  # fmt: skip
    assert gates[nll].passed and gates[bones].passed
    metrics[RECOMMENDED]["correlation"] = _correlation(195.0, 0.985)
    gates = {g.name: g for g in check_gates(metrics, constants)}
    assert not gates[nll].passed and not gates[bones].passed  # 195 > 190; 0.985 > 0.98
    metrics[RECOMMENDED]["correlation"] = _correlation(150.0, 0.89)
    assert not {g.name: g for g in check_gates(metrics, constants)}[bones].passed


def test_shared_weight_report_by_hand():
    from handuq.demo.shared_weight import joint_traces_through, relative_change

    rng = np.random.default_rng(0)
    weight = rng.normal(size=(63, 63))
    variance = rng.uniform(1e-6, 1e-4, size=(5, 63))
    traces = joint_traces_through(weight, variance)
    for n in range(5):
        cov = weight @ np.diag(variance[n]) @ weight.T
        expected = [np.trace(cov[3 * j : 3 * j + 3, 3 * j : 3 * j + 3]) for j in range(21)]
        np.testing.assert_allclose(traces[n], expected, rtol=1e-12)
    assert relative_change(weight, weight) == 0.0
    assert relative_change(2 * weight, weight) == pytest.approx(1.0)


def test_the_shared_weight_control_is_in_the_run_and_the_report(demo_out):
    """The paper's W against the run's own initial value, replayed from the run's config: a
    tiny fine-tune moves it (a replay of another seed or no replay would give a change near
    sqrt(2) or 0)."""
    from handuq.demo.presets import RECOMMENDED

    report = json.loads(DemoLayout(demo_out).shared_weight("ours").read_text())
    assert 0.0 < report["relative_change"] < 1.0
    assert set(report["controls"]) == {
        "diagonal_through_trained_w", "diagonal_through_initial_w", "diagonal_per_hand_mean"
    }  # fmt: skip
    text = (demo_out / "report.md").read_text()
    assert "## Where correlation pays (beyond the paper)" in text
    assert "Diagonal's v through W: rho" in text
    assert (demo_out / "figures" / "sampled_skeletons.png").stat().st_size > 1000
    arrays = np.load(DemoLayout(demo_out).predictions(RECOMMENDED))
    assert arrays["cov_m2"].shape == (get_demo_preset("tiny").n_eval, 63, 63)
