"""The tracker and ``handuq track`` on real videos of a rendered hand, with the shipped
checkpoint and the real detector: one id per hand, the side decided over the track, the causal
and offline fusion equal to the Kalman filter and smoother on the same observations, hands
that leave, and the command's files under a stop signal and a damaged video."""

import json
import os
import signal
import subprocess
import sys
import time

import av
import numpy as np
import pytest
from PIL import Image

from handuq.cli import main
from handuq.inference.detect import HandDetector
from handuq.inference.images import HandBox, Predictor
from handuq.inference.track_output import smooth_offline
from handuq.inference.tracker import DEFAULT_CHECKPOINT, Tracker, default_motion
from handuq.temporal.kalman import kalman_filter, rts_smoother

HEIGHT, WIDTH, HAND_PX = 240, 320, 128


@pytest.fixture(scope="module")
def hand_image(tmp_path_factory):
    """A front view the detector finds and calls left (MediaPipe's handedness on a rendered
    right palm): ``handuq synth`` seed 7, evaluation sample 5."""
    root = tmp_path_factory.mktemp("synth") / "data"
    args = ["synth", "--out", str(root), "--n", "0", "--n-eval", "6", "--seed", "7", "--size",
            "128", "--in-plane-deg", "0", "--tilt-std-deg", "0", "--back-view-rate", "0",
            "--quiet"]  # fmt: skip
    assert main(args) == 0
    return np.asarray(Image.open(root / "evaluation" / "rgb" / "00000005.jpg").convert("RGB"))


def clip_frames(hand_image, n, step_px=3, start_px=40):
    """``n`` frames of the hand moving right by ``step_px`` a frame over a grey background."""
    frames = []
    for i in range(n):
        frame = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
        x = start_px + step_px * i
        x0, x1 = max(x, 0), min(x + HAND_PX, WIDTH)
        if x1 > x0:
            frame[60 : 60 + HAND_PX, x0:x1] = hand_image[:, x0 - x : x1 - x]
        frames.append(frame)
    return frames


def write_clip(path, frames, fps=30):
    with av.open(str(path), "w", format="matroska") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.fixture(scope="module")
def predictor():
    return Predictor.from_checkpoint(DEFAULT_CHECKPOINT)


@pytest.fixture(scope="module")
def detector():
    return HandDetector(max_hands=2)


def _box(x0):
    return HandBox((x0 + 20.0, 75.0, x0 + 110.0, 180.0), True)


def test_causal_and_offline_fusion_are_the_kalman_filter_and_smoother(hand_image, predictor):
    """A track seeded with a box: the tracker's causal values are those of
    :func:`kalman_filter` on the track's own observations, and :func:`smooth_offline` gives
    :func:`rts_smoother`'s."""
    motion = default_motion("causal")
    tracker = Tracker(predictor, None, motion, smoother="causal")
    hands = []
    for i, frame in enumerate(clip_frames(hand_image, 8)):
        hands += tracker.update(frame, i / 30, boxes=[_box(40)] if i == 0 else None)
    assert [h.track_id for h in hands] == [0] * 8 and all(h.is_right for h in hands)
    time_s = np.array([h.time_s for h in hands])
    rel, rel_cov, wrist, wrist_cov = (np.stack([h.observation[k] for h in hands]) for k in range(4))
    causal = kalman_filter(time_s, rel, rel_cov, motion.hand)
    causal_wrist = kalman_filter(time_s, wrist, wrist_cov, motion.wrist)
    np.testing.assert_allclose(np.stack([h.fused_rel_m for h in hands]), causal.mean, atol=1e-12)
    np.testing.assert_allclose(np.stack([h.fused_rel_cov_m2 for h in hands]), causal.cov,
                               atol=1e-15)  # fmt: skip
    expected = causal_wrist.mean[:, None] + np.concatenate(
        [np.zeros((8, 1, 3)), causal.mean.reshape(8, 20, 3)], axis=1
    )
    np.testing.assert_allclose(np.stack([h.fused_joints_m for h in hands]), expected, atol=1e-12)
    block = causal_wrist.cov[:, None] + np.stack(
        [causal.cov[:, 3 * k : 3 * k + 3, 3 * k : 3 * k + 3] for k in range(20)], axis=1
    )
    np.testing.assert_allclose(np.stack([h.fused_joint_cov_m2 for h in hands])[:, 1:], block,
                               atol=1e-15)  # fmt: skip
    smooth_offline(hands, motion)
    offline = rts_smoother(time_s, rel, rel_cov, motion.hand)
    np.testing.assert_allclose(np.stack([h.fused_rel_m for h in hands]), offline.mean, atol=1e-12)
    assert np.abs(offline.mean - causal.mean).max() > 1e-6  # the smoother used later frames


def test_the_crop_follows_the_hand(hand_image, predictor):
    """The hand moves 3 px a frame; the crop box moves with it (the patch tracking), and the
    predicted wrist too."""
    tracker = Tracker(predictor, None, None, smoother="none")
    crops, wrists = [], []
    for i, frame in enumerate(clip_frames(hand_image, 12)):
        [hand] = tracker.update(frame, i / 30, boxes=[_box(40)] if i == 0 else None)
        crops.append(hand.prediction.box_xyxy_px)
        wrists.append(hand.prediction.joints_2d_px[0])
    np.testing.assert_allclose(np.diff(np.array(crops)[:, [0, 2]], axis=0), 3.0, atol=0.5)
    np.testing.assert_allclose(np.diff(np.array(crops)[:, [1, 3]], axis=0), 0.0, atol=0.5)
    np.testing.assert_allclose(wrists[-1][0] - wrists[0][0], 33.0, atol=4.0)


