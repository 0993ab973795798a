"""HaMeR's training tars (``handuq.data.hamer_tars``) and mocap set (``handuq.data.mocap``).

The tars are written by :mod:`tests.data.hamer_tar_files` in HaMeR's layout; expectations are
computed by hand from the values written (which hands each filter keeps, where a crop pixel
comes from), or read with Python's ``tarfile`` as an independent parser.
"""

from __future__ import annotations

import io
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import tarfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD, HandDataset, MixedDataset
from handuq.data.freihand import FreiHAND
from handuq.data.hamer_tars import (
    HamerFilters,
    HamerHand,
    HamerTarDataset,
    clean_hand,
    drop_reason,
    expand_braces,
    index_shards,
    parse_hands,
    scan_tar,
    shard_paths,
)
from handuq.data.mocap import MocapPoses
from handuq.errors import InputError
from handuq.training.config import RunConfig, load_config, preset_config
from handuq.training.datamodule import HandDataModule
from handuq.training.sampling import PassIndexed, StepSampler

from . import hamer_tar_files as files
from .fixtures import write_freihand

CROP = 64


@contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Fail the block if it runs longer than ``seconds`` (a hang becomes a failure)."""

    def expire(signum: int, frame: object) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def one_hand(**fields: object) -> HamerHand:
    """The parsed hand of a ``data.pyd`` holding ``files.hand(rng, **fields)``."""
    rng = np.random.default_rng(0)
    (hand,) = parse_hands(pickle.dumps([files.hand(rng, **fields)]), "t.tar", "k.data.pyd")
    return hand


# ---------------------------------------------------------------- the filter fixture
# (shard, key, hands as (case, fields of files.hand)); KEPT: the cases low1's filters keep
LAYOUT = [
    [
        ("s0a", [("right", {}), ("left", {"right": False, "center_px": (30.0, 44.0)})]),
        ("s0b", [("all_low_conf", {"conf_2d": 0.25})]),
    ],
    [
        ("s1a", [("reproj_high", {"reprojection_loss": 40000.0})]),
        (
            "s1b",
            [
                ("big_betas", {"betas": np.r_[3.5, np.zeros(9)]}),
                ("no_betas", {"has_betas": 0.0}),
            ],
        ),
    ],
    [
        (
            "s2a",
            [
                ("five_kp", {"conf_2d": np.r_[np.ones(5), np.zeros(16)]}),
                ("four_kp", {"conf_2d": np.r_[np.ones(4), np.zeros(17)]}),
            ],
        ),
        ("s2b", [("no_reproj", {"reprojection_loss": None})]),
    ],
]
KEPT = [
    ("s0a", 0, "right"),
    ("s0a", 1, "left"),
    ("s1b", 0, "big_betas"),
    ("s1b", 1, "no_betas"),
    ("s2a", 0, "five_kp"),
    ("s2b", 0, "no_reproj"),
]


def write_layout(folder: Path, layout: list = LAYOUT) -> list[Path]:
    rng = np.random.default_rng(1)
    shards = [
        [
            files.sample(key, [files.hand(rng, case=case, **fields) for case, fields in hands])
            for key, hands in shard
        ]
        for shard in layout
    ]
    return files.write_shards(folder, shards)


@pytest.fixture(scope="module")
def layout_root(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("hamer") / "freihand-train"
    write_layout(folder)
    return folder


@pytest.fixture(scope="module")
def random_root(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("hamer_random") / "set"
    files.random_shards(folder, num_shards=3, samples_per_shard=6, image_px=96)
    return folder


# ---------------------------------------------------------------- shards
def test_brace_expansion_as_hamer_writes_shard_patterns():
    """Catches a range that drops its end, loses its zero padding, ignores lists or nesting."""
    assert expand_braces("d/{000000..000002}.tar") == [
        "d/000000.tar",
        "d/000001.tar",
        "d/000002.tar",
    ]
    assert expand_braces("{8..11}") == ["8", "9", "10", "11"]
    assert expand_braces("{09..11}") == ["09", "10", "11"]
    assert expand_braces("{3..1}") == ["3", "2", "1"]
    assert expand_braces("{a,b}/{0..1}") == ["a/0", "a/1", "b/0", "b/1"]
    assert expand_braces("x{a,{1..2}}") == ["xa", "x1", "x2"]
    assert expand_braces("plain.tar") == ["plain.tar"]
    assert expand_braces("{solo}.tar") == ["{solo}.tar"]  # not a list or range: as the shell
    assert expand_braces("open{0..2") == ["open{0..2"]
    with pytest.raises(InputError, match="more than 100000"):
        expand_braces("{0..999999999}.tar")
    with pytest.raises(InputError, match="more than 100000"):  # a product, refused unbuilt
        expand_braces("{0..999}/{0..999}.tar")


def test_shards_of_a_pattern_a_folder_and_a_file(layout_root):
    """A folder's shards sorted, a pattern's in its order; a missing shard is one line."""
    names = ["000000.tar", "000001.tar", "000002.tar"]
    assert [p.name for p in shard_paths(layout_root)] == names
    assert [p.name for p in shard_paths(f"{layout_root}/{{000002..000000}}.tar")] == names[::-1]
    assert shard_paths(layout_root / "000001.tar") == [layout_root / "000001.tar"]
    with pytest.raises(InputError, match=r"000003\.tar: shard not found \(from the pattern"):
        shard_paths(f"{layout_root}/{{000000..000003}}.tar")
    with pytest.raises(InputError, match="no such shard, folder or shard pattern"):
        shard_paths(layout_root / "nothing")


def test_header_scan_matches_tarfile_for_ustar_gnu_and_pax_names(tmp_path):
    """Offsets and sizes as Python's tarfile reads them, long names in every format.

    Catches a parser that ignores GNU long names, pax paths or the ustar prefix, or that
    miscounts the padding between members."""
    long_key = "deep/" * 25 + "img_\u00e9"  # > 100 bytes, not ASCII: a pax path or GNU name
    for fmt in (tarfile.USTAR_FORMAT, tarfile.GNU_FORMAT, tarfile.PAX_FORMAT):
        path = tmp_path / f"{fmt}.tar"
        key = long_key if fmt != tarfile.USTAR_FORMAT else "prefix/" * 20 + "img"
        with tarfile.open(path, "w", format=fmt) as tar:
            for name, size in ((f"{key}.jpg", 700), (f"{key}.data.pyd", 3), ("z.txt", 0)):
                info = tarfile.TarInfo(name)
                info.size = size
                tar.addfile(info, io.BytesIO(bytes(size)))
        with tarfile.open(path) as tar:
            expected = [(m.name, m.offset_data, m.size) for m in tar]
        assert [(m.name, m.offset, m.size) for m in scan_tar(path)] == expected


# ---------------------------------------------------------------- the filters
def test_defaults_are_low1_and_the_config_says_the_same():
    """low1.yaml's values and the experiment default's BETAS_REG, which a run config holds."""
    assert asdict(HamerFilters()) == {
        "suppress_kp_conf_thresh": 0.3, "filter_num_kp": 4, "filter_num_kp_thresh": 0.0,
        "filter_reproj_thresh": 31000.0, "suppress_betas_thresh": 3.0,
        "suppress_bad_poses": False, "poses_betas_simultaneous": True,
        "filter_no_poses": False, "filter_min_bbox_size": 0.0, "betas_reg": True,
    }  # fmt: skip
    assert RunConfig().data.hamer_filters == HamerFilters()


def test_suppress_kp_conf_thresh_zeroes_confidences_below_it():
    conf = np.r_[0.1, 0.29, 0.3, 0.9, np.ones(17)]
    hand = clean_hand(one_hand(conf_2d=conf), HamerFilters())
    np.testing.assert_array_almost_equal(
        hand.keypoints_2d[:, 2], np.r_[0, 0, 0.3, 0.9, np.ones(17)]
    )
    off = clean_hand(one_hand(conf_2d=conf), HamerFilters(suppress_kp_conf_thresh=0.0))
    np.testing.assert_array_almost_equal(off.keypoints_2d[:, 2], conf)


@pytest.mark.parametrize(
    "conf, thresh, kept",
    [
        (np.r_[np.ones(5), np.zeros(16)], 0.0, True),  # 5 > 4
        (np.r_[np.ones(4), np.zeros(16), 0.0], 0.0, False),  # 4 is not > 4
        (np.r_[np.full(5, 0.25), np.zeros(16)], 0.0, False),  # suppressed below 0.3 first
        (np.r_[np.full(5, 0.5), np.zeros(16)], 0.5, False),  # 0.5 is not > 0.5
    ],
)
def test_filter_num_kp_counts_confidences_after_suppression(conf, thresh, kept):
    filters = HamerFilters(filter_num_kp_thresh=thresh)
    reason = drop_reason(clean_hand(one_hand(conf_2d=conf), filters), filters)
    assert reason == (None if kept else "filter_num_kp")


@pytest.mark.parametrize(
    "loss, kept", [(30999.0, True), (31000.0, False), (None, True), (float("nan"), False)]
)
def test_filter_reproj_thresh_drops_fits_not_below_it(loss, kept):
    filters = HamerFilters()
    reason = drop_reason(clean_hand(one_hand(reprojection_loss=loss), filters), filters)
    assert reason == (None if kept else "filter_reproj_thresh")
    off = HamerFilters(filter_reproj_thresh=0.0)
    assert drop_reason(clean_hand(one_hand(reprojection_loss=loss), off), off) is None


def test_suppress_betas_and_poses_betas_simultaneous():
    """|beta| > 3 turns has_betas off, and with it has_hand_pose (both or neither). Without
    betas_reg the flags stay off; with it (the default, last) has_betas comes back on with
    betas 0, has_hand_pose stays off."""
    plain = HamerFilters(betas_reg=False)
    big = clean_hand(one_hand(betas=np.r_[-3.01, np.zeros(9)]), plain)
    assert (big.has_betas, big.has_hand_pose) == (0.0, 0.0)
    edge = clean_hand(one_hand(betas=np.r_[3.0, np.zeros(9)]), plain)
    assert (edge.has_betas, edge.has_hand_pose) == (1.0, 1.0)
    np.testing.assert_array_equal(edge.betas, np.r_[3.0, np.zeros(9)])
    alone = HamerFilters(poses_betas_simultaneous=False, betas_reg=False)
    big_alone = clean_hand(one_hand(betas=np.r_[3.5, np.zeros(9)]), alone)
    assert (big_alone.has_betas, big_alone.has_hand_pose) == (0.0, 1.0)
    no_betas = clean_hand(one_hand(has_betas=0.0), plain)
    assert (no_betas.has_betas, no_betas.has_hand_pose) == (0.0, 0.0)
    kept = clean_hand(one_hand(has_betas=0.0), alone)
    assert (kept.has_betas, kept.has_hand_pose) == (0.0, 1.0)
    regressed = clean_hand(one_hand(betas=np.r_[-3.01, np.ones(9)]), HamerFilters())
    assert (regressed.has_betas, regressed.has_hand_pose) == (1.0, 0.0)
    np.testing.assert_array_equal(regressed.betas, np.zeros(10))
    untouched = clean_hand(one_hand(betas=np.r_[1.5, np.ones(9)]), HamerFilters())
    np.testing.assert_array_equal(untouched.betas, np.r_[1.5, np.ones(9)])


def test_filter_no_poses_after_the_maps():
    filters = HamerFilters(filter_no_poses=True)
    assert drop_reason(clean_hand(one_hand(), filters), filters) is None
    posed_without_betas = clean_hand(one_hand(has_betas=0.0), filters)  # simultaneous: no pose
    assert drop_reason(posed_without_betas, filters) == "filter_no_poses"
    default = HamerFilters()
    assert drop_reason(clean_hand(one_hand(has_hand_pose=0.0), default), default) is None


def test_filter_min_bbox_size_reads_the_smaller_side():
    filters = HamerFilters(filter_min_bbox_size=30.0)
    tall = one_hand(scale=np.array([0.16, 0.5]))  # 32 x 100 px
    thin = one_hand(scale=np.array([0.15, 0.5]))  # 30 px is not > 30
    assert drop_reason(clean_hand(tall, filters), filters) is None
    assert drop_reason(clean_hand(thin, filters), filters) == "filter_min_bbox_size"
    assert drop_reason(clean_hand(thin, HamerFilters()), HamerFilters()) is None


def test_suppress_bad_poses_is_refused_in_one_line(layout_root, tmp_path, capsys):
    from handuq.cli import main

    with pytest.raises(ValueError, match="AMASS pose histogram"):
        HamerTarDataset(layout_root, filters=HamerFilters(suppress_bad_poses=True))
    out = tmp_path / "run"
    code = main(["train", "--set", "data.hamer_filters.suppress_bad_poses=true", "--out", str(out)])
    assert code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(
        "handuq train: error: override 'data.hamer_filters.suppress_bad_poses=true': "
        "data.hamer_filters.suppress_bad_poses needs HaMeR's AMASS pose histogram"
    )
    assert not out.exists()  # refused with the config, before anything was read or written


@pytest.mark.parametrize(
    "override, problem",
    [
        ("data.hamer_filters.filter_num_kp=21", "filter_num_kp must be in [0, 20], got 21"),
        (
            "data.hamer_filters.filter_reproj_thresh=nan",
            "filter_reproj_thresh must be a finite number >= 0, got nan",
        ),
    ],
)
def test_filter_values_out_of_range_are_refused(override, problem):
    with pytest.raises(InputError, match=problem.replace("[", r"\[").replace("]", r"\]")):
        load_config(None, [override])


# ---------------------------------------------------------------- the index
def test_index_keeps_the_hands_the_filters_keep_in_tar_order(layout_root):
    """Count, keys, places in data.pyd and order of the kept hands; what each filter dropped.

    Catches a filter that is not applied at index time, a reordering, a lost second hand."""
    index = index_shards(shard_paths(layout_root), HamerFilters())
    got = [
        (index.keys[image].decode(), int(hand))
        for image, hand in zip(index.item_image, index.item_hand, strict=True)
    ]
    assert got == [(key, hand) for key, hand, _ in KEPT]
    assert index.counts == {
        "images": 6, "hands": 9, "kept": 6, "filter_num_kp": 2, "filter_reproj_thresh": 1,
    }  # fmt: skip
    dataset = HamerTarDataset(layout_root, crop_size=CROP)
    assert len(dataset) == 6 and [dataset.key(i) for i in range(6)] == [k for k, _, _ in KEPT]
    has_mano = [float(dataset[i]["has_mano"]) for i in range(6)]
    assert has_mano == [1.0, 1.0, 0.0, 0.0, 1.0, 1.0]  # big_betas, no_betas: suppressed
    # BETAS_REG: every hand's betas are supervised, the suppressed ones towards 0
    assert [float(dataset[i]["has_betas"]) for i in range(6)] == [1.0] * 6
    assert not dataset[2]["mano_betas"].any() and not dataset[3]["mano_betas"].any()
    assert dataset[0]["mano_betas"].any()
    assert len(HamerTarDataset(layout_root, crop_size=CROP, subset=4)) == 4


def test_a_set_the_filters_empty_is_one_line(tmp_path):
    folder = tmp_path / "set"
    write_layout(folder, [[("k", [("low", {"conf_2d": 0.1})])]])
    with pytest.raises(InputError, match=r"no hand is left .* dropped: 1 by filter_num_kp"):
        HamerTarDataset(folder)


# ---------------------------------------------------------------- the sample dict
def test_sample_dict_is_the_hand_datasets_and_they_mix(layout_root, tmp_path):
    """The same keys, shapes and dtypes as HandDataset's, so the two collate in one mix."""
    write_freihand(tmp_path / "frei", 4)
    frei = HandDataset(FreiHAND(tmp_path / "frei"), crop_size=CROP)
    tars = HamerTarDataset(layout_root, crop_size=CROP, train=True)
    ours, theirs = tars[0], frei[0]
    assert ours.keys() == theirs.keys()
    for key in theirs:
        assert (ours[key].shape, ours[key].dtype) == (theirs[key].shape, theirs[key].dtype), key
    batch = next(iter(DataLoader(MixedDataset([tars, frei], [1, 1], length=16), batch_size=16)))
    assert batch["img"].shape == (16, 3, CROP, CROP)


