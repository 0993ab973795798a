"""``handuq predict`` against hostile input: each test runs the real command and asserts its
exact one-line messages and exit code (``docs/reliability.md``); each names the guard whose
removal it catches."""

import io
import json
import os
import struct
import subprocess
import sys
import warnings
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from handuq.cli import main
from handuq.errors import InputError
from handuq.inference import overlay
from handuq.inference.images import HandBox, Predictor
from handuq.models import build_model, save_model_checkpoint

ERROR = "handuq predict: error: "
K = [[100, 0, 32], [0, 100, 32], [0, 0, 1]]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """An untrained tiny ``ours`` checkpoint; one whose weights are finite but whose covariance
    overflows (a log-variance bias of 1e4: the loader's check for NaN weights passes it); one
    whose camera puts every hand behind the camera (scale ``s = -1``); two 64x64 images."""
    root = tmp_path_factory.mktemp("hostile")
    torch.manual_seed(0)
    model = build_model("tiny", head="ours")
    save_model_checkpoint(model, root / "ours.ckpt")
    with torch.no_grad():
        cam = model.mano_head.deccam
        weight, bias = cam.weight.clone(), cam.bias.clone()
        cam.weight.zero_()
        cam.bias[0] = -model.mano_head.init_cam[0, 0] - 1.0
        save_model_checkpoint(model, root / "behind.ckpt")
        cam.weight.copy_(weight)
        cam.bias.copy_(bias)
        model.uncertainty_head.readout.log_var.bias.fill_(1e4)
        save_model_checkpoint(model, root / "overflow.ckpt")
    for name in ("a.png", "b.png"):
        _image(root / name)
    return root


def _image(path, width=64, height=64):
    pixels = np.random.default_rng(len(str(path))).integers(0, 255, (height, width, 3))
    Image.fromarray(pixels.astype(np.uint8)).save(path)
    return path


def _png_header(path, width, height):
    """A PNG whose header says ``width x height`` and whose data is 100 bytes: decoding it
    fails, so only a check of the header refuses it by its size."""

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    data = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b"")
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + data)
    return path


def _predict(files, out, *args, checkpoint="ours.ckpt"):
    return main(["predict", *map(str, args), "--checkpoint", str(files / checkpoint),
                 "--out", str(out)])  # fmt: skip


