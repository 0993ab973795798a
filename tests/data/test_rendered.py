"""Hands rendered on demand equal the generator's files, and their labels need no pixel."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.rendered import RenderedHands
from handuq.data.scenes import SCENES, get_scene
from handuq.data.synth import generate_dataset


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("rendered") / "synth"
    generate_dataset(root, 3, 3, seed=7, size_px=96, scene=SCENES["front"])
    return root


@pytest.mark.parametrize("split", ["training", "evaluation"])
def test_item_i_is_image_i_of_handuq_synth(files, split):
    on_disk = HandDataset(FreiHAND(files, split=split), crop_size=64)
    rendered = RenderedHands(3, seed=7, split=split, image_px=96, crop_size=64, scene="front")
    for i in range(3):
        a, b = rendered[i], on_disk[i]
        assert set(a) == set(b)
        for key in ("joints_m", "vertices_m", "mano_hand_pose", "mano_global_orient", "K"):
            torch.testing.assert_close(a[key], b[key], atol=1e-6, rtol=0)
        torch.testing.assert_close(a["visibility"], b["visibility"])
        # the same JPEG bytes; the crop box differs only by the files' 1e-7 m rounding
        assert float((a["img"] - b["img"]).abs().max()) < 1e-2


def test_labels_without_rendering_are_the_items_labels():
    rendered = RenderedHands(40, seed=3, split="evaluation", image_px=64, crop_size=64)
    joints = rendered.joints_m(chunk=16)
    assert joints.shape == (40, 21, 3)
    for i in (0, 17, 39):
        np.testing.assert_allclose(rendered[i]["joints_m"].numpy(), joints[i], atol=1e-6)
    np.testing.assert_allclose(rendered.joints_m(5), joints[:5], atol=1e-6)


def test_splits_seeds_and_scenes_draw_different_hands():
    first = RenderedHands(4, seed=0, image_px=64).joints_m()
    assert not np.allclose(first, RenderedHands(4, seed=1, image_px=64).joints_m())
    assert not np.allclose(first, RenderedHands(4, split="evaluation", image_px=64).joints_m())
    front = RenderedHands(4, seed=0, image_px=64, scene="front").joints_m()
    assert not np.allclose(first, front)


def test_augmentation_changes_with_the_epoch_not_the_hand():
    data = RenderedHands(2, image_px=64, crop_size=64, train=True)
    a = data[0]
    data.set_epoch(1)
    b = data[0]
    assert not torch.equal(a["img"], b["img"])
    torch.testing.assert_close(
        torch.linalg.norm(a["joints_m"] - a["joints_m"][:1], dim=-1),
        torch.linalg.norm(b["joints_m"] - b["joints_m"][:1], dim=-1),
        atol=1e-6, rtol=0,
    )  # fmt: skip


def test_survives_pickling_for_loader_workers():
    import pickle

    data = RenderedHands(2, image_px=64, crop_size=64)
    data[0]  # builds the hand layer in this process
    copy = pickle.loads(pickle.dumps(data))
    assert copy._hand is None
    torch.testing.assert_close(copy[1]["img"], data[1]["img"])


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_hands"):
        RenderedHands(0)
    with pytest.raises(ValueError, match="split"):
        RenderedHands(2, split="test")
    with pytest.raises(ValueError, match="valid scenes: freihand, front"):
        get_scene("side")
    with pytest.raises(IndexError):
        RenderedHands(2, image_px=64).raw(2)


def test_a_batch_read_at_once_equals_item_by_item_reads():
    data = RenderedHands(6, seed=2, image_px=64, crop_size=64, train=True)
    batch = data.__getitems__([4, 0, 5])
    for i, sample in zip([4, 0, 5], batch, strict=True):
        single = data[i]
        for key in single:
            torch.testing.assert_close(sample[key], single[key], atol=1e-5, rtol=0)