def _expected_crop_points(
    points: np.ndarray, center: np.ndarray, box: float, width: int, right: bool
):
    """Normalised crop coordinates of full-image ``points`` by the box rule, written out:
    the crop spans ``center +- box / 2`` (mirrored about ``x = (W - 1) / 2`` for a left hand)."""
    points = points.copy()
    if not right:
        points[:, 0] = width - 1 - points[:, 0]
        center = np.array([width - 1 - center[0], center[1]])
    return (points - center) / box


@pytest.mark.parametrize("right", [True, False])
def test_the_crop_is_the_hands_box(tmp_path, right):
    """The crop shows ``center +- max(scale) * 200 / 2`` (red = x, green = y in the image);
    the 2-D targets are HaMeR's keypoints in it; a left hand is mirrored.

    Catches a box grown to the ViT's aspect (HaMeR trains without BBOX_SHAPE), a box from the
    smaller side, 2-D targets not mapped into the crop, a left hand left unmirrored."""
    rng = np.random.default_rng(3)
    center, scale = np.array([50.0, 44.0]), np.array([0.2, 0.15])  # 40 x 30 px: side 40
    hand = files.hand(rng, center_px=center, scale=scale, right=right)
    image = files.coordinate_image(96, 80)
    files.write_shards(tmp_path / "set", [[files.sample("k", [hand], image)]])
    sample = HamerTarDataset(tmp_path / "set", crop_size=CROP)[0]
    crop = sample["img"].numpy().transpose(1, 2, 0) * IMAGE_STD + IMAGE_MEAN  # [0, 1] RGB
    box = 40.0
    for u, v in ((8, 8), (32, 32), (55, 20), (20, 50)):
        offset = (np.array([u, v]) - CROP / 2) * box / CROP
        x = center[0] + (offset[0] if right else -offset[0])
        y = center[1] + offset[1]
        assert abs(crop[v, u, 0] * 255 - x) < 2.5 and abs(crop[v, u, 1] * 255 - y) < 2.5, (u, v)
    expected = _expected_crop_points(hand["keypoints_2d"][:, :2], center, box, 96, right)
    np.testing.assert_allclose(sample["joints_2d_crop"].numpy(), expected, atol=1e-5)
    assert float(sample["box_size_px"]) == pytest.approx(box)
    assert float(sample["is_right"]) == float(right)
    mirrored_x = hand["keypoints_2d"][:, 0] if right else 95 - hand["keypoints_2d"][:, 0]
    np.testing.assert_allclose(sample["joints_2d_px"][:, 0].numpy(), mirrored_x, atol=1e-4)