def _errors(capsys):
    """The ``handuq predict: error:`` lines; checks that the summary repeats them."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.splitlines()
    errors = [line[len(ERROR) :] for line in lines if line.startswith(ERROR)]
    summary = [line[2:] for line in lines if line.startswith("  ")]
    assert summary in ([], errors)
    assert len(lines) == len(errors) + (len(summary) + 1 if summary else 0)
    return errors


def _outputs(out):
    return sorted(p.name for p in out.iterdir()) if out.exists() else []


# --- images ------------------------------------------------------------------------------


def test_an_image_over_the_pixel_limit_is_refused_from_its_header(files, tmp_path, capsys):
    """Catches: removing the pixel limit of ``_check_size`` (the 9000x9000 header was decoded:
    "cannot read image (image file is truncated)"; a real such PNG took 10 GB and 39 s)."""
    big = _png_header(tmp_path / "big.png", 9000, 9000)
    assert _predict(files, tmp_path / "out", big, files / "a.png") == 2
    assert _errors(capsys) == [
        f"{big}: 9000x9000 image has 81000000 pixels, over the limit of 40000000 (--max-pixels)"
    ]
    assert _outputs(tmp_path / "out") == ["a.json", "a.png"]
    image = _image(tmp_path / "c.png", 200, 200)
    assert _predict(files, tmp_path / "o2", image, "--max-pixels", 39999) == 2
    assert _errors(capsys) == [
        f"{image}: 200x200 image has 40000 pixels, over the limit of 39999 (--max-pixels)"
    ]
    assert _predict(files, tmp_path / "o3", image, "--max-pixels", 40000) == 0


def test_an_image_beyond_what_pil_decodes_is_one_line(files, tmp_path, capsys):
    """Catches: not turning PIL's ``DecompressionBombError`` (raised by ``Image.open`` itself
    above 178,956,970 pixels) into the pixel-limit message, and letting PIL's
    ``DecompressionBombWarning`` (above 89,478,485 pixels) through: a second line on stderr,
    here an error."""
    bomb = _png_header(tmp_path / "bomb.png", 20000, 10000)
    assert _predict(files, tmp_path / "out", bomb) == 2
    assert _errors(capsys) == [
        f"{bomb}: image of more than 178956970 pixels, over the limit of 40000000 pixels "
        "(--max-pixels)"
    ]
    large = _png_header(tmp_path / "large.png", 10000, 10000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _predict(files, tmp_path / "out", large, "--max-pixels", 178956970) == 2
    assert _errors(capsys) == [
        f"{large}: cannot read image (image file is truncated (0 bytes not processed))"
    ]


@pytest.mark.parametrize(
    "width, height, problem",
    [(4000, 1, "4000x1 image: a side under 16 px"), (8, 64, "8x64 image: a side under 16 px"),
     (400, 16, "400x16 image: an aspect ratio over 20:1")],
)  # fmt: skip
def test_degenerate_images_are_refused_by_name(files, tmp_path, capsys, width, height, problem):
    """Catches: removing the side or the aspect check of ``_check_size`` (a 4000x1 image made
    the overlay ask for 27.5 GiB; a 400x16 one was predicted from a crop of a sliver)."""
    image = _image(tmp_path / "thin.png", width, height)
    assert _predict(files, tmp_path / "out", image) == 2
    assert _errors(capsys) == [f"{image}: {problem}"]


@pytest.mark.parametrize("height, width", [(100, 1000), (1, 4000), (4000, 1), (3, 100000)])
def test_the_overlay_canvas_is_bounded_whatever_the_aspect(height, width):
    """Catches: the enlargement of small images without the cap on the longer side (a 1000x100
    image became a 5760x480 canvas; a 4000x1 one asked for 27.5 GiB), and the canvas without
    its minimum height (a 4000x1 image: "cannot write empty image")."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    png = overlay.render_overlay(image, [])
    with Image.open(io.BytesIO(png)) as drawn:
        canvas_w, canvas_h = drawn.size
    assert canvas_w <= 1.2 * overlay._MAX_SIDE_PX + 100 and canvas_h <= overlay._MAX_SIDE_PX
    assert canvas_h >= overlay._MIN_CANVAS_HEIGHT_PX
    assert max(canvas_w, canvas_h) >= 0.9 * overlay._MAX_SIDE_PX  # drawn as large as allowed


def test_unreadable_entries_of_a_folder_are_each_one_line(files, tmp_path, capsys):
    """Catches: skipping folder entries that are not regular files (dangling and looping links
    and folders were skipped without a word), and ``open_regular_file`` without its dangling
    or loop messages; the good image is still written."""
    folder = tmp_path / "in"
    folder.mkdir()
    _image(folder / "a.png")
    (folder / "b.png").symlink_to(folder / "gone.png")
    (folder / "c.png").symlink_to(folder / "c.png")
    (folder / "d.png").mkdir()
    (folder / "e.png").write_bytes(b"")
    (folder / "f.jpg").write_bytes(b"\xff\xd8\xff truncated")
    (folder / "notes.txt").write_text("not an image suffix: not an input")
    missing = tmp_path / "missing.png"
    assert _predict(files, tmp_path / "out", folder, missing) == 2
    assert _errors(capsys) == [
        f"{folder / 'b.png'}: dangling symbolic link (to {folder / 'gone.png'})",
        f"{folder / 'c.png'}: symbolic link loop",
        f"{folder / 'd.png'}: is a folder, not a regular file",
        f"{folder / 'e.png'}: not an image file (PIL knows no such format)",
        f"{folder / 'f.jpg'}: not an image file (PIL knows no such format)",
        f"{missing}: file not found",
    ]
    assert _outputs(tmp_path / "out") == ["a.json", "a.png"]


