"""Predictor, overlay and ``handuq predict``: the numbers of the evaluation path, geometry,
left hands, input types and bad input, against a real tiny checkpoint and real synthetic data."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from PIL import Image
from scipy import stats

from handuq.cli import main
from handuq.data.crop import box_from_points
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.errors import InputError
from handuq.geometry import cam_crop_to_full, project_points
from handuq.inference.images import HandBox, Predictor
from handuq.inference.overlay import OverlayHand, ellipse_polygon, save_overlay
from handuq.models import build_model, save_model_checkpoint
from handuq.training.config import load_config
from handuq.training.run import train

SYNTH_SIZE_PX = 96
JSON_KEYS = {
    "is_right", "side", "detector_score", "box_xyxy_px", "crop_center_px", "crop_size_px", "K",
    "frame", "cam_t_m", "joints_m", "joint_cov_m2", "uncertainty_m2", "vertices_m", "joints_2d_px",
    "joint_cov_2d_px2",
}  # fmt: skip


def _assert_close(actual, expected, rel=1e-5):
    """Float32-model agreement: max |actual - expected| within ``rel`` of max |expected|."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape
    assert np.abs(actual - expected).max() <= rel * np.abs(expected).max()


def _tiny_model(head="ours", seed=0):
    torch.manual_seed(seed)
    model = build_model("tiny", head=head).eval()
    with torch.no_grad():  # a W far from the identity, so the covariance has correlations
        readout = model.uncertainty_head.readout
        if getattr(readout, "weight", None) is not None:
            readout.weight.add_(0.3 * torch.randn_like(readout.weight))
    return model


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    """``handuq synth``: 16 training and 3 evaluation renders."""
    root = tmp_path_factory.mktemp("synth") / "data"
    args = ["synth", "--out", str(root), "--n", "16", "--n-eval", "3", "--seed", "1"]
    assert main([*args, "--size", str(SYNTH_SIZE_PX), "--quiet"]) == 0
    return root


@pytest.fixture(scope="module")
def synth(synth_root):
    return FreiHAND(synth_root, split="evaluation")


@pytest.fixture(scope="module")
def checkpoint(synth_root, tmp_path_factory):
    """The tiny preset (ours head) trained for a few steps on the synthetic training renders."""
    torch.set_num_threads(1)
    config = load_config(None, [
        f"data.train.0.root={synth_root}", "data.val=[]", "data.batch_size=4",
        "trainer.max_steps=8", "trainer.checkpoint_every_steps=8", "trainer.accelerator=cpu",
        "trainer.progress_bar=false", "loss.num_samples=4",
    ])  # fmt: skip
    return train(config, tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="module")
def predictor(checkpoint):
    return Predictor.from_checkpoint(checkpoint)


@pytest.fixture(scope="module")
def image(synth):
    return np.asarray(Image.open(synth[0].image_path).convert("RGB"))