def test_labels_masks_and_left_hand_mirroring(tmp_path):
    """3-D joints, MANO, confidences as masks; a left hand's x and axis-angle y, z negated.

    Catches the 2-D or 3-D confidence not used as the mask, a left hand's 3-D labels not
    mirrored with its image, hand_pose not split as HaMeR (3 + 45)."""
    rng = np.random.default_rng(4)
    conf = np.r_[0.9, 0.2, np.ones(19)]  # 0.2: suppressed
    hands = [files.hand(rng, conf_2d=conf), files.hand(rng, right=False, conf_3d=0.0)]
    hands[0]["keypoints_3d"][:, 3] = np.r_[np.zeros(3), np.ones(18)]
    files.write_shards(tmp_path / "set", [[files.sample("k", hands)]])
    dataset = HamerTarDataset(tmp_path / "set", crop_size=CROP)
    right, left = dataset[0], dataset[1]
    np.testing.assert_allclose(right["mask_joints_2d"].numpy(), np.r_[0.9, 0.0, np.ones(19)])
    np.testing.assert_array_equal(right["mask_joints_3d"].numpy(), np.r_[np.zeros(3), np.ones(18)])
    np.testing.assert_allclose(right["joints_m"].numpy(), hands[0]["keypoints_3d"][:, :3])
    np.testing.assert_allclose(right["mano_global_orient"].numpy(), hands[0]["hand_pose"][:3])
    np.testing.assert_allclose(right["mano_hand_pose"].numpy(), hands[0]["hand_pose"][3:])
    np.testing.assert_allclose(right["mano_betas"].numpy(), hands[0]["betas"])
    sign = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(left["joints_m"].numpy(), hands[1]["keypoints_3d"][:, :3] * sign)
    aa_sign = np.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(
        left["mano_global_orient"].numpy(), hands[1]["hand_pose"][:3] * aa_sign, atol=1e-6
    )
    np.testing.assert_allclose(
        left["mano_hand_pose"].numpy(), hands[1]["hand_pose"][3:] * np.tile(aa_sign, 15)
    )
    assert float(left["mask_joints_3d"].sum()) == 0.0 and float(left["has_vertices"]) == 0.0


