"""Synthetic video: layout, determinism, labels against pixels, motion and corruption design."""

from __future__ import annotations

import json
from dataclasses import replace
from fractions import Fraction

import av
import numpy as np
import pytest
from scipy.ndimage import binary_dilation

import handuq.data.sequences as sequences
from handuq.cli import main
from handuq.data.scenes import SCENES
from handuq.data.sequences import (
    JOINT_SPEED_BOUND_M_S,
    LABEL_SHAPES,
    MAX_JOINT_ANGLE_SPEED_RAD_S,
    MAX_WRIST_SPEED_M_S,
    SequenceConfig,
    draw_labels,
    draw_sequence,
    generate_sequences,
    render_frames,
    sequence_labels,
)
from handuq.errors import InputError
from handuq.topology import BONES, FINGER_JOINTS

SMALL = SequenceConfig(width=160, height=120, two_hand_rate=0.5)
FRAMES = 12
SEED = 5
COUNTS = {"training": 2, "validation": 1, "evaluation": 2}
KIND_DTYPES = {"f": np.float64, "i": np.int64, "b": np.bool_}
TIPS = tuple(finger[-1] for finger in FINGER_JOINTS.values())


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _write(out, workers=1, seed=SEED):
    return generate_sequences(
        out, COUNTS["training"], COUNTS["validation"], COUNTS["evaluation"], frames=FRAMES,
        seed=seed, config=SMALL, workers=workers,
    )  # fmt: skip


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("sequences") / "video")


