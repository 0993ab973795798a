"""Tracked videos scored against their labels (``handuq.evaluation.tracks`` and ``handuq
evaluate --dataset sequences``), on labels and ``handuq track`` lines written here by hand.

Three videos at 30 fps, the truth moving at constant velocity (its own jitter is 0):

* ``00000`` (evaluation, 10 frames): hands 0 (right, clean) and 1 (left, corrupted), tracked
  as 7 and 8 that swap at frame 5 (2 ID switches); track 8 says "right" at frame 2 (a side
  error); an extra hand at frame 8 (a false hand); hand 1 unpredicted at frame 9 (a miss).
  Raw joints 1-20 are off the truth by 2 mm (hand 0) and 4 mm (hand 1); fused = truth.
* ``00001`` (evaluation, 10 frames, a stopped run of 6 lines): one hand, raw joints 1-20 off by
  2 mm plus 1 mm more at frame 2; no hand at frame 4; no fused output.
* ``00002`` (validation, 60 frames): raw and fused drawn from known Gaussians.
"""

import json
import shutil

import numpy as np
import pytest
from scipy import stats

from handuq.cli import main
from handuq.evaluation.tracks import evaluate_tracks, load_sequence_labels, wrist_relative_map
from handuq.topology import BONES

FPS = 30
MM = 1e-3
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
SIGMA2_M2 = 0.5e-6  # the raw per-coordinate variance of 00000 and 00001: (0.71 mm)^2
CHI2_95 = stats.chi2.ppf(0.95, 3)  # 7.815
WRIST_BONES = [k for k, (parent, _) in enumerate(BONES) if parent == 0]  # 5 bones


def _shape(seed: int) -> np.ndarray:
    """A hand ``(21, 3)`` about its wrist, metres (joints within a few cm)."""
    rng = np.random.default_rng(seed)
    shape = rng.normal(size=(21, 3)) * 0.03
    return shape - shape[0]


def _moving(shape: np.ndarray, start_m, frames: int) -> np.ndarray:
    """``(T, 21, 3)``: ``shape`` translated from ``start_m`` at 2 mm/frame along x."""
    t = np.arange(frames)[:, None, None]
    return shape + np.asarray(start_m) + t * np.array([2.0, 0.0, 0.0]) * MM


def _project(joints_m: np.ndarray) -> np.ndarray:
    uvw = joints_m @ K.T
    return uvw[..., :2] / uvw[..., 2:]


def _write_labels(path, joints_m, present, is_right, corrupted, **overrides):
    """A label ``.npz`` in ``handuq synth``'s layout; ``joints_m (T, Hn, 21, 3)``."""
    t, hn = present.shape
    joints = np.where(present[..., None, None], joints_m, np.nan)
    points = _project(np.where(present[..., None, None], joints_m, 1.0))
    boxes = np.concatenate([points.min(-2), points.max(-2)], axis=-1)
    labels = {
        "time_s": np.arange(t) / FPS,
        "K": K,
        "track_id": np.arange(hn),
        "is_right": np.asarray(is_right),
        "present": present,
        "joints_m": joints,
        "vertices_m": np.zeros((t, hn, 778, 3), np.float32),
        "box_xyxy_px": np.where(present[..., None], boxes, np.nan),
        "visibility": np.ones((t, hn, 21), bool),
        "severity": np.where(corrupted, 0.5, 0.0),
        "occluded": np.zeros((t, hn), bool),
        "blur_px": np.zeros(t),
        "corrupted": corrupted,
        "mano_pose": np.zeros((t, hn, 48)),
        "betas": np.zeros((hn, 10)),
    }
    labels.update(overrides)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **labels)