def test_augmentation_is_a_function_of_seed_epoch_and_index(random_root):
    """Resume and worker splitting need it: the same item twice is the same crop; another
    epoch (or seed) is another draw."""
    dataset = HamerTarDataset(random_root, crop_size=CROP, train=True, seed=7)
    first = dataset[3]["img"]
    assert torch.equal(dataset[3]["img"], first)
    dataset.set_epoch(1)
    assert not torch.equal(dataset[3]["img"], first)
    dataset.set_epoch(0)
    assert torch.equal(
        HamerTarDataset(random_root, crop_size=CROP, train=True, seed=7)[3]["img"], first
    )


# ---------------------------------------------------------------- loaders, ranks, processes
def _step_batches(dataset, rank: int, world: int, workers: int, steps: int = 4) -> list[dict]:
    sampler = StepSampler(len(dataset), steps, global_batch=6, rank=rank, world_size=world, seed=2)
    loader = DataLoader(
        PassIndexed(dataset), batch_size=sampler.local_batch, sampler=sampler, num_workers=workers
    )
    return list(loader)


def test_ddp_rank_slices_and_loader_workers_read_the_same_items(random_root):
    """Two ranks' slices of each global batch, each read by two loader workers, are exactly
    the one-process batches: the same hands, the same augmentation.

    Catches a dataset whose items depend on the reading process (handles shared across a
    fork, augmentation from a process-global RNG)."""
    dataset = HamerTarDataset(random_root, crop_size=CROP, train=True)
    dataset[0]  # the parent opens a shard before the workers fork
    one = _step_batches(dataset, 0, 1, 0)
    ranks = [_step_batches(dataset, r, 2, 2) for r in range(2)]
    assert len(one) == 4
    for step, batch in enumerate(one):
        for key in ("img", "index", "joints_2d_crop", "joints_m"):
            joined = torch.cat([ranks[0][step][key], ranks[1][step][key]])
            assert torch.equal(joined, batch[key]), (step, key)