def test_a_fifo_is_refused_without_blocking(files, tmp_path):
    """Catches: opening images without ``O_NONBLOCK`` (a FIFO given or in a folder blocked the
    command forever) or without the regular-file check. A subprocess, so a hang fails."""
    folder = tmp_path / "in"
    folder.mkdir()
    os.mkfifo(folder / "pipe.png")
    os.mkfifo(tmp_path / "boxes.json")
    base = [sys.executable, "-m", "handuq.cli", "predict", "--checkpoint",
            str(files / "ours.ckpt"), "--out", str(tmp_path / "out")]  # fmt: skip
    run = subprocess.run([*base, str(folder)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert (
        run.stderr.splitlines()[0] == f"{ERROR}{folder / 'pipe.png'}: is a FIFO, not a regular file"
    )
    args = [*base, str(files / "a.png"), "--boxes", str(tmp_path / "boxes.json")]
    run = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert run.stderr.splitlines() == [
        f"{ERROR}{tmp_path / 'boxes.json'}: is a FIFO, not a regular file"
    ]


def test_any_error_in_one_image_spares_the_others(files, tmp_path, capsys, monkeypatch):
    """Catches: catching only handuq's errors per image (a MemoryError in one overlay stopped
    the command, and the later images were never predicted)."""
    render = overlay.render_overlay

    def render_or_fail(image_rgb, hands, confidence):
        if image_rgb.shape[1] == 80:
            raise MemoryError
        return render(image_rgb, hands, confidence)

    monkeypatch.setattr(overlay, "render_overlay", render_or_fail)
    wide = _image(tmp_path / "wide.png", 80, 64)
    assert _predict(files, tmp_path / "out", files / "a.png", wide, files / "b.png") == 2
    assert _errors(capsys) == [
        f"{wide}: not enough memory for this input (HANDUQ_TRACEBACK=1 shows where)"
    ]
    assert _outputs(tmp_path / "out") == ["a.json", "a.png", "b.json", "b.png"]


def test_an_image_is_written_whole_or_not_at_all(files, tmp_path, capsys, monkeypatch):
    """Catches: leaving ``<stem>.json`` when writing ``<stem>.png`` fails (a full disk left the
    JSON of an image reported as failed)."""
    fsync = os.fsync

    def full_disk_for_png(fd):  # the temporary file of the PNG, `.a.png.XXXX.tmp`, fills the disk
        if ".png." in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(28, "No space left on device")
        fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk_for_png)
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png") == 2
    assert _errors(capsys) == [f"{files / 'a.png'}: {out / 'a.png'}: No space left on device"]
    assert _outputs(out) == []


def test_outputs_never_overwrite_an_input(files, tmp_path, capsys):
    """Catches: removing the check that an output is not the image itself (``--out`` the input
    folder replaced each PNG photo by its overlay)."""
    folder = tmp_path / "in"
    folder.mkdir()
    photo = _image(folder / "x.png")
    before = photo.read_bytes()
    assert _predict(files, folder, folder) == 2
    assert _errors(capsys) == [f"{photo}: its output {photo} would overwrite the image itself"]
    assert photo.read_bytes() == before and _outputs(folder) == ["x.png"]
    assert _predict(files, folder, photo, "--no-overlay") == 0  # only x.json is written
    assert _outputs(folder) == ["x.json", "x.png"]


def test_two_images_with_one_stem_do_not_share_outputs(files, tmp_path, capsys):
    """Catches: removing the check of output names already written (``a.jpg`` replaced the
    outputs of ``a.png``)."""
    other = tmp_path / "a.jpg"
    Image.open(files / "b.png").save(other)
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png", other, files / "a.png") == 2
    assert _errors(capsys) == [
        f"{other}: output name a.json is already used by {files / 'a.png'}",
        f"{files / 'a.png'}: output name a.json is already used by {files / 'a.png'}",
    ]
    assert _outputs(out) == ["a.json", "a.png"]


def test_an_output_path_that_cannot_be_written_fails_its_image(
    files, tmp_path, capsys, monkeypatch
):
    """Catches: reporting an error about an output file without the image (the line named
    only ``out/a.json``), and checking the output paths only after predicting the image."""
    out = tmp_path / "out"
    (out / "a.json").mkdir(parents=True)
    (tmp_path / "notes.txt").write_text("not to be replaced by an overlay")
    (out / "b.png").symlink_to(tmp_path / "notes.txt")
    predicted = []
    predict = Predictor.predict
    monkeypatch.setattr(
        Predictor, "predict", lambda self, *a, **k: predicted.append(1) or predict(self, *a, **k)
    )
    c = _image(tmp_path / "c.png")
    assert _predict(files, out, files / "a.png", files / "b.png", c) == 2
    assert _errors(capsys) == [
        f"{files / 'a.png'}: {out / 'a.json'}: is a folder; give the path of the file to write",
        f"{files / 'b.png'}: {out / 'b.png'}: is a symbolic link; give the path of the file itself",
    ]
    assert predicted == [1] and _outputs(out) == ["a.json", "b.png", "c.json", "c.png"]
    assert (tmp_path / "notes.txt").read_text() == "not to be replaced by an overlay"


def test_control_characters_of_file_names_stay_on_one_line(files, tmp_path, capsys):
    """Catches: printing file names unescaped (a name holding a newline split the error line
    in two; an undecodable byte could not be printed in a UTF-8 locale)."""
    name = os.fsdecode(b"bad\nname\xff.png")
    (tmp_path / name).write_text("not an image")
    assert _predict(files, tmp_path / "out", tmp_path / name) == 2
    assert _errors(capsys) == [
        f"{tmp_path}/bad\\nname\\udcff.png: not an image file (PIL knows no such format)"
    ]


# --- boxes -------------------------------------------------------------------------------


BAD_BOXES = [
    ({"b.png": [{"box": [10, 10, 50, 50], "is_right": 7}]},
     "box 0: is_right must be true or false, got 7"),
    ({"b.png": [[10, 10, 50, 50, 1]]}, "box 0: is_right must be true or false, got 1"),
    ({"b.png": [[True, 10, 50, 50]]},
     "box 0: expected 4 numbers [x0, y0, x1, y1], got [True, 10, 50, 50]"),
    ({"b.png": [["10", 10, 50, 50]]},
     "box 0: expected 4 numbers [x0, y0, x1, y1], got ['10', 10, 50, 50]"),
    ({"b.png": [[0, 0, 1e308, 50]]},
     "box 0: [0, 0, 1e+308, 50] has a coordinate that is not finite or beyond +-1e+06 px"),
    ('{"b.png": [[0, 0, NaN, 50]]}',
     "box 0: [0, 0, nan, 50] has a coordinate that is not finite or beyond +-1e+06 px"),
    ('{"b.png": [[1, 1, 20, 20], [0, -Infinity, 5, 50]]}',
     "box 1: [0, -inf, 5, 50] has a coordinate that is not finite or beyond +-1e+06 px"),
    ('{"b.png": [[0, 0, 1' + "0" * 400 + ", 50]]}",
     "box 0: [0, 0, inf, 50] has a coordinate that is not finite or beyond +-1e+06 px"),
    ({"b.png": [[10, 10, 10, 50]]},
     "box 0: [10, 10, 10, 50] has a zero or negative width or height (needs x1 > x0 and y1 > y0)"),
    ({"b.png": [[10, 50, 20, 10]]},
     "box 0: [10, 50, 20, 10] has a zero or negative width or height (needs x1 > x0 and y1 > y0)"),
    ({"b.png": [{"box": [10, 10, 50, 50], "is_rigth": False}]},
     "box 0: a hand is {'box': [x0, y0, x1, y1], 'is_right': true|false}, got keys ['box', "
     "'is_rigth']"),
    ({"b.png": [[1, 1, 20, 20]] * 5},
     "5 hands, more than --max-hands 4 (raise it with --max-hands 5)"),
    ({"b.png": {"hands": [], "K": [[0] * 3] * 3}}, "K's last row must be [0, 0, 1], got [0, 0, 0]"),
    ('{"b.png": {"hands": [], "K": [[NaN, 0, 32], [0, 100, 32], [0, 0, 1]]}}',
     "K must be finite, got [[nan, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]"),
    ({"b.png": {"hands": [], "K": [[-100, 0, 32], [0, 100, 32], [0, 0, 1]]}},
     "K's focal lengths must be positive, got fx = -100, fy = 100"),
    ({"b.png": {"hands": [], "K": [[100, 0, 32], [0, 100, 32], [0, 0, 2]]}},
     "K's last row must be [0, 0, 1], got [0, 0, 2]"),
    ({"b.png": {"hands": [], "K": [[100, 0, 32], [0, 100, 32], [0, False, True]]}},
     "expected K as a 3x3 matrix of numbers, got [[100, 0, 32], [0, 100, 32], [0, False, True]]"),
    ({"b.png": {"hands": [], "K": [[100, 3, 32], [0, 100, 32], [0, 0, 1]]}},
     "K must have no skew (K[0][1] = K[1][0] = 0), got [[100.0, 3.0, 32.0], [0.0, 100.0, 32.0], "
     "[0.0, 0.0, 1.0]]"),
]  # fmt: skip


@pytest.mark.parametrize("content, problem", BAD_BOXES)
def test_the_whole_boxes_file_is_checked_before_any_prediction(
    files, tmp_path, capsys, content, problem
):
    """Catches, one case each: ``HandBox`` accepting a non-boolean ``is_right`` (7 was a right
    hand) or booleans and strings as coordinates (``np.asarray`` made True 1.0), the
    coordinate bound (1e308: "error: Singular matrix", naming no file), the width check,
    ``hand_box`` ignoring unknown keys (a typo made a left hand right), ``--max-hands`` (2,000
    boxes on one image were accepted), and each check of ``check_intrinsics`` (a zero K wrote
    null joints, a negative focal a hand behind the camera). The bad entry is the second
    image's: the first is not predicted either."""
    boxes = tmp_path / "boxes.json"
    good = {"a.png": [[10, 10, 50, 50]]}
    text = content if isinstance(content, str) else json.dumps(content)
    boxes.write_text(json.dumps(good)[:-1] + ", " + text[1:])
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png", files / "b.png", "--boxes", boxes) == 2
    assert _errors(capsys) == [f"{boxes}: entry 'b.png': {problem}"]
    assert not out.exists()


def test_boxes_outside_or_far_larger_than_their_image_fail_that_image(files, tmp_path, capsys):
    """Catches: removing the overlap check or the size bound of ``_check_box_in_image`` (a box
    900,000 px wide on a 64x64 image was predicted from a crop of padding)."""
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({
        "a.png": [[1, 1, 30, 30], [500, 500, 600, 600]], "b.png": [[0, 0, 900000, 900000]],
        "c.png": {"hands": [[1, 1, 30, 30, False]], "K": K},
    }))  # fmt: skip
    c = _image(tmp_path / "c.png")
    assert _predict(files, tmp_path / "out", files / "a.png", files / "b.png", c,
                    "--boxes", boxes) == 2  # fmt: skip
    assert _errors(capsys) == [
        f"{files / 'a.png'}: box 1: [500, 500, 600, 600] lies outside the 64x64 image",
        f"{files / 'b.png'}: box 0: [0, 0, 900000, 900000] is over 4 times the size of the "
        "64x64 image",
    ]
    assert _outputs(tmp_path / "out") == ["c.json", "c.png"]
    [hand] = json.loads((tmp_path / "out" / "c.json").read_text())
    assert hand["is_right"] is False and hand["frame"] == "camera"