def _record(track_id, is_right, joints_m, blocks_m2=None, cov_m2=None, fused=None):
    """One hand as ``handuq track`` writes it; ``fused``: ``(joints, blocks, rel_cov)``."""
    blocks = np.broadcast_to(SIGMA2_M2 * np.eye(3), (21, 3, 3)) if blocks_m2 is None else blocks_m2
    record = {
        "track_id": track_id,
        "side": "right" if is_right else "left",
        "is_right": is_right,
        "detected": True,
        "box_xyxy_px": [0.0, 0.0, 1.0, 1.0],
        "K": K.tolist(),
        "joints_m": joints_m.tolist(),
        "joint_cov_m2": blocks.tolist(),
        "joints_2d_px": _project(joints_m).tolist(),
    }
    if cov_m2 is not None:
        record["cov_m2"] = cov_m2.tolist()
    if fused is not None:
        joints, fused_blocks, rel_cov = fused
        record.update(
            fused_joints_m=joints.tolist(),
            fused_joint_cov_m2=fused_blocks.tolist(),
            fused_joints_2d_px=_project(joints).tolist(),
            fused_joint_cov_2d_px2=np.broadcast_to(np.eye(2), (21, 2, 2)).tolist(),
        )
        if rel_cov is not None:
            record["fused_rel_cov_m2"] = rel_cov.tolist()
    return record


def _write_lines(path, frames):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [json.dumps({"frame": t, "time_s": t / FPS, "hands": hands})
             for t, hands in enumerate(frames)]  # fmt: skip
    path.write_text("".join(line + "\n" for line in lines))


def _offset(joints_m: np.ndarray, offset_mm: float) -> np.ndarray:
    """``joints_m`` with joints 1-20 moved by ``offset_mm`` along (1, 2, 2) / 3."""
    moved = joints_m.copy()
    moved[..., 1:, :] += np.array([1.0, 2.0, 2.0]) / 3.0 * offset_mm * MM
    return moved


def _swap_video(root, tracks):
    t = 10
    gt = np.stack([_moving(_shape(0), [-0.15, 0.0, 0.5], t),
                   _moving(_shape(1), [0.12, 0.0, 0.5], t)], axis=1)  # fmt: skip
    present = np.ones((t, 2), bool)
    corrupted = np.zeros((t, 2), bool)
    corrupted[:, 1] = True
    _write_labels(root / "evaluation" / "00000.npz", gt, present, [True, False], corrupted)
    cov = SIGMA2_M2 * np.eye(63)
    fused_blocks = np.broadcast_to(SIGMA2_M2 * np.eye(3), (21, 3, 3))
    frames = []
    for f in range(t):
        ids = (7, 8) if f < 5 else (8, 7)
        hands = []
        for h, offset in ((0, 2.0), (1, 4.0)):
            if f == 9 and h == 1:
                continue  # a miss
            right = h == 0 or (f == 2 and h == 1)  # track 8 says right at frame 2
            fused = (gt[f, h], fused_blocks, SIGMA2_M2 * np.eye(60))
            hands.append(_record(ids[h], right, _offset(gt[f, h], offset), cov_m2=cov,
                                 fused=fused))  # fmt: skip
        if f == 8:  # a false hand, far from both
            hands.append(_record(9, True, _shape(2) + [0.0, -0.25, 0.5]))
        frames.append(hands)
    _write_lines(tracks / "00000.jsonl", frames)
    return gt


def _stopped_video(root, tracks):
    t = 10
    gt = _moving(_shape(3), [0.0, 0.05, 0.45], t)[:, None]
    _write_labels(root / "evaluation" / "00001.npz", gt, np.ones((t, 1), bool), [True],
                  np.zeros((t, 1), bool))  # fmt: skip
    raw = _offset(gt[:, 0], 2.0)
    raw[2] = _offset(gt[2, 0], 3.0)  # 1 mm more at frame 2, in the same direction
    frames = [[] if f == 4 else [_record(3, True, raw[f])] for f in range(6)]  # stops at 6
    _write_lines(tracks / "00001.jsonl", frames)
    return gt, raw


def _random_cov(rng, d: int, scale_m2: float) -> np.ndarray:
    a = rng.normal(size=(d, d)) / np.sqrt(d)
    return (a @ a.T + 0.3 * np.eye(d)) * scale_m2