def _report_new_handle(dataset: HamerTarDataset, parent_handle: int, queue: object) -> None:
    dataset[1]
    queue.put(all(id(h) != parent_handle for h in dataset._handles.values()))


def test_each_process_opens_its_own_handles(random_root):
    """Nothing open travels: a pickled dataset carries no handle, a forked one (a loader
    worker inherits the dataset by fork, unpickled) opens its own.

    Catches handles pickled into spawned workers, or a forked worker reading through the
    parent's (the lazy per-process open)."""
    dataset = HamerTarDataset(random_root, crop_size=CROP)
    dataset[0]
    (handle,) = dataset._handles.values()
    assert pickle.loads(pickle.dumps(dataset))._handles == {}
    context = multiprocessing.get_context("fork")
    queue = context.SimpleQueue()
    child = context.Process(target=_report_new_handle, args=(dataset, id(handle), queue))
    child.start()
    assert queue.get()
    child.join(timeout=60)
    assert child.exitcode == 0
    assert not handle.closed  # the parent's own is untouched


# ---------------------------------------------------------------- what is refused
class _Payload:
    """A pickle that runs ``call(*args)`` when loaded by an unrestricted unpickler."""

    def __init__(self, call: object, *args: object) -> None:
        self.call, self.args = call, args

    def __reduce__(self) -> tuple:
        return self.call, self.args


