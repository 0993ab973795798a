"""FreiHAND loader on a folder in the real layout."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from handuq.data.freihand import FreiHAND, split_mano_params
from handuq.data.ho3d import HO3D
from handuq.errors import InputError

from .fixtures import write_freihand

MEAN = np.linspace(-0.2, 0.2, 45)


def test_reads_annotations_and_versions(tmp_path):
    data = write_freihand(tmp_path, n=3, versions=2)
    ds = FreiHAND(tmp_path, versions="all", hands_mean=MEAN)
    assert len(ds) == 6
    for i in range(6):
        a, k = i % 3, i // 3
        s = ds[i]
        assert s.index == a + 3 * k
        assert s.image_path == tmp_path / "training" / "rgb" / f"{a + 3 * k:08d}.jpg"
        np.testing.assert_array_equal(s.joints_m, data["xyz"][a])
        np.testing.assert_array_equal(s.vertices_m, data["verts"][a])
        np.testing.assert_array_equal(s.K, data["K"][a])
        mano = data["mano"][a, 0]
        np.testing.assert_array_equal(s.mano_global_orient, mano[:3])
        np.testing.assert_allclose(s.mano_hand_pose, mano[3:48] + MEAN)
        np.testing.assert_array_equal(s.mano_betas, mano[48:58])
        assert s.is_right and s.visibility is None


def test_subset_and_single_version(tmp_path):
    write_freihand(tmp_path, n=4, versions=2)
    assert [s.index for s in FreiHAND(tmp_path, hands_mean=MEAN, subset=[3, 1])] == [3, 1]
    assert len(FreiHAND(tmp_path, hands_mean=MEAN, subset=2, versions=(1,))) == 2
    assert FreiHAND(tmp_path, hands_mean=MEAN, subset=2, versions=(1,))[0].index == 4


def test_without_vertices(tmp_path):
    write_freihand(tmp_path, n=2)
    (tmp_path / "training_verts.json").write_text("corrupt, but not read")
    assert FreiHAND(tmp_path, hands_mean=MEAN, with_vertices=False)[0].vertices_m is None


def test_split_mano_params_layout():
    theta = np.arange(61.0)
    orient, pose, betas, trans = split_mano_params(theta)
    assert orient.tolist() == [0, 1, 2] and pose[0] == 3 and pose[-1] == 47
    assert betas.tolist() == list(range(48, 58)) and trans.tolist() == [58, 59, 60]


def test_missing_file_names_it(tmp_path):
    write_freihand(tmp_path, n=2)
    (tmp_path / "training_xyz.json").unlink()
    with pytest.raises(InputError, match="training_xyz.json"):
        FreiHAND(tmp_path, hands_mean=MEAN)


def test_wrong_count_names_file(tmp_path):
    data = write_freihand(tmp_path, n=3)
    (tmp_path / "training_K.json").write_text(json.dumps(data["K"][:2].tolist()))
    with pytest.raises(InputError, match="training_K.json.*expected 3 entries, got 2"):
        FreiHAND(tmp_path, hands_mean=MEAN)


def test_wrong_shape_and_bad_json_name_file(tmp_path):
    write_freihand(tmp_path, n=2)
    (tmp_path / "training_verts.json").write_text(json.dumps(np.zeros((2, 5, 3)).tolist()))
    with pytest.raises(InputError, match="training_verts.json.*shape"):
        FreiHAND(tmp_path, hands_mean=MEAN)
    (tmp_path / "training_verts.json").write_text("[[1, 2")
    with pytest.raises(InputError, match="training_verts.json.*malformed or truncated JSON"):
        FreiHAND(tmp_path, hands_mean=MEAN)


def test_expected_count_and_missing_images(tmp_path):
    write_freihand(tmp_path, n=2)
    with pytest.raises(InputError, match="expected 32560 entries"):
        FreiHAND(tmp_path, hands_mean=MEAN, expected_count=32560)
    with pytest.raises(InputError, match="rgb.*need 4 images, found 2"):
        FreiHAND(tmp_path, hands_mean=MEAN, versions=(1,))


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda: FreiHAND("unused", split="train"), "('training', 'evaluation'), got 'train'"),
        (lambda: HO3D("unused", split="training"), "('train', 'evaluation'), got 'training'"),
    ],
)
def test_unknown_split_is_refused_before_any_file_is_read(make, expected):
    with pytest.raises(ValueError, match=re.escape(f"split must be one of {expected}")):
        make()
