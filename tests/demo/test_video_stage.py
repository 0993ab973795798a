"""The demo's "Hands in video" stage: its outputs in the tiny run, its report section and its
gates."""

import json

import numpy as np
import pytest
from PIL import Image

from handuq.demo.layout import DemoLayout
from handuq.demo.presets import get_demo_preset
from handuq.demo.run import GATE_VIDEO_COVERAGE, VIDEO_FUSION, video_gates
from handuq.demo.video import METHODS
from handuq.evaluation.tracks import evaluate_tracks


def test_the_tiny_run_tracks_fuses_and_scores_every_method(demo_out):
    """Catches the stage dropped from ``run_demo``, a method left out of the study, or its
    scores not being the tracks' own (re-scored here from the written files)."""
    layout = DemoLayout(demo_out)
    sizes = get_demo_preset("tiny").video
    manifest = json.loads((layout.video_data / "sequences.json").read_text())
    assert manifest["frames"] == sizes.frames and manifest["seed"] == 0
    assert [len(manifest["splits"][s]) for s in ("training", "validation", "evaluation")] == [
        sizes.n_train, sizes.n_val, sizes.n_eval
    ]  # fmt: skip
    assert (manifest["width"], manifest["height"]) == (640, 480)
    study = json.loads(layout.video_study.read_text())
    assert list(study["metrics"]) == list(METHODS)
    rescored = evaluate_tracks(layout.video_data, "evaluation", layout.video_tracks / VIDEO_FUSION)
    assert rescored["pooled"] == study["metrics"][VIDEO_FUSION]
    assert study["metrics"][VIDEO_FUSION]["fused"]["rr_mpjpe_mm"]["all"] > 0


def test_the_figure_overlay_and_gif_show_the_chosen_track(demo_out):
    """Catches a figure, clip or GIF not written, a GIF not downscaled or longer than its
    first 3 s at every second frame, or a track whose per-frame series do not line up."""
    layout = DemoLayout(demo_out)
    track = json.loads(layout.video_study.read_text())["track"]
    frames = len(track["frames"])
    assert frames >= 3 and track["method"] == VIDEO_FUSION
    for key in ("error_mm", "sigma_mm"):
        for output in ("per_frame", "fused"):
            values = np.asarray(track[key][output])
            assert values.shape == (frames,) and np.all(values > 0)
    assert len(track["corrupted"]) == len(track["occluded"]) == frames
    assert layout.video_track_figure.stat().st_size > 1000
    assert layout.video_overlay.stat().st_size > 1000
    with Image.open(layout.video_gif) as gif:
        assert gif.format == "GIF" and gif.size == (320, 240)
        assert 1 < gif.n_frames <= 45  # every second frame of at most 3 s at 30 fps
        assert gif.info["duration"] == 60 and gif.info["loop"] == 0  # 67 ms, in whole centiseconds


def test_the_report_tables_causal_and_offline_apart(demo_out):
    """Catches a method in the wrong table (1 euro is causal, Savitzky-Golay offline), the
    per-frame reference missing from either, or the figures left out of the section."""
    report = (demo_out / "report.md").read_text()
    section = report.split("## Hands in video")[1].split("## Quality gates")[0]
    causal, offline = section.split("Offline (each frame fused")
    for method, (_, _, mode) in METHODS.items():
        assert (f"`{method}`" in causal) == (mode in ("causal", "none")), method
        assert (f"`{method}`" in offline) == (mode in ("offline", "none")), method
    assert "one_euro_tuned" in causal and "savgol_tuned" in offline
    assert "](figures/video_track.png)" in section and "](figures/video_overlay.gif)" in section
    assert "accel. error (mm/frame²)" in section and "| ID switches | side flips |" in section
    summary = json.loads((demo_out / "summary.json").read_text())
    names = {gate["name"] for gate in summary["gates"]}
    assert {g.name for g in video_gates({})} <= names


def _pooled(rr_mm: float, coverage: float | None) -> dict:
    """A method's pooled scores as :func:`evaluate_tracks` gives them (the parts gated)."""
    wrist_relative = None if coverage is None else {"joint_pooled": coverage}
    output = {"rr_mpjpe_mm": {"all": rr_mm}, "coverage": {"wrist_relative": wrist_relative}}
    return {"raw": output, "fused": output if coverage is not None else None}


def test_video_gates_fail_by_name_when_the_fusion_does_not_pay():
    rr, coverage = f"{VIDEO_FUSION} RR-MPJPE", f"{VIDEO_FUSION} fused joint coverage at 95 %"
    metrics = {"per_frame": _pooled(20.0, None), VIDEO_FUSION: _pooled(18.0, 0.93)}
    gates = {g.name: g for g in video_gates(metrics)}
    assert gates[rr].passed and gates[coverage].passed
    assert gates[rr].threshold == 20.0 and gates[rr].value == 18.0
    metrics[VIDEO_FUSION] = _pooled(21.0, 0.93)  # worse than per frame
    gates = {g.name: g for g in video_gates(metrics)}
    assert not gates[rr].passed and gates[coverage].passed
    low, high = GATE_VIDEO_COVERAGE
    for value, passed in ((low - 0.01, False), (low, True), (high, True), (high + 0.005, False)):
        metrics[VIDEO_FUSION] = _pooled(18.0, value)
        assert {g.name: g for g in video_gates(metrics)}[coverage].passed is passed, value


@pytest.mark.parametrize("metrics", [{}, {"per_frame": _pooled(20.0, None)}])
def test_video_gates_fail_where_nothing_was_scored(metrics):
    gates = video_gates(metrics)
    assert len(gates) == 2 and not any(g.passed for g in gates)
    assert all(g.value is None for g in gates)
