"""The hand detector (MediaPipe's models, handuq's pipeline) on real rendered scenes with known
hands: recall, box overlap, false hands, sides, and ``handuq predict`` without boxes."""

import json

import numpy as np
import pytest

from handuq.cli import main
from handuq.data.crop import hamer_box
from handuq.data.detection_scenes import detection_scenes
from handuq.evaluation.detection import box_iou_xyxy, score_detections
from handuq.inference.detect import MODEL_NAMES, HandDetector, detector_dir
from handuq.inference.palm_anchors import palm_anchors
from handuq.models import build_model, save_model_checkpoint

pytest.importorskip("ai_edge_litert")


@pytest.fixture(scope="module")
def detector():
    return HandDetector(num_threads=1)


@pytest.fixture(scope="module")
def scenes():
    return detection_scenes(24, seed=7)


@pytest.fixture(scope="module")
def found(detector, scenes):
    return [detector.detect(scene.image_rgb) for scene in scenes]


def test_anchors_are_mediapipe_s_2016_cell_centres():
    anchors = palm_anchors()
    assert anchors.shape == (2016, 2)
    assert np.allclose(anchors[:2], [[0.5 / 24, 0.5 / 24]] * 2)  # stride 8, 2 per cell
    assert np.allclose(anchors[1152:1158], [[0.5 / 12, 0.5 / 12]] * 6)  # stride 16, 3 layers
    assert np.allclose(anchors[-1], [11.5 / 12, 11.5 / 12])


def test_detection_scores_meet_the_measured_thresholds(scenes, found):
    """Thresholds a little under this fixed set's measurement (recall 0.45, mean IoU 0.37, no
    false hand, the side of 3 of 3 back views; benchmarks/RESULTS_detect.md has the 200-scene
    numbers). Sides are scored on back views, where the procedural hand looks like the back
    MediaPipe's models expect (its palm reads as a back too, so palm views get the other side)."""
    scores = score_detections(scenes, found)
    assert scores.hands >= 15
    assert scores.recall >= 0.4
    assert scores.mean_iou >= 0.33
    assert scores.false_per_empty_image <= 0.1
    assert scores.back_hands_matched >= 3 and scores.side_accuracy_back >= 2 / 3


def test_the_crop_holds_the_whole_hand(scenes, found):
    """The keypoint box, expanded by predict's default rescale factor 2.0, covers the hand's
    whole silhouette box for every hand found."""
    checked = 0
    for scene, hands in zip(scenes, found, strict=True):
        for truth in scene.hands:
            overlaps = [box_iou_xyxy(truth.joints_box_xyxy_px, h.box_xyxy_px) for h in hands]
            if max(overlaps, default=0.0) < 0.5:
                continue
            centre, size = hamer_box(np.array(hands[int(np.argmax(overlaps))].box_xyxy_px), 2.0)
            x0, y0, x1, y1 = truth.box_xyxy_px
            assert centre[0] - size / 2 <= x0 and x1 <= centre[0] + size / 2
            assert centre[1] - size / 2 <= y0 and y1 <= centre[1] + size / 2
            checked += 1
    assert checked >= 8


def test_sides_follow_the_unmirrored_photo_and_flip_with_the_image(detector):
    """Scene 5 of seed 1 has a left and a right hand seen from the back (MediaPipe 0.10.14's
    own pipeline calls them "Right" and "Left": it assumes a mirrored selfie image). Mirroring
    the image swaps the sides."""
    [scene] = detection_scenes(6, seed=1)[5:]
    hands = detector.detect(scene.image_rgb)
    assert len(hands) == len(scene.hands) == 2
    for truth in scene.hands:
        hand = max(hands, key=lambda h: box_iou_xyxy(truth.joints_box_xyxy_px, h.box_xyxy_px))
        assert hand.is_right == truth.is_right and hand.side_score > 0.8
    mirrored = detector.detect(np.ascontiguousarray(scene.image_rgb[:, ::-1]))
    width = scene.image_rgb.shape[1]
    for hand in hands:
        x0, y0, x1, y1 = hand.box_xyxy_px
        flipped = (width - 1 - x1, y0, width - 1 - x0, y1)
        twin = max(mirrored, key=lambda h: box_iou_xyxy(flipped, h.box_xyxy_px))
        assert box_iou_xyxy(flipped, twin.box_xyxy_px) > 0.8 and twin.is_right != hand.is_right


def test_max_hands_caps_the_hands(detector):
    [scene] = detection_scenes(6, seed=1)[5:]
    assert len(HandDetector(max_hands=1, num_threads=1).detect(scene.image_rgb)) == 1
    with pytest.raises(ValueError, match="max_hands"):
        HandDetector(max_hands=0)