def test_a_hand_that_leaves_ends_its_track(hand_image, predictor):
    tracker = Tracker(predictor, None, None, smoother="none")
    counts = []
    for i, frame in enumerate(clip_frames(hand_image, 16, step_px=-14, start_px=40)):
        counts.append(len(tracker.update(frame, i / 30, boxes=[_box(40)] if i == 0 else None)))
    assert counts[0] == 1 and counts[-1] == 0
    assert counts == sorted(counts, reverse=True)  # once ended, the track is not revived


def test_two_boxes_on_one_hand_make_one_track(hand_image, predictor):
    tracker = Tracker(predictor, None, None, smoother="none")
    [frame] = clip_frames(hand_image, 1)
    hands = tracker.update(frame, 0.0, boxes=[_box(40), HandBox((62.0, 77.0, 148.0, 178.0))])
    assert [h.track_id for h in hands] == [0]


def test_the_detector_starts_the_track_and_the_side_is_decided_over_it(hand_image, predictor,
                                                                       detector):  # fmt: skip
    """MediaPipe calls this rendered right palm left (score 0.98); each detection adds at most
    1 nat to the side vote, the model's own uncertainty of the two readings of the crop more:
    the track is right from its first frame and never flips."""
    tracker = Tracker(predictor, detector, None, smoother="none", detect_every=3)
    frames = clip_frames(hand_image, 9, step_px=1, start_px=96)
    assert [h.is_right for h in detector.detect(frames[0])] == [False]
    sides = []
    for i, frame in enumerate(frames):
        hands = tracker.update(frame, i / 30)
        assert [h.track_id for h in hands] == [0]
        sides.append(hands[0].is_right)
    assert sides == [True] * 9


@pytest.fixture(scope="module")
def clip(hand_image, tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("video") / "clip.mkv",
                      clip_frames(hand_image, 12, step_px=1, start_px=96))  # fmt: skip


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.parametrize("smoother", ["offline", "causal"])
def test_track_writes_every_frame(clip, tmp_path, smoother, capsys):
    out = tmp_path / "out"
    args = ["track", str(clip), "--out", str(out), "--smoother", smoother, "--quiet",
            "--full-covariance"]  # fmt: skip
    assert main(args) == 0
    lines = _lines(out / "clip.jsonl")
    assert [line["frame"] for line in lines] == list(range(12))
    hands = [hand for line in lines for hand in line["hands"]]
    assert len(hands) >= 10 and {h["track_id"] for h in hands} == {0}
    assert {h["side"] for h in hands} == {"right"}
    hand = hands[-1]
    assert np.shape(hand["fused_rel_cov_m2"]) == (60, 60) and np.shape(hand["cov_m2"]) == (63, 63)
    summary = json.loads((out / "clip.json").read_text())
    assert summary["frames_written"] == 12 and summary["tracks"][0]["side_flips"] == 0
    with av.open(str(out / "clip_overlay.mp4")) as video:
        assert sum(1 for _ in video.decode(video=0)) == 12
    assert (out / "clip_sigma.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.iterdir()) == sorted(summary["files"].values())


def test_a_damaged_video_writes_the_frames_before_the_damage(hand_image, tmp_path, capsys):
    moving = clip_frames(hand_image, 60, step_px=1, start_px=60)
    frames = [f + np.random.default_rng(i).integers(0, 20, f.shape, dtype=np.uint8)
              for i, f in enumerate(moving)]  # fmt: skip
    path = write_clip(tmp_path / "cut.mkv", frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] + b"\x00" * 4096)
    out = tmp_path / "out"
    assert main(["track", str(path), "--out", str(out), "--quiet", "--no-overlay"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut.mkv: frame " in err[0] and "cannot decode" in err[0]
    done = int(err[0].split("frame ")[1].split(":")[0])
    assert 0 < done < 60
    assert [line["frame"] for line in _lines(out / "cut.jsonl")] == list(range(done))
    assert json.loads((out / "cut.json").read_text())["frames_written"] == done


def test_bad_inputs_are_one_line(tmp_path, capsys):
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    assert main(["track", str(text), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "notes.mp4: not a readable video" in err[0]
    assert main(["track", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o")]) == 2
    assert "missing.mp4: file not found" in capsys.readouterr().err


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_leaves_complete_files_for_the_frames_done(hand_image, tmp_path, signum):
    """Stopped part way through a long clip: exit 128 + signum, one line, and every file
    complete for the frames done (no temporary file left)."""
    path = write_clip(tmp_path / "long.mkv", clip_frames(hand_image, 240, step_px=0, start_px=96))
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "handuq.cli", "track", str(path), "--out", str(out), "--quiet",
         "--smoother", "causal"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        partial = list(out.glob(".long.jsonl.*")) if out.exists() else []
        if partial and partial[0].stat().st_size > 0:
            break
        time.sleep(0.05)
    assert process.poll() is None, "finished before the signal"
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signum
    assert len(err.strip().splitlines()) == 1
    lines = _lines(out / "long.jsonl")
    assert 0 < len(lines) < 240 and [line["frame"] for line in lines] == list(range(len(lines)))
    assert json.loads((out / "long.json").read_text())["frames_written"] == len(lines)
    with av.open(str(out / "long_overlay.mp4")) as video:
        assert sum(1 for _ in video.decode(video=0)) == len(lines)
    assert not [p for p in os.listdir(out) if p.startswith(".")]


def test_tracker_is_exported_at_the_top_level():
    import handuq

    assert handuq.Tracker is Tracker
