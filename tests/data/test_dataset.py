"""HandDataset / MixedDataset: the sample dict contract, corrupt images, mixing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD, HandDataset, MixedDataset
from handuq.data.freihand import FreiHAND
from handuq.errors import InputError

from .fixtures import write_freihand

MEAN = np.zeros(45)
CONTRACT = {
    "img": (3, 32, 32),
    "joints_m": (21, 3),
    "joints_2d_px": (21, 2),
    "joints_2d_crop": (21, 2),
    "vertices_m": (778, 3),
    "mano_global_orient": (3,),
    "mano_hand_pose": (45,),
    "mano_betas": (10,),
    "K": (3, 3),
    "box_center_px": (2,),
    "box_size_px": (),
    "is_right": (),
    "mask_joints_3d": (21,),
    "mask_joints_2d": (21,),
    "has_vertices": (),
    "has_mano": (),
    "has_betas": (),
    "index": (),
}


def test_sample_dict_contract_and_collation(tmp_path):
    write_freihand(tmp_path, n=3)
    ds = HandDataset(FreiHAND(tmp_path, hands_mean=MEAN), crop_size=32)
    sample = ds[1]
    assert {k: tuple(v.shape) for k, v in sample.items()} == CONTRACT
    assert all(v.dtype == torch.float32 for k, v in sample.items() if k != "index")
    assert sample["index"].dtype == torch.int64 and sample["index"] == 1
    batch = torch.utils.data.default_collate([ds[0], ds[2]])
    assert batch["img"].shape == (2, 3, 32, 32)


def test_image_is_imagenet_normalised_crop(tmp_path):
    from PIL import Image

    write_freihand(tmp_path, n=1)
    # A flat grey image: every crop pixel inside the image is (128 / 255 - mean) / std.
    Image.fromarray(np.full((64, 64, 3), 128, np.uint8)).save(
        tmp_path / "training/rgb/00000000.jpg"
    )
    sample = HandDataset(FreiHAND(tmp_path, hands_mean=MEAN), crop_size=32)[0]
    centre = sample["img"][:, 16, 16].numpy()
    np.testing.assert_allclose(centre, (128 / 255 - IMAGE_MEAN) / IMAGE_STD, atol=0.03)


def test_corrupt_image_is_skipped_and_counted(tmp_path):
    write_freihand(tmp_path, n=3)
    (tmp_path / "training/rgb/00000001.jpg").write_bytes(b"not a jpeg")
    ds = HandDataset(FreiHAND(tmp_path, hands_mean=MEAN), crop_size=32)
    skipped = r"00000001.jpg: sample 1: not an image file .*\(skipped; 1 so far\)"
    with pytest.warns(UserWarning, match=skipped):
        sample = ds[1]
    assert sample["index"] == 2 and ds.skipped == 1
    strict = HandDataset(FreiHAND(tmp_path, hands_mean=MEAN), crop_size=32, on_corrupt="raise")
    with pytest.raises(InputError, match=r"00000001.jpg: sample 1: not an image file"):
        strict[1]
    (tmp_path / "training/rgb/00000002.jpg").unlink()
    with pytest.raises(InputError, match="00000002.jpg.*not found"):
        strict[2]


def test_training_augmentation_is_seeded_per_epoch(tmp_path):
    write_freihand(tmp_path, n=2)
    source = FreiHAND(tmp_path, hands_mean=MEAN)
    a = HandDataset(source, crop_size=32, train=True, seed=1)
    b = HandDataset(source, crop_size=32, train=True, seed=1)
    torch.testing.assert_close(a[0], b[0])
    before = a[0]["box_size_px"]
    a.set_epoch(1)
    assert a[0]["box_size_px"] != before
    assert (
        HandDataset(source, crop_size=32)[0]["box_size_px"]
        == HandDataset(source, crop_size=32)[0]["box_size_px"]
    )


def test_mixed_dataset_follows_weights(tmp_path):
    write_freihand(tmp_path / "a", n=4, seed=1)
    write_freihand(tmp_path / "b", n=4, seed=2)
    da = HandDataset(FreiHAND(tmp_path / "a", hands_mean=MEAN), crop_size=16)
    db = HandDataset(FreiHAND(tmp_path / "b", hands_mean=MEAN), crop_size=16)
    only_a = MixedDataset([da, db], [1.0, 0.0], length=6)
    joints_a = {tuple(np.round(da[i]["joints_m"].numpy()[0], 5)) for i in range(4)}
    assert all(tuple(np.round(only_a[i]["joints_m"].numpy()[0], 5)) in joints_a for i in range(6))
    mix = MixedDataset([da, db], [0.5, 0.5], length=40, seed=3)
    from_a = sum(tuple(np.round(mix[i]["joints_m"].numpy()[0], 5)) in joints_a for i in range(40))
    assert 8 < from_a < 32
    with pytest.raises(ValueError, match="weight"):
        MixedDataset([da], [1.0, 2.0])


def test_iteration_stops_at_the_end(tmp_path):
    write_freihand(tmp_path, n=3)
    ds = HandDataset(FreiHAND(tmp_path, hands_mean=MEAN), crop_size=32)
    assert [int(sample["index"]) for sample in ds] == [0, 1, 2]
    with pytest.raises(IndexError):
        ds[3]