def test_cli_predict_detects_hands_and_reports_an_image_without_any(tmp_path, capsys):
    from PIL import Image

    scenes = detection_scenes(6, seed=1)
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(scenes[5].image_rgb).save(folder / "two.png")
    Image.fromarray(scenes[0].image_rgb).save(folder / "none.png")  # a hand-free scene
    assert not scenes[0].hands
    checkpoint = tmp_path / "tiny.ckpt"
    save_model_checkpoint(build_model("tiny"), checkpoint)
    out = tmp_path / "out"
    argv = ["predict", str(folder), "--checkpoint", str(checkpoint), "--full-covariance"]
    code = main([*argv, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "wrote 2 image(s), 2 hand(s) (1 without a hand)" in captured.out
    assert json.loads((out / "none.json").read_text()) == []
    hands = json.loads((out / "two.json").read_text())
    assert sorted(h["side"] for h in hands) == ["left", "right"]
    assert all(0.5 <= h["detector_score"] <= 1 for h in hands)
    assert all(len(h["joints_m"]) == 21 and len(h["vertices_m"]) == 778 for h in hands)
    for hand in hands:  # the full 63 x 63 covariance and its per-joint blocks agree
        cov = np.asarray(hand["cov_m2"])
        blocks = np.asarray(hand["joint_cov_m2"])
        assert cov.shape == (63, 63) and blocks.shape == (21, 3, 3)
        np.testing.assert_allclose(cov[:3, :3], blocks[0], rtol=1e-5, atol=1e-12)
    assert (out / "two.png").stat().st_size > 0 and (out / "none.png").is_file()


def test_without_the_detection_runtime_only_unboxed_photos_need_it(tmp_path, capsys, monkeypatch):
    """With ``ai_edge_litert`` missing: photos without ``--boxes`` are one line naming the extra
    to install, exit 2, before the checkpoint is read (a missing checkpoint is not reached);
    photos that ``--boxes`` covers, or ``--whole-image``, run without the runtime. Catches the
    import error escaping as a traceback, and the detector built when no photo needs it."""
    import sys

    from PIL import Image

    monkeypatch.setitem(sys.modules, "ai_edge_litert", None)
    monkeypatch.setitem(sys.modules, "ai_edge_litert.interpreter", None)
    photo = tmp_path / "hand.png"
    Image.fromarray(detection_scenes(6, seed=1)[5].image_rgb).save(photo)
    out = tmp_path / "out"
    missing = ["predict", str(photo), "--checkpoint", str(tmp_path / "absent.ckpt")]
    assert main([*missing, "--out", str(out)]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "handuq predict: error: hand detection needs ai-edge-litert: pip install 'handuq[detect]'"
    ]
    checkpoint = tmp_path / "tiny.ckpt"
    save_model_checkpoint(build_model("tiny"), checkpoint)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"hand.png": [[100, 100, 300, 300]]}))
    for extra in (["--boxes", str(boxes)], ["--whole-image"]):
        argv = ["predict", str(photo), "--checkpoint", str(checkpoint), "--out", str(out)]
        assert main([*argv, *extra]) == 0, capsys.readouterr().err
        assert len(json.loads((out / "hand.json").read_text())) == 1


def test_an_altered_model_file_is_refused_by_its_manifests_sha256(tmp_path, monkeypatch):
    """A shipped model changed by one byte (or missing) is one line naming the file and the
    sha256 its manifest records, before the runtime reads it. Catches the digest check
    dropped."""
    import shutil

    import handuq.inference.detect as detect
    from handuq.errors import InputError
    from handuq.fileio import read_json

    for name in detect.MODEL_NAMES:
        for suffix in (".tflite", ".json"):
            shutil.copy(detect.detector_dir() / f"{name}{suffix}", tmp_path / f"{name}{suffix}")
    palm = tmp_path / "palm_detection_full.tflite"
    data = bytearray(palm.read_bytes())
    data[len(data) // 2] ^= 0xFF
    palm.write_bytes(bytes(data))
    monkeypatch.setattr(detect, "detector_dir", lambda: tmp_path)
    expected = read_json(tmp_path / "palm_detection_full.json")["sha256"]
    with pytest.raises(InputError) as info:
        HandDetector(num_threads=1)
    assert (
        str(info.value) == f"{palm}: sha256 differs from its manifest's {expected}: a damaged file"
    )
    palm.unlink()
    with pytest.raises(InputError) as info:
        HandDetector(num_threads=1)
    assert str(info.value) == (
        f"{palm}: missing (its manifest palm_detection_full.json has sha256 {expected})"
    )


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_each_detector_model_has_a_manifest_like_the_shipped_checkpoints(name):
    """The manifest beside each ``.tflite`` (read by the code that checks the checkpoints')
    names its file, with its size, the command that extracted it and its licence."""
    from handuq.fileio import read_json, sha256_file
    from handuq.weights import checked_file

    manifest = read_json(detector_dir() / f"{name}.json")
    path = checked_file(detector_dir() / f"{name}.json")
    assert path == detector_dir() / manifest["file"] == detector_dir() / f"{name}.tflite"
    assert (manifest["name"], manifest["sha256"]) == (name, sha256_file(path))
    assert manifest["bytes"] == path.stat().st_size
    assert manifest["command"].startswith("unzip ") and manifest["license"].startswith("Apache")