def _gaussian_video(root, tracks):
    """60 frames whose raw and fused outputs are the truth plus draws of known Gaussians."""
    t, rng = 60, np.random.default_rng(5)
    gt = _moving(_shape(4), [-0.05, 0.0, 0.5], t)[:, None]
    _write_labels(root / "validation" / "00002.npz", gt, np.ones((t, 1), bool), [False],
                  np.zeros((t, 1), bool))  # fmt: skip
    raw_cov, rel_cov = _random_cov(rng, 63, 4e-6), _random_cov(rng, 60, 2e-6)
    wrist_cov = 1e-6 * np.eye(3)
    blocks = np.array([raw_cov[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)])
    fused_blocks = np.array([wrist_cov] + [wrist_cov + rel_cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3]
                                           for k in range(20)])  # fmt: skip
    raw = gt[:, 0] + rng.multivariate_normal(np.zeros(63), raw_cov, t).reshape(t, 21, 3)
    fused = gt[:, 0].copy()
    fused[:, 1:] += rng.multivariate_normal(np.zeros(60), rel_cov, t).reshape(t, 20, 3)
    frames = [[_record(0, False, raw[f], blocks, raw_cov, (fused[f], fused_blocks, rel_cov))]
              for f in range(t)]  # fmt: skip
    _write_lines(tracks / "00002.jsonl", frames)
    return gt[:, 0], raw, raw_cov, blocks, fused, rel_cov


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracked")
    seq, tracks = root / "seq", root / "tracks"
    manifest = {"seed": 0, "fps": FPS, "width": 640, "height": 480, "scene": {},
                "splits": {"training": [], "validation": ["00002"],
                           "evaluation": ["00000", "00001"]}}  # fmt: skip
    seq.mkdir()
    (seq / "sequences.json").write_text(json.dumps(manifest))
    return {
        "root": root, "seq": seq, "tracks": tracks,
        "swap": _swap_video(seq, tracks), "stopped": _stopped_video(seq, tracks),
        "gaussian": _gaussian_video(seq, tracks),
    }  # fmt: skip


@pytest.fixture(scope="module")
def metrics(videos):
    return evaluate_tracks(videos["seq"], "evaluation", videos["tracks"])


def _spread_mm(joints_m: np.ndarray) -> float:
    """Mean over bones of the population std of the bone's length, mm, written out."""
    lengths = np.array([[np.linalg.norm(frame[c] - frame[p]) for p, c in BONES]
                        for frame in joints_m])  # fmt: skip
    return float(np.mean(np.std(lengths, axis=0)) / MM)


def test_errors_split_by_corrupted_frames(metrics):
    swap, stopped = metrics["sequences"]["00000"], metrics["sequences"]["00001"]
    raw = swap["raw"]
    assert raw["num_hands"] == {"all": 19, "corrupted": 9, "clean": 10}
    assert raw["rr_mpjpe_mm"]["clean"] == pytest.approx(2.0, abs=1e-9)
    assert raw["rr_mpjpe_mm"]["corrupted"] == pytest.approx(4.0, abs=1e-9)
    assert raw["rr_mpjpe_mm"]["all"] == pytest.approx(56 / 19, abs=1e-9)
    assert stopped["raw"]["rr_mpjpe_mm"]["all"] == pytest.approx(11 / 5, abs=1e-9)
    assert stopped["raw"]["rr_mpjpe_mm"]["corrupted"] is None
    pooled = metrics["pooled"]["raw"]
    assert pooled["rr_mpjpe_mm"]["all"] == pytest.approx((56 + 11) / 24, abs=1e-9)
    assert pooled["rr_mpjpe_mm"]["clean"] == pytest.approx((20 + 11) / 15, abs=1e-9)
    fused = swap["fused"]
    assert fused["rr_mpjpe_mm"]["all"] == pytest.approx(0.0, abs=1e-9)
    assert fused["pa_mpjpe_mm"]["all"] == pytest.approx(0.0, abs=1e-5)
    assert raw["pa_mpjpe_mm"]["all"] > 0.1