def _runs(flags):
    """``(start, length)`` of the runs of True in ``flags (T,)``."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return list(zip(starts, stops - starts, strict=True))


def test_layout(written):
    manifest = json.loads((written / "sequences.json").read_text())
    assert manifest["seed"] == SEED and manifest["frames"] == FRAMES
    assert (manifest["fps"], manifest["width"], manifest["height"]) == (30, 160, 120)
    assert manifest["scene"]["two_hand_rate"] == 0.5
    names = {str(p) for p in _files(written)}
    expected = {"sequences.json"}
    for split, count in COUNTS.items():
        assert manifest["splits"][split] == [f"{i:05d}" for i in range(count)]
        expected |= {f"{split}/{i:05d}.npz" for i in range(count)}
        if split != "training":  # the training split holds labels only
            expected |= {f"{split}/{i:05d}.mp4" for i in range(count)}
    assert names == expected
    assert not list(written.parent.glob(".video.partial-*"))


def test_same_seed_same_bytes_whatever_the_workers(written, tmp_path):
    again = _write(tmp_path / "again", workers=2)
    assert _files(again) == _files(written)
    other = _files(_write(tmp_path / "other", seed=SEED + 1))
    assert all(other[name] != data for name, data in _files(written).items())


def test_labels_have_their_shapes_and_dtypes_and_nan_only_where_absent(written):
    for split, count in COUNTS.items():
        for index in range(count):
            labels = sequence_labels(written / split / f"{index:05d}.npz")
            hands = len(labels["track_id"])
            assert hands in (1, 2)
            sizes = {"T": FRAMES, "Hn": hands}
            for name, (shape, kind) in LABEL_SHAPES.items():
                array = labels[name]
                assert array.shape == tuple(sizes.get(d, d) for d in shape), name
                dtype = np.float32 if name == "vertices_m" else KIND_DTYPES[kind]
                assert array.dtype == dtype, name
            np.testing.assert_array_equal(labels["time_s"], np.arange(FRAMES) / 30)
            present = labels["present"]
            for name in ("joints_m", "vertices_m", "box_xyxy_px"):
                assert np.isfinite(labels[name][present]).all()
                assert np.isnan(labels[name][~present]).all()
            assert not labels["visibility"][~present].any()
            assert not labels["corrupted"][~present].any()
            # the labels drawn without rendering are the file's
            drawn = draw_labels(SEED, split, index, FRAMES, SMALL)
            for name, array in drawn.items():
                np.testing.assert_array_equal(array, labels[name], err_msg=name)


def test_video_decodes_to_the_frames_at_their_time_stamps(written):
    for split in ("validation", "evaluation"):
        for index in range(COUNTS[split]):
            with av.open(str(written / split / f"{index:05d}.mp4")) as container:
                stream = container.streams.video[0]
                assert stream.codec_context.name == "h264"
                assert stream.average_rate == 30
                decoded = list(container.decode(stream))
            assert len(decoded) == FRAMES
            assert [f.pts * f.time_base for f in decoded] == [
                Fraction(i, 30) for i in range(FRAMES)
            ]
            assert {(f.width, f.height, f.format.name) for f in decoded} == {(160, 120, "yuv420p")}
            # frame i is the rendered frame i (compared in 4 x 4 blocks: the noise averages out)
            video = np.stack([f.to_ndarray(format="rgb24") for f in decoded]).astype(float)
            rendered = np.stack(
                list(render_frames(draw_sequence(SEED, split, index, FRAMES, SMALL)))
            )
            blocks = (video - rendered).reshape(FRAMES, 30, 4, 40, 4, 3).mean((2, 4))
            assert np.sqrt((blocks**2).mean((1, 2, 3))).max() < 4.5


def test_projected_joints_land_on_the_rendered_hand():
    clean = replace(SMALL, corrupted_fraction=0.0, two_hand_rate=1.0)
    plan = draw_sequence(0, "evaluation", 0, 8, clean)
    labels = plan.labels()
    with_hands = np.stack(list(render_frames(plan)))
    behind = np.stack(list(render_frames(plan, hands=False)))
    changed = (with_hands != behind).any(-1)  # (T, H, W): the hands' pixels
    visible = labels["visibility"]
    assert visible.sum() > 100
    pixels = np.rint(plan.joints_2d_px).astype(int)
    t, h, j = np.nonzero(visible)
    tip = np.isin(j, TIPS)
    rows, cols = pixels[t, h, j, 1], pixels[t, h, j, 0]
    assert changed[t[~tip], rows[~tip], cols[~tip]].all()
    # a tip is a vertex at the surface: on the hand's silhouette, within a pixel of its pixels
    near = np.stack([binary_dilation(frame, np.ones((3, 3), bool)) for frame in changed])
    assert near[t[tip], rows[tip], cols[tip]].all()
    # and nothing changed far from the hands' boxes
    box = labels["box_xyxy_px"]
    cols, rows = np.meshgrid(np.arange(160), np.arange(120))
    for i in range(len(changed)):
        far = np.ones((120, 160), dtype=bool)
        for x0, y0, x1, y1 in box[i][labels["present"][i]]:
            span = max(x1 - x0, y1 - y0)
            far &= ~(
                (cols > x0 - span) & (cols < x1 + span) & (rows > y0 - span) & (rows < y1 + span)
            )
        assert far.any() and not changed[i][far].any()


@pytest.fixture(scope="module")
def moving():
    """Labels of a few 3-s sequences at 30 fps (no rendering)."""
    return [draw_sequence(1, "training", i, 90, SMALL) for i in range(6)]


def test_speeds_within_the_documented_bounds(moving):
    fastest_wrist = 0.0
    for plan in moving:
        step = np.linalg.norm(np.diff(plan.joints_m, axis=0), axis=-1) * plan.config.fps
        assert step[..., 0].max() <= MAX_WRIST_SPEED_M_S * 1.001
        assert step.max() <= JOINT_SPEED_BOUND_M_S
        angles = plan.mano_pose[..., 3:].reshape(len(plan.time_s), -1, 15, 3)
        turn = np.linalg.norm(np.diff(angles, axis=0), axis=-1) * plan.config.fps
        assert turn.max() <= MAX_JOINT_ANGLE_SPEED_RAD_S * 1.001
        fastest_wrist = max(fastest_wrist, step[..., 0].max())
    assert fastest_wrist > 0.1  # the hands do move


def test_bone_lengths_are_constant_within_a_track(moving):
    for plan in moving:
        labels = plan.labels()
        for h in range(plan.num_hands):
            joints = labels["joints_m"][labels["present"][:, h], h]
            lengths = np.stack(
                [np.linalg.norm(joints[:, c] - joints[:, p], axis=-1) for p, c in BONES], axis=1
            )
            spread = lengths.std(0)
            tips = np.array([c in TIPS for _, c in BONES])
            assert spread[~tips].max() < 1e-6  # rigid MANO bones (float32 posing)
            assert spread[tips].max() < 5e-4  # a tip is a skinned vertex, not a joint


def test_a_third_of_the_frames_is_corrupted_in_episodes():
    config = replace(SMALL, fps=10)  # 15 s per sequence: many episodes for the frames drawn
    plans = [draw_sequence(2, "training", i, 150, config) for i in range(12)]
    corrupted = np.concatenate([p.labels()["corrupted"][p.present] for p in plans])
    assert 0.23 < corrupted.mean() < 0.37
    lengths = [n for p in plans for start, n in _runs(p.severity > 0) if 0 < start < 150 - n]
    assert len(lengths) > 25
    assert min(lengths) >= 3  # an episode lasts at least 0.3 s: 3 frames at 10 fps
    assert 7 <= np.mean(lengths) <= 12  # U(0.3, 1.5) s
    severity = np.concatenate([p.severity[p.severity > 0] for p in plans])
    assert abs(severity.mean() - 0.5) < 0.06 and abs(severity.std() - 0.25) < 0.05  # Beta(1.3, 1.3)
    clean = replace(config, corrupted_fraction=0.0)
    labels = draw_labels(2, "training", 0, 150, clean)
    assert not labels["corrupted"].any() and not labels["occluded"].any()
    assert not labels["blur_px"].any() and not labels["severity"].any()


def test_hands_that_enter_or_leave_are_absent_while_out_of_view():
    config = replace(SMALL, enter_exit_rate=1.0, fps=10)
    for index in range(4):
        plan = draw_sequence(3, "training", index, 100, config)
        labels = plan.labels()
        present = labels["present"]
        assert present.any(0).all() and (~present).any(0).all()  # each hand: in and out of view
        cols, rows = np.rint(plan.joints_2d_px[..., 0]), np.rint(plan.joints_2d_px[..., 1])
        inside = (cols >= 0) & (cols < 160) & (rows >= 0) & (rows < 120)
        np.testing.assert_array_equal(present, inside.any(-1))
    steady = draw_labels(3, "training", 0, 100, replace(config, enter_exit_rate=0.0))
    assert steady["present"].all()


def test_two_hands_keep_apart():
    config = replace(SMALL, two_hand_rate=1.0)
    for index in range(8):
        labels = draw_labels(4, "training", index, 60, config)
        np.testing.assert_array_equal(labels["is_right"], [True, False])
        both = labels["present"].all(1)
        (left_box, right_box) = labels["box_xyxy_px"][both].transpose(1, 0, 2)
        assert (left_box[:, 2] < right_box[:, 0]).all()  # the right hand in the image's left half


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"fps": 0}, "fps must be in [1, 240], got 0"),
        ({"fps": 29.97}, "fps must be an integer, got 29.97"),
        ({"width": 161}, "width must be even (yuv420p), got 161"),
        ({"height": 4096}, "height must be in [32, 2048], got 4096"),
        ({"two_hand_rate": 1.5}, "two_hand_rate must be in [0, 1], got 1.5"),
        ({"corrupted_fraction": float("nan")}, "corrupted_fraction must be finite, got nan"),
        ({"occluder_scale": -1.0}, "occluder_scale must be in [0, 10], got -1.0"),
    ],
)
def test_config_refuses_values_out_of_range(change, message):
    with pytest.raises(ValueError) as error:
        SequenceConfig(**change)
    assert str(error.value) == message


def test_defaults_are_the_demo_scene():
    assert SequenceConfig().scene() == SCENES["front-occluded"]


def test_loader_refuses_a_bad_file(written, tmp_path):
    labels = sequence_labels(written / "training" / "00000.npz")
    short = dict(labels, joints_m=labels["joints_m"][:, :, :20])
    np.savez(tmp_path / "short.npz", **short)
    with pytest.raises(InputError, match=r"joints_m: expected shape \(12, \d, 21, 3\)"):
        sequence_labels(tmp_path / "short.npz")
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in labels.items() if k != "present"})
    with pytest.raises(InputError, match="missing label arrays: present"):
        sequence_labels(tmp_path / "missing.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        sequence_labels(tmp_path / "text.npz")


def test_a_failed_run_leaves_nothing(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sequences, "write_video", broken)
    out = tmp_path / "video"
    with pytest.raises(OSError, match="No space left"):
        generate_sequences(out, 0, 1, 0, frames=4, config=SMALL)
    assert not list(tmp_path.iterdir())
    (out / "x").mkdir(parents=True)
    with pytest.raises(InputError, match="not empty"):
        generate_sequences(out, 1, frames=4, config=SMALL)


def test_the_command_writes_the_layout(tmp_path, capsys):
    out = tmp_path / "video"
    argv = ["synth", "--out", str(out), "--sequences", "1", "--n-val", "2", "--n-eval", "1",
            "--frames", "4", "--fps", "12", "--width", "64", "--height", "48", "--seed", "3",
            "--quiet"]  # fmt: skip
    assert main(argv) == 0
    assert "wrote 1 training, 2 validation and 1 evaluation sequences of 4 frames" in (
        capsys.readouterr().out
    )
    assert {str(p) for p in _files(out)} == {
        "sequences.json", "training/00000.npz", "validation/00000.npz", "validation/00000.mp4",
        "validation/00001.npz", "validation/00001.mp4", "evaluation/00000.npz",
        "evaluation/00000.mp4",
    }  # fmt: skip
    manifest = json.loads((out / "sequences.json").read_text())
    assert (manifest["seed"], manifest["fps"], manifest["width"], manifest["height"]) == (
        3,
        12,
        64,
        48,
    )
    labels = sequence_labels(out / "evaluation" / "00000.npz")
    np.testing.assert_array_equal(labels["time_s"], np.arange(4) / 12)


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--sequences", "1", "--frames", "1"], "--frames must be in [2, 9000], got 1"),
        (["--sequences", "1", "--width", "33"], "--width must be even (yuv420p), got 33"),
        (["--sequences", "1", "--fps", "0"], "--fps must be in [1, 240], got 0"),
        (["--sequences", "-1"], "--sequences must be at least 0, got -1"),
        (["--sequences", "1", "--n-val", "-2"], "--n-val must be at least 0, got -2"),
        (["--sequences", "0"], "--sequences, --n-val and --n-eval are all 0: nothing to write"),
        (["--sequences", "1", "--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
        (["--sequences", "1", "--n", "3"],
         "--n counts images; with --sequences give the training sequences there"),
        (["--sequences", "1", "--size", "64"],
         "--size applies to images; give --width and --height with --sequences"),
        (["--sequences", "1", "--occluder-scale", "3"],
         "--occluder-scale applies to images, not --sequences"),
        (["--n", "2", "--frames", "10"], "--frames applies to --sequences only"),
        ([], "the following arguments are required: --n (or --sequences)"),
    ],
)  # fmt: skip
def test_the_command_refuses_bad_arguments_in_one_line(tmp_path, capsys, flags, expected):
    out = tmp_path / "video"
    assert main(["synth", "--out", str(out), "--quiet", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"handuq synth: error: {expected}"
    assert not list(tmp_path.iterdir())


def test_visibility_follows_the_occluders(moving):
    for plan in moving:
        labels = plan.labels()
        occluded, present = labels["occluded"], labels["present"]
        assert not (occluded & ~labels["corrupted"]).any()  # occluders come in episodes only
        hidden = present[..., None] & ~labels["visibility"]
        assert hidden[occluded].any(-1).all()  # an occluded hand has a hidden joint
    assert sum(p.labels()["occluded"].sum() for p in moving) > 0


def test_blur_follows_the_hands_image_speed():
    config = replace(SMALL, corrupted_fraction=0.9, width=320, height=240)
    exposures = []
    for index in range(5):
        plan = draw_sequence(6, "training", index, 90, config)
        assert not plan.blur_px[plan.severity == 0].any()
        velocity = np.gradient(plan.joints_2d_px, axis=0).mean(2) * config.fps  # (T, Hn, 2)
        speed = np.where(plan.present, np.linalg.norm(velocity, axis=-1), 0).max(1)
        blurred = plan.blur_px > 0
        if blurred.any():
            exposure = plan.blur_px[blurred] / speed[blurred]  # one exposure time per sequence
            np.testing.assert_allclose(exposure, exposure[0], rtol=1e-9)
            exposures.append(exposure[0])
    assert len(set(exposures)) >= 3
    assert all(0.5 / 30 <= e <= 1 / 30 for e in exposures)


def test_occluders_slide_across_their_hand(moving):
    slides = 0
    for plan in moving:
        offsets: dict[int, list] = {}
        for i, frame in enumerate(plan.occluders):
            for occ in frame:
                target = plan.joints_2d_px[i, occ["hand"], occ["joints"]]
                offsets.setdefault(occ["seed"], []).append((occ["points_px"] - target)[0])
        for path in (np.array(p) for p in offsets.values() if len(p) >= 3):
            direction = path[-1] - path[0]
            assert np.linalg.norm(direction) > 1.0  # it moves relative to the hand
            along = path @ direction
            assert (np.diff(along) > 0).all()  # one way, across
            slides += 1
    assert slides >= 3
