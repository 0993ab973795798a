"""HO3D v2 loader and submission writer on a fixture in the real layout."""

from __future__ import annotations

import json
import os
import pickle
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handuq.data.dataset import HandDataset
from handuq.data.ho3d import HO3D, write_ho3d_submission
from handuq.errors import InputError
from handuq.geometry import ho3d_to_handuq_points
from handuq.topology import OPENPOSE_TO_HO3D

from .fixtures import write_ho3d


def test_train_frames_flip_and_reorder(tmp_path):
    metas = write_ho3d(tmp_path)
    ds = HO3D(tmp_path, "train")
    assert len(ds) == 2
    s = ds[1]
    meta = metas["train/SEQA/0001"]
    assert s.image_path == tmp_path / "train" / "SEQA" / "rgb" / "0001.png"
    for op_joint in range(21):
        slot = list(OPENPOSE_TO_HO3D).index(op_joint)
        x, y, z = meta["handJoints3D"][slot]
        np.testing.assert_allclose(s.joints_m[op_joint], [x, -y, -z])
    assert np.all(s.joints_m[:, 2] > 0)  # in front of an OpenCV camera
    np.testing.assert_array_equal(s.K, meta["camMat"])
    R_gl = Rotation.from_rotvec(meta["handPose"][:3]).as_matrix()
    R_cv = Rotation.from_rotvec(s.mano_global_orient).as_matrix()
    np.testing.assert_allclose(R_cv, np.diag([1.0, -1.0, -1.0]) @ R_gl, atol=1e-12)
    np.testing.assert_array_equal(s.mano_hand_pose, meta["handPose"][3:])
    np.testing.assert_array_equal(s.mano_betas, meta["handBeta"])


def test_evaluation_frames_have_box_and_no_joints(tmp_path):
    write_ho3d(tmp_path)
    s = HO3D(tmp_path, "evaluation")[0]
    assert s.joints_m is None
    np.testing.assert_array_equal(s.box_xyxy, [250.0, 180.0, 390.0, 330.0])
    sample = HandDataset(HO3D(tmp_path, "evaluation"), crop_size=32)[0]
    assert sample["img"].shape == (3, 32, 32)
    assert sample["mask_joints_3d"].sum() == 0 and sample["has_mano"] == 1
    np.testing.assert_allclose(sample["box_center_px"], [320.0, 255.0])


def test_submission_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    xyz = [rng.normal(size=(21, 3)) for _ in range(2)]
    verts = [rng.normal(size=(778, 3)) for _ in range(2)]
    path = write_ho3d_submission(xyz, verts, tmp_path / "sub" / "pred.zip")
    with zipfile.ZipFile(path) as archive:
        assert archive.namelist() == ["pred.json"]
        pred_xyz, pred_verts = json.loads(archive.read("pred.json"))
    assert len(pred_xyz) == 2 and np.shape(pred_verts) == (2, 778, 3)
    # Slot 1 is index_mcp (OpenPose 5), in OpenGL's frame (y and z negated).
    np.testing.assert_allclose(pred_xyz[0][1], xyz[0][5] * [1, -1, -1])
    np.testing.assert_allclose(ho3d_to_handuq_points(np.array(pred_xyz[1])), xyz[1])
    np.testing.assert_allclose(np.array(pred_verts[0]), verts[0] * [1, -1, -1])
    with pytest.raises(ValueError, match="frames"):
        write_ho3d_submission(xyz, verts[:1], tmp_path / "bad.zip")


def test_bad_inputs_name_the_file(tmp_path):
    write_ho3d(tmp_path)
    with pytest.raises(InputError, match="train.txt"):
        HO3D(tmp_path / "nowhere", "train")
    meta = tmp_path / "train" / "SEQA" / "meta" / "0000.pkl"
    meta.write_bytes(b"\x80\x04garbage")
    with pytest.raises(InputError, match="0000.pkl"):
        HO3D(tmp_path, "train")[0]
    meta.unlink()
    with pytest.raises(InputError, match="0000.pkl.*not found"):
        HO3D(tmp_path, "train")[0]
    (tmp_path / "evaluation.txt").write_text("SEQB-0000\n")
    with pytest.raises(InputError, match="evaluation.txt.*line 1"):
        HO3D(tmp_path, "evaluation")


@pytest.mark.parametrize("kind", ["fifo", "zero", "latin-1"])
def test_a_split_list_that_is_not_a_text_file_is_refused_at_once(tmp_path, kind):
    write_ho3d(tmp_path)
    listing = tmp_path / "train.txt"
    listing.unlink()
    if kind == "fifo":
        os.mkfifo(listing)  # was read for ever
    elif kind == "zero":
        os.symlink("/dev/zero", listing)  # was read until memory ran out
    else:
        listing.write_bytes(b"SEQA/0000\xff\n")
    with pytest.raises(InputError, match="train.txt"):
        HO3D(tmp_path, "train")


class _Exploit:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_malicious_meta_is_refused_and_not_run(tmp_path, monkeypatch):
    write_ho3d(tmp_path)
    monkeypatch.chdir(tmp_path)
    meta = tmp_path / "train" / "SEQA" / "meta" / "0000.pkl"
    meta.write_bytes(pickle.dumps({"handPose": _Exploit()}))
    with pytest.raises(InputError, match="0000.pkl"):
        HO3D(tmp_path, "train")[0]
    assert not (tmp_path / "pwned").exists()