def test_acceleration_jitter_and_bone_spread_per_segment(metrics, videos):
    swap, stopped = metrics["sequences"]["00000"], metrics["sequences"]["00001"]
    assert swap["fused"]["accel_error_mm"] == pytest.approx(0.0, abs=1e-9)
    assert swap["raw"]["accel_error_mm"] == pytest.approx(0.0, abs=1e-9)  # constant offsets
    assert swap["raw"]["num_segments"] == 4  # each hand split by the swap at frame 5
    # 00001: segments frames 0-3 and 5 (no hand at 4); the 1 mm bump at frame 2 gives 1 and 2
    # mm/frame^2 at frames 1 and 2 (frame 3's second difference needs frame 4)
    assert stopped["raw"]["accel_error_mm"] == pytest.approx(1.5, abs=1e-9)
    assert stopped["raw"]["jitter_mm"] == pytest.approx(1.5, abs=1e-9)
    assert stopped["gt"]["jitter_mm"] == pytest.approx(0.0, abs=1e-9)
    assert stopped["raw"]["num_segments"] == 2
    # 11 zeros from 00000's four segments (3 + 3 + 3 + 2 interior frames), then 1 and 2
    assert metrics["pooled"]["raw"]["accel_error_mm"] == pytest.approx(3 / 13, abs=1e-9)
    _, raw = videos["stopped"]
    assert stopped["raw"]["bone_length_spread_mm"] == pytest.approx(_spread_mm(raw[:4]), rel=1e-9)
    assert stopped["raw"]["bone_length_spread_mm"] > 0.01
    # pooled: each segment of 2 frames or more weighs its frames (00000's four are rigid)
    pooled = metrics["pooled"]["raw"]["bone_length_spread_mm"]
    assert pooled == pytest.approx(4 * _spread_mm(raw[:4]) / (5 + 5 + 5 + 4 + 4), rel=1e-9)
    assert swap["fused"]["bone_length_spread_mm"] == pytest.approx(0.0, abs=1e-9)
    assert swap["gt"]["bone_length_spread_mm"] == pytest.approx(0.0, abs=1e-9)


def test_identity_counts_by_hand(metrics):
    identity = metrics["sequences"]["00000"]["identity"]
    expected = {"num_frames": 10, "num_gt": 20, "num_pred": 20, "matches": 19, "misses": 1,
                "false_hands": 1, "id_switches": 2, "side_flips": 4, "side_errors": 1}  # fmt: skip
    assert {key: identity[key] for key in expected} == expected
    assert identity["mota"] == pytest.approx(1 - 4 / 20)
    pooled = metrics["pooled"]["identity"]
    assert (pooled["num_gt"], pooled["matches"], pooled["misses"]) == (26, 24, 2)
    assert pooled["id_switches"] == 2 and pooled["num_frames"] == 16


def test_stopped_run_is_scored_on_its_frames(metrics):
    stopped = metrics["sequences"]["00001"]
    assert (stopped["num_frames"], stopped["num_frames_scored"]) == (10, 6)
    assert stopped["complete"] is False and metrics["sequences"]["00000"]["complete"] is True
    pooled = metrics["pooled"]
    assert pooled["incomplete"] == ["00001"] and pooled["num_sequences"] == 2
    assert (pooled["num_frames"], pooled["num_frames_scored"]) == (20, 16)
    assert stopped["fused"] is None and metrics["fps"] == FPS