@pytest.mark.parametrize("call", [os.system, eval], ids=["os.system", "eval"])
def test_a_malicious_data_pyd_is_refused_without_running_code(tmp_path, call):
    marker = tmp_path / "PWNED"
    command = (
        f"touch {marker}"
        if call is os.system
        else f"__import__('pathlib').Path({str(marker)!r}).touch()"
    )
    evil = files.TarSample("k", {"jpg": files.jpeg_bytes(files.coordinate_image(32, 32))})
    evil.members["data.pyd"] = pickle.dumps([_Payload(call, command)])
    files.write_shards(tmp_path / "set", [[evil]])
    with pytest.raises(InputError) as error:
        HamerTarDataset(tmp_path / "set")
    message = str(error.value)
    assert message.startswith(f"{tmp_path / 'set' / '000000.tar'}: k.data.pyd: refusing to load")
    assert "\n" not in message and not marker.exists()
    pickle.loads(evil.members["data.pyd"])  # the control: an open unpickler runs the payload
    assert marker.exists()


def _one_sample_tar(tmp_path: Path) -> Path:
    rng = np.random.default_rng(5)
    hands = [files.hand(rng), files.hand(rng)]
    (path,) = files.write_shards(tmp_path / "set", [[files.sample("k", hands)] * 1])
    return path


@pytest.mark.parametrize(
    "cut, problem",
    [
        (lambda members: members[0].offset + 100, "a member's .* bytes at byte 512 run past"),
        (lambda members: members[1].offset - 200, "the file ends inside a header"),
        (
            lambda members: members[-1].offset + members[-1].size,
            "the file ends without an end-of-archive block",
        ),
    ],
    ids=["inside the jpg", "inside a header", "at a member's end"],
)
def test_a_truncated_tar_is_one_line_without_a_hang(tmp_path, cut, problem):
    path = _one_sample_tar(tmp_path)
    size = cut(scan_tar(path))
    path.write_bytes(path.read_bytes()[:size])
    with deadline(20), pytest.raises(InputError, match=f"truncated: {problem}") as error:
        HamerTarDataset(path.parent)
    assert "\n" not in str(error.value)


def test_a_truncated_tar_through_the_cli_exits_2_in_one_line(tmp_path):
    path = _one_sample_tar(tmp_path)
    path.write_bytes(path.read_bytes()[:1500])
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "train", "--preset", "tiny", "--out",
         str(tmp_path / "run"), "--set", f"data.train=[{{kind: hamer_tar, root: {path}}}]"],
        capture_output=True, text=True, timeout=240,
        env=dict(os.environ, PYTHONWARNINGS="ignore"),
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"handuq train: error: {path}: truncated:"), line


def _with_hand(**changes: object) -> bytes:
    hand = files.hand(np.random.default_rng(6))
    for key, value in changes.items():
        if value is None:
            del hand[key]
        else:
            hand[key] = value
    return pickle.dumps([hand])


@pytest.mark.parametrize(
    "members, problem",
    [
        ({"jpg": b"x"}, "k.jpg has no k.data.pyd partner"),
        ({"data.pyd": _with_hand()}, r"k.data.pyd has no image partner \(k.jpg\)"),
        ({"data.pyd": _with_hand(betas=np.zeros(9)), "jpg": b"x"},
         r"k.data.pyd: hand 0: betas: expected shape \(10,\), got \(9,\)"),
        ({"data.pyd": _with_hand(keypoints_2d=np.full((21, 3), np.nan)), "jpg": b"x"},
         "k.data.pyd: hand 0: keypoints_2d: 63 NaN or infinite values"),
        ({"data.pyd": _with_hand(center=np.array([1.0, np.inf])), "jpg": b"x"},
         "k.data.pyd: hand 0: center: 1 NaN or infinite values"),
        ({"data.pyd": _with_hand(has_betas=None), "jpg": b"x"}, "k.data.pyd: hand 0: no has_betas"),
        ({"data.pyd": _with_hand(right="left"), "jpg": b"x"},
         "k.data.pyd: hand 0: right: expected numbers, got str"),
        ({"data.pyd": pickle.dumps({"not": "a list"}), "jpg": b"x"},
         "k.data.pyd: expected a list of hand dicts, got dict"),
        ({"data.pyd": b"\x80\x04garbage", "jpg": b"x"}, "k.data.pyd: not a readable pickle"),
        ({"data.pyd": _with_hand(keypoints_2d=np.full((21, 3), "1.0")), "jpg": b"x"},
         r"k.data.pyd: hand 0: keypoints_2d: expected numbers, got an array of dtype <U3"),
        ({"data.pyd": _with_hand(has_betas=10**400), "jpg": b"x"},
         "k.data.pyd: hand 0: has_betas: expected numbers, got an integer beyond float64"),
        ({"data.pyd": _with_hand(betas=[True] * 10), "jpg": b"x"},
         "k.data.pyd: hand 0: betas: expected numbers, got list of dtype bool"),
        ({"data.pyd": _with_hand(scale=np.array([0.0, 0.0])), "jpg": b"x"},
         "k.data.pyd: hand 0: scale: 0 is not > 0"),
        ({"data.pyd": _with_hand(scale=np.array([-0.2, -0.2])), "jpg": b"x"},
         "k.data.pyd: hand 0: scale: -0.2 is not > 0"),
        ({"data.pyd": _with_hand(has_betas=np.float32(2)), "jpg": b"x"},
         r"k.data.pyd: hand 0: has_betas: 2 is not in \[0, 1\]"),
        ({"data.pyd": _with_hand(keypoints_2d=np.full((21, 3), 1e300)), "jpg": b"x"},
         "k.data.pyd: hand 0: keypoints_2d: 1e\\+300 is beyond \\+-1e\\+06"),
    ],
    ids=["no data.pyd", "no jpg", "shape", "NaN", "inf", "missing key", "not a number",
         "not a list", "broken pickle", "text numbers", "int beyond float64", "bools",
         "zero scale", "negative scale", "flag out of range", "huge keypoints"],
)  # fmt: skip
def test_bad_samples_are_one_line_naming_the_tar_and_member(tmp_path, members, problem):
    files.write_shards(tmp_path / "set", [[files.TarSample("k", members)]])
    with pytest.raises(InputError, match=problem) as error:
        HamerTarDataset(tmp_path / "set")
    assert str(error.value).startswith(str(tmp_path / "set" / "000000.tar"))
    assert "\n" not in str(error.value)