def test_max_hands_can_be_raised(files, tmp_path, capsys):
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"a.png": [[1, 1, 30, 30]] * 6}))
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png", "--boxes", boxes, "--max-hands", 6) == 0
    assert len(json.loads((out / "a.json").read_text())) == 6


def test_entries_naming_no_image_are_one_line(files, tmp_path, capsys):
    """Catches: one line per unused entry (a boxes file of 1,000 other names printed 2,000
    lines); the image is still predicted."""
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({f"other{i:04d}.png": [] for i in range(1000)}))
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png", "--boxes", boxes) == 2
    assert _errors(capsys) == [
        f"{boxes}: 1000 entries name no input image: 'other0000.png', 'other0001.png', "
        "'other0002.png', 'other0003.png', 'other0004.png' and 995 more"
    ]
    assert _outputs(out) == ["a.json", "a.png"]


# --- predictions -------------------------------------------------------------------------


def test_a_non_finite_prediction_is_refused_naming_checkpoint_and_image(files, tmp_path, capsys):
    """Catches: removing the finiteness check of ``_check_outputs`` (a checkpoint whose
    covariance overflows, like one with a NaN weight before the loader refused those, wrote
    JSON full of null with exit 0)."""
    checkpoint = files / "overflow.ckpt"
    out = tmp_path / "out"
    args = (files / "a.png", files / "b.png", "--whole-image")  # hand-free images: no detection
    assert _predict(files, out, *args, checkpoint=checkpoint.name) == 2
    assert _errors(capsys) == [
        f"{checkpoint}: {files / name}: hand 0: joint_cov_m2: NaN or infinite prediction; "
        "nothing written"
        for name in ("a.png", "b.png")
    ]
    assert _outputs(out) == []


