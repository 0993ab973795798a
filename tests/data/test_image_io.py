"""The one image reader: every mode PIL writes, read back, equals its 8-bit RGB version; every
EXIF orientation is undone; what it cannot read is one line naming the file."""

import io

import numpy as np
import pytest
from PIL import Image

from handuq.data.image_io import read_rgb, rgb_array
from handuq.errors import InputError

H, W = 24, 40  # not square, so a turn left undone changes the shape
JPEG = {"quality": 95, "subsampling": 0}  # a small error on sharp colour blocks


def _reference() -> np.ndarray:
    """``(H, W, 3)`` uint8: 8 colours in blocks (few enough for a palette), every grey level
    of a channel reachable below (a ramp)."""
    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (8, 3), dtype=np.uint8)
    blocks = colours[(np.arange(W)[None, :] // 5 + np.arange(H)[:, None] // 6) % 8]
    blocks[-4:] = np.linspace(0, 255, W).round().astype(np.uint8)[None, :, None]
    return blocks


RGB = _reference()
GREY = np.asarray(Image.fromarray(RGB).convert("L"))
ALPHA = np.random.default_rng(1).integers(0, 256, (H, W), dtype=np.uint8)


def _grey_rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(grey[..., None], 3, axis=-1)


def _images() -> list[tuple[str, Image.Image, np.ndarray]]:
    """``(mode name, image in that mode, its 8-bit RGB version)``; the 8-bit version of a mode
    that is a colour transform (YCbCr, LAB) or a palette with alpha is PIL's own conversion of
    the image in memory, before it is written."""
    bilevel = np.where(GREY > 127, 255, 0).astype(np.uint8)
    wide = GREY.astype(np.uint16) * 257
    big_endian = Image.frombytes("I;16B", (W, H), wide.astype(">u2").tobytes())
    transformed = [
        ("PA", Image.fromarray(np.dstack([RGB, ALPHA])).convert("PA")),
        ("YCbCr", Image.fromarray(RGB).convert("YCbCr")),
        ("LAB", Image.fromarray(RGB).convert("LAB")),
    ]
    return [
        ("1", Image.fromarray(bilevel).convert("1"), _grey_rgb(bilevel)),
        ("L", Image.fromarray(GREY), _grey_rgb(GREY)),
        ("P", Image.fromarray(RGB).quantize(colors=256, method=Image.Quantize.MAXCOVERAGE), RGB),
        ("LA", Image.fromarray(np.stack([GREY, ALPHA], -1), "LA"), _grey_rgb(GREY)),
        ("RGB", Image.fromarray(RGB), RGB),
        ("RGBA", Image.fromarray(np.dstack([RGB, ALPHA])), RGB),
        ("CMYK", Image.fromarray(RGB).convert("CMYK"), RGB),
        ("I;16", Image.fromarray(wide), _grey_rgb(GREY)),
        ("I;16B", big_endian, _grey_rgb(GREY)),
        ("I", Image.fromarray(wide.astype(np.int32)), _grey_rgb(GREY)),
        ("F in [0, 1]", Image.fromarray(GREY.astype(np.float32) / 255), _grey_rgb(GREY)),
        ("F in [0, 255]", Image.fromarray(GREY.astype(np.float32)), _grey_rgb(GREY)),
        ("F in [0, 65535]", Image.fromarray(wide.astype(np.float32)), _grey_rgb(GREY)),
        *((name, image, np.asarray(image.convert("RGBA"))[..., :3]) for name, image in transformed),
    ]


def _saved(image: Image.Image, fmt: str) -> bytes | None:
    """The file PIL writes of ``image`` in ``fmt``, or None where the format cannot hold its
    mode (PIL refuses, or stores another mode: WEBP, for one, stores every mode as RGB(A))."""
    buffer = io.BytesIO()
    try:
        image.save(buffer, format=fmt, **(JPEG if fmt == "JPEG" else {}))
    except (OSError, ValueError, KeyError):
        return None
    with Image.open(buffer) as stored:
        kept = stored.mode == image.mode or stored.mode[:4] == image.mode[:4] == "I;16"
    return buffer.getvalue() if kept else None


WRITTEN = [
    (f"{name} as {fmt}", data, expected, fmt)
    for name, image, expected in _images()
    for fmt in ("PNG", "TIFF", "JPEG", "BMP", "WEBP")
    if (data := _saved(image, fmt)) is not None
]


@pytest.mark.parametrize(
    ("data", "expected", "fmt"), [w[1:] for w in WRITTEN], ids=[w[0] for w in WRITTEN]
)
def test_every_mode_pil_writes_reads_back_as_its_8bit_version(tmp_path, data, expected, fmt):
    """Catches: ``convert("RGB")`` clipping 16/32-bit and float images at 255 (a white image)
    and any mode read by another range than its own."""
    path = tmp_path / f"image.{fmt.lower()}"
    path.write_bytes(data)
    with Image.open(path) as stored:
        mode = stored.mode
    rgb = read_rgb(path)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    if fmt in ("JPEG", "WEBP"):  # lossy: within a few levels on average, as the 8-bit file
        eight_bit = io.BytesIO()
        Image.fromarray(expected).save(eight_bit, format=fmt, **(JPEG if fmt == "JPEG" else {}))
        with Image.open(eight_bit) as eight:
            lossy = np.asarray(eight.convert("RGB")).astype(int)
        assert np.abs(rgb.astype(int) - expected.astype(int)).mean() <= max(
            4, 2 * np.abs(lossy - expected.astype(int)).mean()
        ), mode
    else:
        assert np.abs(rgb.astype(int) - expected.astype(int)).max() <= 1, mode


TRANSPOSE_TO_STORE = {  # how a camera stores an upright photo that EXIF orientation k turns back
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_90,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_270,
}


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
@pytest.mark.parametrize("orientation", sorted(TRANSPOSE_TO_STORE))
def test_every_exif_orientation_reads_upright(tmp_path, orientation, fmt):
    """Catches: ignoring EXIF orientation (a photo stored sideways predicted as stored)."""
    stored = Image.fromarray(RGB).transpose(TRANSPOSE_TO_STORE[orientation])
    exif = Image.Exif()
    exif[274] = orientation
    path = tmp_path / f"turned.{fmt.lower()}"
    stored.save(path, format=fmt, exif=exif, **(JPEG if fmt == "JPEG" else {}))
    rgb = read_rgb(path)
    assert rgb.shape == RGB.shape
    error = np.abs(rgb.astype(int) - RGB.astype(int))
    assert (error.mean() <= 4) if fmt == "JPEG" else (error.max() == 0)


def test_a_pil_image_is_read_by_the_same_rules():
    """Also the modes no file holds: premultiplied alpha (unpremultiplied, then dropped), HSV."""
    wide = Image.fromarray(GREY.astype(np.uint16) * 257)
    np.testing.assert_array_equal(rgb_array(wide), _grey_rgb(GREY))
    opaque = Image.fromarray(np.dstack([RGB, np.full((H, W), 255, np.uint8)]))
    np.testing.assert_array_equal(rgb_array(opaque.convert("RGBa")), RGB)
    grey = Image.fromarray(np.stack([GREY, np.full((H, W), 255, np.uint8)], -1), "LA")
    np.testing.assert_array_equal(rgb_array(grey.convert("La")), _grey_rgb(GREY))
    hsv = rgb_array(Image.fromarray(RGB).convert("HSV"))
    assert np.abs(hsv.astype(int) - RGB).max() <= 4  # an 8-bit hue: steps of 1.4 degrees


@pytest.mark.parametrize(
    ("image", "problem"),
    [
        (Image.fromarray(np.full((H, W), np.nan, np.float32)), "F image has NaN or infinite"),
        (Image.fromarray(np.full((H, W), -1, np.float32)), "F image has values -1..-1, outside"),
        (Image.fromarray(np.full((H, W), 1e6, np.float32)), "outside 0..65535"),
        (Image.fromarray(np.full((H, W), 70000, np.int32)), r"I image has values 70000..70000"),
    ],
    ids=["nan", "negative", "over 65535", "int over 16 bits"],
)
def test_what_it_cannot_read_is_one_line_naming_the_file(tmp_path, image, problem):
    path = tmp_path / "odd.tiff"
    image.save(path)
    with pytest.raises(InputError, match=problem) as error:
        read_rgb(path, sample=3)
    assert str(error.value).startswith(f"{path}: sample 3: ")
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (b"not an image", "not an image file (PIL knows no such format)"),
        (_saved(Image.fromarray(RGB), "PNG")[:120], "cannot read image"),
    ],
    ids=["unknown", "truncated PNG"],
)
def test_a_corrupt_file_or_member_is_one_line_naming_it(tmp_path, data, problem):
    path = tmp_path / "bad.png"
    path.write_bytes(data)
    with pytest.raises(InputError) as error:
        read_rgb(path)
    assert str(error.value).startswith(f"{path}: {problem}")
    with pytest.raises(InputError) as error:
        read_rgb(tmp_path / "set.tar", data=data, member="k.png", sample=1)
    assert str(error.value).startswith(f"{tmp_path / 'set.tar'}: sample 1: k.png: {problem}")


def test_size_is_checked_from_the_header_before_decoding(tmp_path):
    path = tmp_path / "img.png"
    Image.fromarray(RGB).save(path)
    seen = []

    def check(width, height):
        seen.append((width, height))
        raise InputError(path, "too large")

    with pytest.raises(InputError, match="too large"):
        read_rgb(path, check_size=check)
    assert seen == [(W, H)]