@pytest.mark.parametrize("is_right", [True, False])
def test_predictions_equal_the_evaluation_path(predictor, synth, is_right):
    """Full images + the dataset's boxes and K give the model's numbers on the sample dict.

    As a left hand, the dataset mirrors image and labels into a right hand (its sample dict
    describes the mirrored image); the predictor mirrors its outputs back, so they are the
    evaluation path's outputs mirrored, and the root-relative errors are the same.
    """
    source = [dataclasses.replace(raw, is_right=is_right) for raw in synth]
    dataset = HandDataset(source, crop_size=predictor.crop_size)
    mirror = np.array([1.0 if is_right else -1.0, 1.0, 1.0])
    for i, raw in enumerate(source):
        sample = dataset[i]
        box = HandBox(tuple(box_from_points(project_points(raw.joints_m, raw.K))), is_right)
        [[hand]] = predictor.predict([raw.image_path], boxes=[[box]], K=raw.K)
        crop = predictor.crop(np.asarray(Image.open(raw.image_path)), box)[0]
        np.testing.assert_array_equal(crop, sample["img"].numpy())  # the very same crop
        with torch.no_grad():
            out = predictor.model(sample["img"][None])
            distribution = out.distribution.to(torch.float64)  # covariances in float64
            joint_cov = distribution.joint_covariance[0].numpy()
            uncertainty = distribution.uncertainty[0].numpy()
        cam_t = cam_crop_to_full(
            out.cam.double(), sample["box_center_px"][None].double(),
            sample["box_size_px"][None].double(), sample["K"][None].double(),
        )[0]  # fmt: skip
        assert hand.frame == "camera" and hand.is_right == is_right
        joints = (out.joints_m[0].double() + cam_t).numpy() * mirror
        vertices = (out.vertices_m[0].double() + cam_t).numpy() * mirror
        np.testing.assert_allclose(hand.joints_m, joints, atol=1e-7)
        np.testing.assert_allclose(hand.vertices_m, vertices, atol=1e-7)
        expected_cov = mirror[:, None] * joint_cov * mirror
        np.testing.assert_allclose(hand.joint_cov_m2, expected_cov, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(hand.uncertainty_m2, uncertainty, rtol=1e-6)
        # root-relative errors against the ground truth, as the evaluation computes them
        error_pred = np.linalg.norm(
            (hand.joints_m - hand.joints_m[0]) - (raw.joints_m - raw.joints_m[0]), axis=-1
        )
        model_rel = (out.joints_m[0] - out.joints_m[0, :1]).double().numpy()
        gt_rel = sample["joints_m"].double().numpy() - sample["joints_m"][0].double().numpy()
        np.testing.assert_allclose(
            error_pred, np.linalg.norm(model_rel - gt_rel, axis=-1), atol=1e-6
        )


def test_2d_outputs_are_the_projection_of_the_3d_gaussian(predictor, synth):
    raw = synth[1]
    box = box_from_points(project_points(raw.joints_m, raw.K))
    [[hand]] = predictor.predict([raw.image_path], boxes=[[list(box)]], K=raw.K)
    K = torch.from_numpy(raw.K)
    np.testing.assert_allclose(hand.joints_2d_px, project_points(hand.joints_m, raw.K), rtol=1e-9)
    for j in range(21):
        mean = torch.from_numpy(hand.joints_m[j])
        J = torch.autograd.functional.jacobian(
            lambda x: project_points(x[None], K)[0], mean
        ).numpy()
        np.testing.assert_allclose(
            hand.joint_cov_2d_px2[j], J @ hand.joint_cov_m2[j] @ J.T, rtol=1e-9
        )


def test_whole_image_without_camera(predictor, image):
    """No box: the crop is the whole image; no K: HaMeR's camera, root-relative 3-D outputs."""
    [[hand]] = predictor.predict(image)
    height, width = image.shape[:2]
    assert hand.frame == "root_relative" and hand.is_right
    np.testing.assert_allclose(hand.joints_m[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(hand.crop_center_px, [(width - 1) / 2, (height - 1) / 2])
    assert hand.crop_size_px == max(width, height)
    assert hand.K[0, 0] == pytest.approx(5000 / 256 * max(width, height))
    with torch.no_grad():
        out = predictor.model(torch.from_numpy(predictor.crop(image, None)[0])[None])
    # For the whole-image crop, the full-image camera projects exactly like the crop camera.
    expected = hand.crop_center_px + hand.crop_size_px * out.joints_2d_crop[0].double().numpy()
    np.testing.assert_allclose(hand.joints_2d_px, expected, rtol=1e-5)


def test_left_hand_prediction_mirrors_the_right_hand_of_the_mirrored_image(predictor, image):
    width = image.shape[1]
    box = (20.0, 14.0, 70.0, 80.0)
    mirrored_box = (width - 1 - box[2], box[1], width - 1 - box[0], box[3])
    [[right]] = predictor.predict([image], boxes=[[HandBox(box, True)]], full_covariance=True)
    [[left]] = predictor.predict(
        [image[:, ::-1].copy()], boxes=[[HandBox(mirrored_box, False)]], full_covariance=True
    )
    # the network saw the same crop (up to float32 rounding of the sampling positions)
    right_crop = predictor.crop(image, HandBox(box, True))[0]
    left_crop = predictor.crop(image[:, ::-1].copy(), HandBox(mirrored_box, False))[0]
    np.testing.assert_allclose(left_crop, right_crop, atol=1e-4)
    mirror = np.array([-1.0, 1.0, 1.0])
    _assert_close(left.joints_m, right.joints_m * mirror)
    _assert_close(left.vertices_m, right.vertices_m * mirror)
    _assert_close(left.cam_t_m, right.cam_t_m * mirror)
    D = np.diag(np.tile(mirror, 21))
    _assert_close(left.cov_m2, D @ right.cov_m2 @ D)
    _assert_close(left.joint_cov_m2, mirror[:, None] * right.joint_cov_m2 * mirror)
    _assert_close(left.uncertainty_m2, right.uncertainty_m2)
    _assert_close(left.joints_2d_px[:, 0], width - 1 - right.joints_2d_px[:, 0])
    _assert_close(left.joints_2d_px[:, 1], right.joints_2d_px[:, 1])
    flip2 = np.array([-1.0, 1.0])
    _assert_close(left.joint_cov_2d_px2, flip2[:, None] * right.joint_cov_2d_px2 * flip2)


def test_full_covariance_blocks_and_inputs_of_every_kind(predictor, synth, image):
    path = synth[0].image_path
    box = [[HandBox((10.0, 10.0, 80.0, 85.0))]]
    by_path = predictor.predict([path], boxes=box, full_covariance=True)[0][0]
    by_array = predictor.predict([image], boxes=box)[0][0]
    by_pil = predictor.predict([Image.open(path)], boxes=box)[0][0]
    for other in (by_array, by_pil):
        np.testing.assert_array_equal(other.joints_m, by_path.joints_m)
        np.testing.assert_array_equal(other.joint_cov_m2, by_path.joint_cov_m2)
    assert by_array.cov_m2 is None and by_path.cov_m2.shape == (63, 63)
    blocks = np.stack([by_path.cov_m2[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)])
    _assert_close(blocks, by_path.joint_cov_m2)
    _assert_close(np.trace(blocks, axis1=1, axis2=2), by_path.uncertainty_m2)
    assert np.abs(by_path.cov_m2 - np.kron(np.eye(21), np.ones((3, 3))) * by_path.cov_m2).max() > 0


def test_batched_prediction_equals_one_at_a_time(predictor, synth):
    paths = [synth[i].image_path for i in range(3)]
    boxes = [
        None,
        [HandBox((5.0, 5.0, 60.0, 70.0)), HandBox((30.0, 20.0, 90.0, 90.0), False)],
        None,
    ]
    batch = Predictor(predictor.model, batch_size=2).predict(paths, boxes=boxes)
    assert [len(hands) for hands in batch] == [1, 2, 1]
    for path, hand_boxes, hands in zip(paths, boxes, batch, strict=True):
        alone = predictor.predict([path], boxes=[hand_boxes])[0]
        for a, b in zip(alone, hands, strict=True):
            _assert_close(a.joints_m, b.joints_m)
            _assert_close(a.joint_cov_m2, b.joint_cov_m2)
            assert a.is_right == b.is_right


@pytest.mark.parametrize(
    "box, problem",
    [([200.0, 10.0, 300.0, 50.0], "box 1: [200, 10, 300, 50] lies outside the 96x96 image"),
     ([40.0, 40.0, 30.0, 60.0], "box 1: [40, 40, 30, 60] has a zero or negative width"),
     ({"box": [0.0, 0.0, float("nan"), 5.0]}, "box 1: [0, 0, nan, 5] has a coordinate that is not"),
     ([1.0, 1.0, 9.0, 9.0, 0], "box 1: is_right must be true or false, got 0")],
)  # fmt: skip
def test_bad_boxes_name_the_image_and_the_box(predictor, synth, box, problem):
    path = synth[0].image_path
    with pytest.raises(InputError) as info:
        predictor.predict([path], boxes=[[HandBox((1.0, 1.0, 50.0, 50.0)), box]])
    assert str(info.value).startswith(f"{path}: {problem}")


@pytest.mark.parametrize(
    "box, is_right, problem",
    [((0.0, 0.0, float("inf"), 5.0), True, "not finite"), ((5.0, 0.0, 5.0, 5.0), True, "zero"),
     ((0.0, 0.0, 5.0, 5.0), "yes", "is_right must be true or false")],
)  # fmt: skip
def test_a_hand_box_is_checked_when_made(box, is_right, problem):
    with pytest.raises(ValueError, match=problem):
        HandBox(box, is_right)


def test_non_image_file_names_the_file(predictor, tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    with pytest.raises(InputError) as info:
        predictor.predict([bad])
    assert str(bad) in str(info.value)


def test_wrong_checkpoints_are_refused_by_name(tmp_path, checkpoint):
    text = tmp_path / "text.ckpt"
    text.write_text("hello")
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    future = tmp_path / "future.ckpt"
    data = torch.load(checkpoint, weights_only=False)
    data["handuq"]["format_version"] = 99
    torch.save(data, future)
    deterministic = tmp_path / "deterministic.ckpt"
    save_model_checkpoint(_tiny_model("deterministic"), deterministic)
    cases = [(text, "checkpoint"), (other, "handuq"), (future, "format_version"),
             (deterministic, "deterministic"),
             (tmp_path / "missing.ckpt", "file not found")]  # fmt: skip
    for path, problem in cases:
        with pytest.raises(InputError, match=problem) as info:
            Predictor.from_checkpoint(path)
        assert str(path) in str(info.value)


def test_json_schema(predictor, image):
    [[hand]] = predictor.predict([image], full_covariance=True)
    data = json.loads(json.dumps(hand.to_json()))
    assert set(data) == JSON_KEYS | {"cov_m2"}
    shapes = {"joints_m": (21, 3), "joint_cov_m2": (21, 3, 3), "uncertainty_m2": (21,),
              "vertices_m": (778, 3), "joints_2d_px": (21, 2), "joint_cov_2d_px2": (21, 2, 2),
              "K": (3, 3), "cam_t_m": (3,), "box_xyxy_px": (4,), "crop_center_px": (2,),
              "cov_m2": (63, 63)}  # fmt: skip
    for key, shape in shapes.items():
        assert np.asarray(data[key]).shape == shape, key


# --- overlay ----------------------------------------------------------------------------


def test_ellipse_polygon_lies_on_the_confidence_contour():
    cov = np.array([[40.0, -15.0], [-15.0, 12.0]])
    center = np.array([30.0, 50.0])
    points = ellipse_polygon(center, cov, confidence=0.9, num_points=40)
    d = points - center
    mahalanobis = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(mahalanobis, stats.chi2.ppf(0.9, 2), rtol=1e-9)


def test_overlay_png(tmp_path, image):
    rng = np.random.default_rng(0)
    joints = rng.uniform(10, 80, size=(21, 2))
    cov = np.tile(np.array([[9.0, 2.0], [2.0, 4.0]]), (21, 1, 1))
    hand = OverlayHand(joints, cov, rng.uniform(1e-5, 1e-4, 21))
    path = tmp_path / "overlay.png"
    save_overlay(path, image, [hand, hand])
    with Image.open(path) as png:
        assert png.format == "PNG"
        width, height = png.size
    scale = max(1.0, 480 / image.shape[0])
    assert height == round(scale * image.shape[0])
    assert width > scale * image.shape[1]  # the colourbar sits to the right
    save_overlay(tmp_path / "empty.png", image, [])
    assert (tmp_path / "empty.png").is_file()
    assert not list(tmp_path.glob(".*.tmp"))


def test_the_overlay_writes_each_hands_side_below_its_wrist(image):
    """The side label is drawn below the wrist only: the overlays of one hand called right, left
    and unsided differ there (a label's box), and nowhere far from it. Catches the label
    dropped, drawn for no side, or the two sides drawn alike."""
    from io import BytesIO

    from handuq.inference.overlay import render_overlay

    joints = np.tile([[60.0, 30.0]], (21, 1)) + np.linspace(0, 20, 21)[:, None] * [0.0, -1.0]
    joints[0] = [30.0, 40.0]  # the wrist, apart from the other joints
    cov = np.tile(np.eye(2), (21, 1, 1))
    drawn = {}
    for side in (True, False, None):
        hand = OverlayHand(joints, cov, np.full(21, 1e-5), is_right=side)
        with Image.open(BytesIO(render_overlay(image, [hand]))) as png:
            drawn[side] = np.asarray(png.convert("RGB"), dtype=np.int16)
    scale = drawn[None].shape[0] / image.shape[0]
    rows, cols = np.nonzero(np.abs(drawn[True] - drawn[None]).sum(-1) > 60)
    assert len(rows) > 20
    assert rows.min() >= scale * 40 - 2  # below the wrist (image rows grow downwards)
    assert np.abs(cols.mean() - scale * 30) < 10 * scale  # centred on it
    assert np.abs(drawn[True] - drawn[False]).sum() > 0  # "right" and "left" differ


def _mesh_colours(image, near_sigma_m, far_sigma_m):
    """The overlay's pixel at the centre of two triangles drawn over each other, the near one
    with ``near_sigma_m``, on a grey image (joints far off in a corner)."""
    from io import BytesIO

    from handuq.inference.overlay import OverlayMesh, render_overlay

    grey = np.full_like(image, 128)
    triangle = np.array([[20.0, 20.0], [80.0, 20.0], [50.0, 80.0]])
    mesh = OverlayMesh(
        vertices_2d_px=np.concatenate([triangle, triangle]),
        depth_m=np.array([0.5, 0.5, 0.5, 0.6, 0.6, 0.6]),  # the first triangle is nearer
        faces=np.array([[0, 1, 2], [3, 4, 5]]),
        sigma_m=np.repeat([near_sigma_m, far_sigma_m], 3),
    )
    joints = np.tile([[2.0, 2.0]], (21, 1))
    hand = OverlayHand(joints, np.tile(1e-4 * np.eye(2), (21, 1, 1)), np.full(21, 5e-3**2),
                       mesh=mesh)  # fmt: skip
    with Image.open(BytesIO(render_overlay(grey, [hand]))) as png:
        drawn = np.asarray(png.convert("RGB"), dtype=np.float64)
    scale = drawn.shape[0] / image.shape[0]
    return drawn[round(scale * 40), round(scale * 50)]


def test_the_overlay_colours_the_mesh_by_its_vertices_uncertainty_near_triangles_on_top(image):
    """Viridis at 60 % over grey: the scale's low end (1 mm) dark purple, its high end (10 mm)
    yellow; of two triangles over each other, the nearer one is drawn over the farther."""
    from matplotlib import colormaps

    def over(value, below):  # a triangle of colour value at 60 % over what lies below it
        return 0.6 * 255 * np.asarray(colormaps["viridis"](value)[:3]) + 0.4 * below

    yellow_on_top = over(1.0, over(0.0, 128.0))  # the near (10 mm) over the far (1 mm)
    np.testing.assert_allclose(_mesh_colours(image, 1e-2, 1e-3), yellow_on_top, atol=6)
    np.testing.assert_allclose(_mesh_colours(image, 1e-3, 1e-2), over(0.0, over(1.0, 128.0)),
                               atol=6)  # fmt: skip


# --- the command ------------------------------------------------------------------------


def _folder_with_bad_files(tmp_path, synth):
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(2):
        Image.open(synth[i].image_path).save(folder / f"hand{i}.png")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 truncated")
    (folder / "readme.txt").write_text("not an image, not an image suffix: skipped")
    return folder


def test_cli_writes_json_and_png_and_lists_failures(tmp_path, synth, checkpoint, capsys):
    folder = _folder_with_bad_files(tmp_path, synth)
    boxes = tmp_path / "boxes.json"
    K = synth[0].K.tolist()
    hands0 = [{"box": [10, 10, 80, 85], "is_right": False}, [5, 5, 60, 70]]
    boxes.write_text(
        json.dumps(
            {"hand0.png": {"hands": hands0, "K": K}, "hand1.png": [{"box": [500, 500, 600, 600]}]}
        )
    )
    out = tmp_path / "out"
    code = main(["predict", str(folder), "--checkpoint", str(checkpoint), "--boxes", str(boxes),
                 "--out", str(out), "--full-covariance"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 2
    assert "Traceback" not in captured.err
    failures = [line for line in captured.err.splitlines() if line.startswith("  ")]
    assert len(failures) == 2
    assert any("broken.jpg" in line for line in failures)
    assert any("hand1.png" in line and "outside" in line for line in failures)
    assert sorted(p.name for p in out.iterdir()) == ["hand0.json", "hand0.png"]
    hands = json.loads((out / "hand0.json").read_text())
    assert len(hands) == 2 and hands[0]["is_right"] is False and hands[1]["is_right"] is True
    assert set(hands[0]) == JSON_KEYS | {"cov_m2"}
    assert hands[0]["frame"] == "camera" and np.allclose(hands[0]["K"], K)


def test_cli_without_boxes_succeeds(tmp_path, synth, checkpoint, capsys):
    out = tmp_path / "out"
    code = main(["predict", str(synth[0].image_path), str(synth[1].image_path),
                 "--checkpoint", str(checkpoint), "--out", str(out)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    stems = [synth[i].image_path.stem for i in range(2)]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{s}.json" for s in stems] + [f"{s}.png" for s in stems]
    )
    hands = json.loads((out / f"{stems[0]}.json").read_text())
    assert len(hands) == 1 and hands[0]["frame"] == "root_relative" and "cov_m2" not in hands[0]


def test_cli_bad_checkpoint_is_one_line(tmp_path, synth, capsys):
    bad = tmp_path / "model.ckpt"
    bad.write_bytes(b"\x00\x01 not a checkpoint")
    code = main(
        [
            "predict",
            str(synth[0].image_path),
            "--checkpoint",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(bad) in err[0]


def test_cli_boxes_entry_without_image_and_missing_input_fail(tmp_path, synth, checkpoint, capsys):
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"nosuch.png": [[1, 1, 20, 20]]}))
    code = main(["predict", str(synth[0].image_path), str(tmp_path / "gone.png"), "--checkpoint",
                 str(checkpoint), "--boxes", str(boxes), "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2
    assert "nosuch.png" in err and "gone.png" in err
    assert (tmp_path / "o" / f"{synth[0].image_path.stem}.json").is_file()


def test_cli_malformed_boxes_file_is_one_line(tmp_path, synth, checkpoint, capsys):
    boxes = tmp_path / "boxes.json"
    boxes.write_text("{not json")
    code = main(["predict", str(synth[0].image_path), "--checkpoint", str(checkpoint),
                 "--boxes", str(boxes), "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "boxes.json" in err[0]


def test_chi2_scale_used_by_overlay_is_the_2dof_quantile():
    cov = np.diag([4.0, 1.0])
    points = ellipse_polygon(np.zeros(2), cov, confidence=0.95, num_points=4)
    assert np.abs(points[:, 0]).max() == pytest.approx(2 * math.sqrt(stats.chi2.ppf(0.95, 2)))


def test_predictor_is_exported_at_the_top_level():
    import handuq

    assert handuq.Predictor is Predictor


@pytest.mark.parametrize(
    "device", ["foo", "cuda:x"] + ([] if torch.cuda.is_available() else ["cuda"])
)
def test_cli_unavailable_device_is_one_line(tmp_path, synth, checkpoint, capsys, device):
    """Catches: removing ``check_device`` (``--device cuda`` without CUDA was then reported by
    the checkpoint reader as "not a readable torch checkpoint", naming no flag)."""
    code = main(["predict", str(synth[0].image_path), "--checkpoint", str(checkpoint),
                 "--out", str(tmp_path / "o"), "--device", device])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--device" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("failing_call", [1, 2], ids=["the PNG", "the JSON"])
def test_cli_a_full_disk_leaves_neither_the_json_nor_the_png(
    tmp_path, capsys, monkeypatch, failing_call
):
    """Catches: writing the JSON before the PNG is written (``--full-covariance`` on a full
    disk left JSON files without their PNG): each image's outputs land as a set or not at all."""
    import errno
    import os

    photo = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (64, 80, 3), np.uint8)).save(photo)
    checkpoint = tmp_path / "tiny.ckpt"
    save_model_checkpoint(build_model("tiny"), checkpoint)
    out = tmp_path / "out"
    calls, sync = [], os.fsync

    def fsync(fd):  # the disk fills up on the image's first or second output file
        calls.append(fd)
        if len(calls) == failing_call:
            raise OSError(errno.ENOSPC, "No space left on device")
        sync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    argv = ["predict", str(photo), "--checkpoint", str(checkpoint), "--whole-image"]
    code = main([*argv, "--full-covariance", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    failed = out / ("photo.png" if failing_call == 1 else "photo.json")
    lines = err.splitlines()
    assert lines[0].startswith("handuq predict: error: ") and f"{failed}: " in lines[0]
    assert "No space left on device" in lines[0] and "Traceback" not in err
    assert list(out.iterdir()) == []


def test_cli_mesh_draws_the_mano_tangent_heads_mesh_and_is_refused_for_other_heads(
    tmp_path, synth, checkpoint, capsys
):
    """``--mesh`` with a head that has a vertex Gaussian: the JSON carries each vertex's sigma
    and projection (a fingertip vertex projects where its joint does) and the overlay changes;
    with another head, or with ``--no-overlay``, one line and exit 2 before any output."""
    from handuq.hand.layer import FINGERTIP_VERTEX_IDS

    mano = tmp_path / "mano_tangent.ckpt"
    save_model_checkpoint(_tiny_model("mano_tangent"), mano)
    image_path = str(synth[0].image_path)
    pngs = {}
    for flags in ([], ["--mesh"]):
        out = tmp_path / f"out{len(flags)}"
        code = main(["predict", image_path, "--checkpoint", str(mano), "--out", str(out),
                     "--whole-image", *flags])  # fmt: skip
        assert code == 0, capsys.readouterr().err
        pngs[len(flags)] = np.asarray(Image.open(out / f"{synth[0].image_path.stem}.png"))
    [hand] = json.loads((out / f"{synth[0].image_path.stem}.json").read_text())
    assert np.asarray(hand["vertex_sigma_m"]).shape == (778, 3)
    vertices_2d = np.asarray(hand["vertices_2d_px"])
    assert vertices_2d.shape == (778, 2)
    tips = np.asarray(hand["joints_2d_px"])[[4, 8, 12, 16, 20]]
    np.testing.assert_allclose(vertices_2d[list(FINGERTIP_VERTEX_IDS)], tips, atol=1e-6)
    assert pngs[0].shape == pngs[1].shape and np.abs(pngs[0] - pngs[1].astype(int)).sum() > 0

    capsys.readouterr()
    refused = tmp_path / "refused"
    for ckpt, flags, problem in (
        (checkpoint, ["--mesh"], f"{checkpoint}: --mesh needs a head with vertex uncertainty"),
        (mano, ["--mesh", "--no-overlay"], "--mesh draws the mesh in the overlay"),
    ):
        code = main(["predict", image_path, "--checkpoint", str(ckpt), "--out", str(refused),
                     "--whole-image", *flags])  # fmt: skip
        err = capsys.readouterr().err
        assert code == 2 and problem in err and "Traceback" not in err, err
        assert not refused.exists() or not list(refused.iterdir())