def test_a_hand_behind_the_camera_is_refused(files, tmp_path, capsys):
    """Catches: removing the depth check of ``_check_outputs`` (a hand at negative depth was
    written, its 2-D joints the projection of a point behind the camera)."""
    out = tmp_path / "out"
    assert _predict(files, out, files / "a.png", "--whole-image", checkpoint="behind.ckpt") == 2
    [line] = _errors(capsys)
    prefix = f"{files / 'a.png'}: hand 0: predicted behind the camera (joint "
    assert line.startswith(prefix) and line.endswith(" m); check its box and K")
    assert float(line[len(prefix) :].split("at depth ")[1].split(" m)")[0]) < 0
    assert _outputs(out) == []


# --- flags and the library ---------------------------------------------------------------


@pytest.mark.parametrize(
    "flag, value, expected",
    [("--rescale-factor", "inf", "expected a number in (0, 10], got inf"),
     ("--rescale-factor", "0", "expected a number in (0, 10], got 0"),
     ("--max-pixels", "10", "expected an integer from 256 to 178956970, got 10"),
     ("--max-pixels", "2" + "0" * 9, "expected an integer from 256 to 178956970, got 2000000000"),
     ("--max-hands", "0", "expected an integer from 1 to 1000000, got 0")],
)  # fmt: skip
def test_flags_out_of_range_are_one_line(files, tmp_path, capsys, flag, value, expected):
    """Catches: ``--rescale-factor`` accepting inf ("error: Singular matrix" per image), and
    ``--max-pixels`` or ``--max-hands`` without their ranges."""
    assert _predict(files, tmp_path / "out", files / "a.png", flag, value) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{ERROR}argument {flag}: {expected} (see handuq predict --help)"
    ]


def test_the_library_checks_boxes_and_cameras_too(files):
    """Catches: ``Predictor.predict`` not checking a ``K`` it is given (the CLI checks the
    boxes file; library callers go through the same checks)."""
    predictor = Predictor.from_checkpoint(files / "ours.ckpt")
    image = np.zeros((64, 64, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"K's last row must be \[0, 0, 1\]"):
        predictor.predict([image], K=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="is_right must be true or false, got 1"):
        HandBox((1.0, 1.0, 20.0, 20.0), 1)
    with pytest.raises(InputError, match="sample 0: 64x8 image: a side under 16 px"):
        predictor.predict([np.zeros((8, 64, 3), dtype=np.uint8)])