def test_coverage_by_hand(metrics):
    raw = metrics["sequences"]["00000"]["raw"]["coverage"]
    # wrist-relative: A (s^2 I) A^T has blocks 2 s^2 I; |r|^2 / (2 s^2) = 4 (2 mm) or 16 (4 mm)
    rel = raw["wrist_relative"]
    assert rel["num_hands"] == 19 and rel["joint"] == pytest.approx([10 / 19] * 20)
    # bones between joints 1-20 have no residual; the 5 from the wrist carry the joint's
    assert rel["bone_pooled"] == pytest.approx((10 * 20 + 9 * 15) / 380)
    assert [rel["bone"][k] for k in WRIST_BONES] == pytest.approx([10 / 19] * 5)
    # camera frame, blocks s^2 I: the wrist is exact, joints 1-20 give 8 or 32 > 7.815
    camera = raw["camera_frame"]
    assert camera["joint"] == pytest.approx([1.0] + [0.0] * 20)
    assert "bone" not in camera and camera["source"].startswith("joint_cov_m2")
    fused = metrics["sequences"]["00000"]["fused"]["coverage"]
    assert fused["wrist_relative"]["joint_pooled"] == 1.0
    assert fused["wrist_relative"]["bone_pooled"] == 1.0
    assert fused["wrist_relative"]["source"] == "fused_rel_cov_m2"
    stopped = metrics["sequences"]["00001"]["raw"]["coverage"]
    assert stopped["wrist_relative"] is None  # no cov_m2 in the file: the blocks only
    assert stopped["camera_frame"]["num_hands"] == 5
    pooled = metrics["pooled"]["raw"]["coverage"]
    assert pooled["wrist_relative"]["num_hands"] == 19
    assert pooled["camera_frame"]["joint_pooled"] == pytest.approx(1 / 21)


def _mahalanobis_sq(residual: np.ndarray, cov: np.ndarray) -> float:
    return float(residual @ np.linalg.inv(cov) @ residual)


def test_coverage_of_known_gaussians(videos):
    gt, raw, raw_cov, blocks, fused, rel_cov = videos["gaussian"]
    result = evaluate_tracks(videos["seq"], "validation", videos["tracks"], names=["00002"])
    coverage = {out: result["pooled"][out]["coverage"] for out in ("raw", "fused")}
    a = wrist_relative_map()
    raw_rel_cov = a @ raw_cov @ a.T
    for output, joints, cov in (("raw", raw, raw_rel_cov), ("fused", fused, rel_cov)):
        joint_hits, bone_hits = np.zeros(20), np.zeros(20)
        for frame in range(len(gt)):
            r = (joints[frame, 1:] - joints[frame, 0]) - (gt[frame, 1:] - gt[frame, 0])
            for k in range(20):
                s = slice(3 * k, 3 * k + 3)
                joint_hits[k] += _mahalanobis_sq(r[k], cov[s, s]) <= CHI2_95
            for b, (parent, child) in enumerate(BONES):
                c = slice(3 * (child - 1), 3 * child)
                if parent == 0:
                    bone_r, bone_cov = r[child - 1], cov[c, c]
                else:
                    p = slice(3 * (parent - 1), 3 * parent)
                    bone_r = r[child - 1] - r[parent - 1]
                    bone_cov = cov[c, c] + cov[p, p] - cov[c, p] - cov[p, c]
                bone_hits[b] += _mahalanobis_sq(bone_r, bone_cov) <= CHI2_95
        got = coverage[output]["wrist_relative"]
        assert got["joint"] == pytest.approx(joint_hits / len(gt))
        assert got["bone"] == pytest.approx(bone_hits / len(gt))
        assert abs(got["joint_pooled"] - 0.95) < 0.04 and abs(got["bone_pooled"] - 0.95) < 0.04
    camera = coverage["raw"]["camera_frame"]
    hits = [[_mahalanobis_sq(raw[f, j] - gt[f, j], blocks[j]) <= CHI2_95 for j in range(21)]
            for f in range(len(gt))]  # fmt: skip
    assert camera["joint"] == pytest.approx(np.mean(hits, axis=0))


def test_labels_are_read_and_checked(videos, tmp_path):
    labels = load_sequence_labels(videos["seq"] / "evaluation" / "00000.npz")
    assert labels["joints_m"].shape == (10, 2, 21, 3) and labels["corrupted"][:, 1].all()
    assert "vertices_m" not in labels  # checked from its header, not read


def _run(*args):
    return main(["evaluate", "--dataset", "sequences", *map(str, args)])