def test_not_a_tar_is_one_line(tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    (folder / "000000.tar").write_bytes(b"\x1f\x8b" + bytes(2000))  # a gzip header
    with deadline(20), pytest.raises(InputError, match="bad tar header at byte 0 .checksum."):
        HamerTarDataset(folder)


@pytest.mark.parametrize("on_corrupt", ["skip", "raise"])
def test_an_unreadable_jpeg_is_skipped_or_raised_when_read(tmp_path, on_corrupt):
    rng = np.random.default_rng(8)
    good = files.sample("good", [files.hand(rng)])
    bad = files.TarSample(
        "bad", {"jpg": b"not a jpeg", "data.pyd": pickle.dumps([files.hand(rng)])}
    )
    files.write_shards(tmp_path / "set", [[bad, good]])
    dataset = HamerTarDataset(tmp_path / "set", crop_size=CROP, on_corrupt=on_corrupt)
    if on_corrupt == "raise":
        with pytest.raises(InputError, match="bad.jpg: not an image file") as error:
            dataset[0]
        assert error.value.sample == 0
        return
    with pytest.warns(UserWarning, match="bad.jpg: not an image file"):
        sample = dataset[0]
    assert int(sample["index"]) == 1 and dataset.skipped == 1


# ---------------------------------------------------------------- mocap
def _write_mocap(path: Path, count: int = 50, **arrays: np.ndarray) -> Path:
    rng = np.random.default_rng(9)
    values = {"hand_pose": rng.normal(size=(count, 48)), "betas": rng.normal(size=(count, 10))}
    values.update(arrays)
    np.savez(path, **values)
    return path


def test_mocap_drops_the_global_orientation_and_draws_by_seed_and_step(tmp_path):
    """HaMeR's 45 pose values per hand; a step's draw reproducible, another step or seed
    another draw, every hand once per pass, ranks disjoint slices of a global draw."""
    path = _write_mocap(tmp_path / "freihand_mocap.npz")
    mocap = MocapPoses(path)
    with np.load(path) as raw:
        np.testing.assert_allclose(mocap.hand_pose, raw["hand_pose"][:, 3:], rtol=1e-6)
        np.testing.assert_allclose(mocap.betas, raw["betas"], rtol=1e-6)
    batch = mocap.batch(8, seed=0, step=3)
    assert batch["hand_pose"].shape == (8, 45) and batch["betas"].shape == (8, 10)
    assert batch["hand_pose"].dtype == torch.float32
    again = MocapPoses(path).batch(8, seed=0, step=3)
    assert all(torch.equal(batch[k], again[k]) for k in batch)
    assert not torch.equal(mocap.batch(8, seed=0, step=4)["hand_pose"], batch["hand_pose"])
    assert not torch.equal(mocap.batch(8, seed=1, step=3)["hand_pose"], batch["hand_pose"])
    first_pass = np.concatenate([mocap.indices(10, 0, s) for s in range(5)])
    assert sorted(first_pass) == list(range(50))
    second_pass = mocap.indices(50, 0, 1)
    assert sorted(second_pass) == list(range(50)) and list(second_pass) != list(first_pass)
    ranks = np.concatenate([mocap.indices(4, 0, 7, rank=r, world_size=2) for r in range(2)])
    np.testing.assert_array_equal(ranks, mocap.indices(8, 0, 7))


@pytest.mark.parametrize(
    "arrays, problem",
    [
        ({"hand_pose": np.zeros((5, 45))}, r"hand_pose: expected shape \(N, 48\), got \(5, 45\)"),
        ({"betas": np.full((50, 10), np.nan)}, "betas: 500 NaN or infinite values"),
        ({"betas": np.zeros((49, 10))}, "50 hand_pose rows but 49 betas rows"),
        ({"betas": np.array([["x"] * 10] * 50)}, "betas: expected real numbers, got <U1"),
        ({"betas": np.array([{"a": 1}], dtype=object)}, "not a readable .npz archive"),
    ],
)
def test_mocap_refuses_bad_files_in_one_line(tmp_path, arrays, problem):
    path = tmp_path / "m.npz"
    np.savez(path, **{**{"hand_pose": np.zeros((50, 48)), "betas": np.zeros((50, 10))}, **arrays})
    with pytest.raises(InputError, match=problem) as error:
        MocapPoses(path)
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_mocap_without_its_arrays_or_not_an_npz(tmp_path):
    np.savez(tmp_path / "m.npz", poses=np.zeros((3, 48)))
    with pytest.raises(InputError, match=r"no 'hand_pose' array \(it holds: poses\)"):
        MocapPoses(tmp_path / "m.npz")
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable .npz archive"):
        MocapPoses(tmp_path / "x.npz")
    with pytest.raises(InputError, match="file not found"):
        MocapPoses(tmp_path / "missing.npz")


# ---------------------------------------------------------------- config and data module
def test_paper_preset_is_hamers_mix_all_below_root_dir():
    data = preset_config("paper").data
    weights = {d.root.split("/")[1]: d.weight for d in data.train}
    assert weights == {
        "freihand-train": 0.25, "interhand26m-train": 0.25, "mtc-train": 0.1,
        "rhd-train": 0.05, "cocow-train": 0.1, "halpe-train": 0.05, "mpiinzsl-train": 0.05,
        "ho3d-train": 0.05, "h2o3d-train": 0.05, "dex-train": 0.05,
    }  # fmt: skip
    assert {d.kind for d in data.train} == {"hamer_tar"}
    assert data.train[0].root == "dataset_tars/freihand-train/{000000..000130}.tar"
    assert len(expand_braces(data.train[1].root)) == 1057  # interhand26m: 000000..001056
    assert data.mocap == "freihand_mocap.npz" and data.val == []


def test_data_module_reads_roots_and_mocap_below_root_dir(layout_root):
    """Relative dataset roots and the mocap file are read below data.root_dir; the module
    holds the mocap set for the discriminator."""
    base = layout_root.parent
    _write_mocap(base / "freihand_mocap.npz", count=20)
    config = load_config(
        None,
        [
            f"data.root_dir={base}",
            "data.train=[{kind: hamer_tar, root: 'freihand-train/{000000..000002}.tar'}]",
            "data.mocap=freihand_mocap.npz",
            "data.val=[]",
        ],
    )
    module = HandDataModule.from_config(config, crop_size=CROP)
    assert len(module.train_dataset) == len(KEPT)
    assert isinstance(module.mocap, MocapPoses) and len(module.mocap) == 20
    no_mocap = load_config(None, [f"data.root_dir={base}", "data.train.0.kind=hamer_tar",
                                  "data.train.0.root=freihand-train", "data.val=[]"])  # fmt: skip
    assert HandDataModule.from_config(no_mocap, crop_size=CROP).mocap is None


# ---------------------------------------------------------------- training through the CLI
def _train(out: Path, root: Path, *flags: str) -> int:
    from handuq.cli import main

    overrides = [
        f"data.train=[{{kind: hamer_tar, root: {root}}}]", "data.val=[]", "data.batch_size=4",
        "trainer.checkpoint_every_steps=2", "trainer.log_every_steps=1",
        "trainer.progress_bar=false", "trainer.accelerator=cpu", "trainer.deterministic=true",
        "loss.num_samples=4",
    ]  # fmt: skip
    args = ["train", "--preset", "tiny", "--out", str(out)]
    for override in overrides:
        args += ["--set", override]
    return main([*args, *flags])


def _weights(out: Path) -> dict[str, torch.Tensor]:
    from handuq.safe_load import read_checkpoint

    state = read_checkpoint(out / "checkpoints" / "last.ckpt")
    assert state["global_step"] == 4
    return {k: v for k, v in state["state_dict"].items() if k.startswith("model.")}


def test_training_on_the_tars_resumes_exactly(random_root, tmp_path):
    """2 steps, then a resume to 4, ends on the weights of 4 steps straight.

    Catches an order or augmentation that depends on anything but (seed, step, index)."""
    assert _train(tmp_path / "straight", random_root, "--max-steps", "4") == 0
    assert _train(tmp_path / "resumed", random_root, "--max-steps", "2") == 0
    assert _train(tmp_path / "resumed", random_root, "--max-steps", "4", "--resume") == 0
    straight, resumed = _weights(tmp_path / "straight"), _weights(tmp_path / "resumed")
    assert straight.keys() == resumed.keys()
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)