def test_command_writes_metrics_and_report(videos, tmp_path, capsys):
    out = tmp_path / "eval"
    assert _run("--gt", videos["seq"], "--pred", videos["tracks"], "--out", out) == 0
    captured = capsys.readouterr()
    assert "00001.jsonl: 6 of 10 frames" in captured.err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["split"] == "evaluation" and set(metrics["sequences"]) == {"00000", "00001"}
    assert set(metrics["pooled"]) >= {"identity", "raw", "fused", "gt", "incomplete"}
    report = (out / "report.md").read_text()
    assert "| raw | 24 |" in report and "| fused | 19 |" in report
    assert _run("--gt", videos["seq"], "--pred", videos["tracks"], "--split", "validation",
                "--out", out) == 0  # fmt: skip
    assert set(json.loads((out / "metrics.json").read_text())["sequences"]) == {"00002"}


def _replace_line(path, number, text):
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


def _edit_hand(path, number, edit):
    lines = path.read_text().splitlines()
    record = json.loads(lines[number - 1])
    edit(record["hands"][0])
    lines[number - 1] = json.dumps(record)
    path.write_text("\n".join(lines) + "\n")


def _bad_labels(seq):
    path = seq / "evaluation" / "00000.npz"
    with np.load(path) as archive:
        labels = dict(archive)
    labels["joints_m"] = labels["joints_m"][:, :, :20]
    np.savez(path, **labels)


BAD_CASES = {
    "missing predictions": (
        lambda seq, tracks: (tracks / "00001.jsonl").unlink(),
        "00001.jsonl: no predictions for sequence 00001 of the evaluation split",
    ),
    "broken line": (
        lambda seq, tracks: _replace_line(tracks / "00000.jsonl", 3, '{"frame": 2, "ti'),
        "00000.jsonl: line 3: not valid JSON",
    ),
    "missing key": (
        lambda seq, tracks: _edit_hand(tracks / "00000.jsonl", 2, lambda h: h.pop("joints_m")),
        "00000.jsonl: line 2: hand 0: missing keys: joints_m",
    ),
    "boolean coordinate": (
        lambda seq, tracks: _edit_hand(
            tracks / "00000.jsonl", 1, lambda h: h["joints_m"][3].__setitem__(1, True)
        ),
        "line 1: hand 0: joints_m: a value that is not a number",
    ),  # fmt: skip
    "label shape": (
        lambda seq, tracks: _bad_labels(seq),
        "00000.npz: joints_m: expected shape (10, 2, 21, 3)",
    ),
    "frame order": (
        lambda seq, tracks: _replace_line(
            tracks / "00001.jsonl", 2, json.dumps({"frame": 5, "time_s": 5 / FPS, "hands": []})
        ),
        "00001.jsonl: line 2: frame: expected 1",
    ),
    "another video": (
        lambda seq, tracks: _replace_line(
            tracks / "00001.jsonl", 2, json.dumps({"frame": 1, "time_s": 1.0, "hands": []})
        ),
        "another video's predictions?",
    ),
    "negative variance": (
        lambda seq, tracks: _edit_hand(
            tracks / "00000.jsonl",
            1,
            lambda h: h.__setitem__("cov_m2", np.diag([1e-6, 1e-6, 1e-6] + [-1e-6] * 60).tolist()),
        ),
        "00000.jsonl: line 1: hand 0: cov_m2: a variance not in (0",
    ),  # fmt: skip
    "not positive definite": (
        lambda seq, tracks: _edit_hand(tracks / "00000.jsonl", 1, _indefinite),
        "00000.jsonl: line 1: hand 0: cov_m2: not positive definite",
    ),
}


def _indefinite(hand):
    cov = np.array(hand["cov_m2"])
    cov[3, 4] = cov[4, 3] = 3 * SIGMA2_M2  # joint 1's x and y: eigenvalues -s^2 and 5 s^2
    hand["cov_m2"] = cov.tolist()


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_is_one_line_exit_2(videos, tmp_path, capsys, case):
    seq, tracks = tmp_path / "seq", tmp_path / "tracks"
    shutil.copytree(videos["seq"], seq)
    shutil.copytree(videos["tracks"], tracks)
    edit, message = BAD_CASES[case]
    edit(seq, tracks)
    out = tmp_path / "eval"
    assert _run("--gt", seq, "--pred", tracks, "--out", out) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("handuq evaluate: error: "), err
    assert message in err[0]
    assert not (out / "metrics.json").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--split", "test"], "sequences.json: no split 'test'"),
        (["--uncertainty", "u.npz"], "--uncertainty does not apply to --dataset sequences"),
    ],
)
def test_bad_options_are_one_line_exit_2(videos, tmp_path, capsys, extra, message):
    args = ["--gt", videos["seq"], "--pred", videos["tracks"], "--out", tmp_path / "e", *extra]
    assert _run(*args) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and message in err[0], err


def test_split_is_refused_for_single_image_datasets(tmp_path, capsys):
    args = ["evaluate", "--gt", tmp_path, "--pred", tmp_path / "p.json", "--split", "evaluation",
            "--out", tmp_path / "e"]  # fmt: skip
    assert main(list(map(str, args))) == 2
    assert "--split applies to --dataset sequences only" in capsys.readouterr().err


def test_overlapping_hands_keep_their_tracks(tmp_path):
    """CLEAR-MOT's continuity, not the best IoU of the frame, decides which track scores which
    hand: two overlapping hands whose tracks drift towards each other keep them."""
    from handuq.evaluation import box_iou

    shape = _shape(6)
    permuted = shape[[0, *np.random.default_rng(0).permutation(np.arange(1, 21))]]
    a = shape + [0.0, 0.0, 0.5]
    width_m = np.ptp(a[:, 0])
    b = permuted + [0.4 * width_m, 0.0, 0.5]  # the same points, reordered: another hand
    shift = np.array([0.3 * width_m, 0.0, 0.0])
    seq, tracks = tmp_path / "seq", tmp_path / "tracks"
    gt = np.stack([np.stack([a, a]), np.stack([b, b])], axis=1)  # (2 frames, 2 hands)
    _write_labels(seq / "training" / "00000.npz", gt, np.ones((2, 2), bool), [True, True],
                  np.zeros((2, 2), bool))  # fmt: skip
    (seq / "sequences.json").write_text(json.dumps({"fps": FPS, "splits": {"training": ["00000"]}}))
    moved = [a + shift, b - shift]
    _write_lines(tracks / "00000.jsonl", [[_record(1, True, a), _record(2, True, b)],
                                          [_record(1, True, moved[0]),
                                           _record(2, True, moved[1])]])  # fmt: skip

    def box(joints):
        points = _project(joints)
        return np.concatenate([points.min(0), points.max(0)])

    iou = box_iou([box(a), box(b)], [box(moved[0]), box(moved[1])])
    assert (iou >= 0.3).all() and iou[0, 1] > iou[0, 0] and iou[1, 0] > iou[1, 1]  # the setup
    result = evaluate_tracks(seq, "training", tracks)["pooled"]
    assert result["identity"]["id_switches"] == 0 and result["identity"]["matches"] == 4
    assert result["raw"]["rr_mpjpe_mm"]["all"] == pytest.approx(0.0, abs=1e-9)


def test_a_smoother_without_a_covariance_is_scored_without_coverage(videos, tmp_path):
    """A smoother's tracks (the 1 euro filter, Savitzky-Golay) carry fused joints without a
    covariance: their errors are scored, their coverage is undefined."""
    lines = (videos["tracks"] / "00000.jsonl").read_text().splitlines()
    smoothed = []
    for line in lines:
        frame = json.loads(line)
        for hand in frame["hands"]:
            for key in ("fused_joint_cov_m2", "fused_joint_cov_2d_px2", "fused_rel_cov_m2"):
                hand.pop(key, None)
        smoothed.append(json.dumps(frame))
    tracks = tmp_path / "smoothed"
    tracks.mkdir()
    (tracks / "00000.jsonl").write_text("\n".join(smoothed) + "\n")
    fused = evaluate_tracks(videos["seq"], "evaluation", tracks, names=["00000"])["pooled"]["fused"]
    assert fused["rr_mpjpe_mm"]["all"] == pytest.approx(0.0, abs=1e-9)
    assert fused["coverage"]["wrist_relative"] is None
    assert fused["coverage"]["camera_frame"] is None
