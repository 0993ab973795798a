"""The ``image-modes`` class: Images in every mode PIL opens (16/32-bit, float, palette, CMYK,
alpha) and with an EXIF orientation, against their 8-bit, upright versions."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .cases import Case, Fx, case, chain, put
from .commands import predict_argv


def encoded(
    source: str, fmt: str, convert: Callable[[object], object], exif_orientation: int = 0
) -> Callable[[], bytes]:
    """The bytes of ``source`` (an 8-bit RGB image file) turned into another mode by
    ``convert(rgb PIL image) -> PIL image`` and written as ``fmt`` (at setup time), with an
    EXIF orientation tag where given."""

    def build() -> bytes:
        from PIL import Image

        with Image.open(source) as image:
            rgb = image.convert("RGB")
        converted = convert(rgb)
        options: dict[str, object] = {"quality": 95} if fmt == "JPEG" else {}
        if exif_orientation:
            exif = Image.Exif()
            exif[274] = exif_orientation
            options["exif"] = exif
        buffer = io.BytesIO()
        converted.save(buffer, format=fmt, **options)
        return buffer.getvalue()

    return build


def _grey(rgb):  # noqa: ANN001, ANN202 - PIL images, imported at setup
    return np.asarray(rgb.convert("L"))


def _from(array: np.ndarray, mode: str | None = None):  # noqa: ANN202
    from PIL import Image

    return Image.fromarray(array, mode) if mode else Image.fromarray(array)


def _big_endian(values: np.ndarray):  # noqa: ANN202
    from PIL import Image

    return Image.frombytes("I;16B", (values.shape[1], values.shape[0]), values.tobytes())


def _alpha(rgb):  # noqa: ANN001, ANN202
    """A left-to-right alpha ramp, 255 at the right."""
    width, height = rgb.size
    return np.broadcast_to(np.linspace(0, 255, width).astype(np.uint8), (height, width))


CONVERSIONS: dict[str, tuple[str, str, Callable]] = {
    "a 16-bit greyscale PNG": ("png", "PNG", lambda rgb: _from(_grey(rgb).astype(np.uint16) * 257)),
    "a 16-bit greyscale TIFF": (
        "tiff",
        "TIFF",
        lambda rgb: _from(_grey(rgb).astype(np.uint16) * 257),
    ),
    "a big-endian 16-bit TIFF": (
        "tiff",
        "TIFF",
        lambda rgb: _big_endian(_grey(rgb).astype(">u2") * 257),
    ),
    "a 32-bit integer TIFF (16-bit values)": (
        "tiff",
        "TIFF",
        lambda rgb: _from(_grey(rgb).astype(np.int32) * 257),
    ),
    "a float TIFF in [0, 1]": ("tiff", "TIFF", lambda rgb: _from(_grey(rgb) / np.float32(255))),
    "a float TIFF in [0, 255]": ("tiff", "TIFF", lambda rgb: _from(_grey(rgb).astype(np.float32))),
    "a palette PNG": ("png", "PNG", lambda rgb: rgb.quantize(256)),
    "a palette PNG with transparency": (
        "png",
        "PNG",
        lambda rgb: _from(np.dstack([np.asarray(rgb), _alpha(rgb)])).convert("PA").convert("P"),
    ),
    "a palette-with-alpha TIFF": (
        "tiff",
        "TIFF",
        lambda rgb: _from(np.dstack([np.asarray(rgb), _alpha(rgb)])).convert("PA"),
    ),
    "a CMYK JPEG": ("jpg", "JPEG", lambda rgb: rgb.convert("CMYK")),
    "a CMYK TIFF": ("tiff", "TIFF", lambda rgb: rgb.convert("CMYK")),
    "an LA PNG": ("png", "PNG", lambda rgb: _from(np.dstack([_grey(rgb), _alpha(rgb)]), "LA")),
    "an RGBA PNG with an alpha ramp": (
        "png",
        "PNG",
        lambda rgb: _from(np.dstack([np.asarray(rgb), _alpha(rgb)])),
    ),
    "a 1-bit PNG": ("png", "PNG", lambda rgb: rgb.convert("1")),
    "a YCbCr TIFF": ("tiff", "TIFF", lambda rgb: rgb.convert("YCbCr")),
    "a LAB TIFF": ("tiff", "TIFF", lambda rgb: rgb.convert("LAB")),
}


REFUSED: dict[str, Callable] = {  # float/32-bit values without a range: one line, exit 2
    "a float TIFF with NaN": lambda rgb: _from(
        np.where(_grey(rgb) > 128, np.nan, 0.5).astype("f4")
    ),
    "a float TIFF with -inf": lambda rgb: _from(np.full(_grey(rgb).shape, -np.inf, np.float32)),
    "a float TIFF with negative values": lambda rgb: _from(_grey(rgb) / np.float32(-255)),
    "a 32-bit integer TIFF over 65535": lambda rgb: _from(_grey(rgb).astype(np.int32) * 1000),
}


def stored_turned(orientation: int) -> Callable:
    """The transpose that stores an upright photo under EXIF ``orientation``."""

    def convert(rgb):  # noqa: ANN001, ANN202
        from PIL import Image

        turn = {
            2: Image.Transpose.FLIP_LEFT_RIGHT,
            3: Image.Transpose.ROTATE_180,
            4: Image.Transpose.FLIP_TOP_BOTTOM,
            5: Image.Transpose.TRANSPOSE,
            6: Image.Transpose.ROTATE_90,
            7: Image.Transpose.TRANSVERSE,
            8: Image.Transpose.ROTATE_270,
        }
        return rgb.transpose(turn[orientation]) if orientation in turn else rgb

    return convert


def frames(source: str, count: int) -> Callable[[Path], None]:
    """``{C}/frames``: ``count`` 16-bit greyscale copies of ``source`` (a frames folder)."""

    def setup(cdir: Path) -> None:
        write = encoded(source, "PNG", lambda rgb: _from(_grey(rgb).astype(np.uint16) * 257))
        for index in range(count):
            put(f"frames/{index:03d}.png", write)(cdir)

    return setup


def image_modes_cases(fx: Fx) -> list[Case]:
    k = "image-modes"
    source = fx.p("img.png")

    def predict(name: str, ext: str, fmt: str, convert: Callable, expect: str, **exif: int) -> Case:
        rel = f"image.{ext}"
        return case(
            f"predict {name}",
            k,
            predict_argv(fx, "{C}/out", images=[f"{{C}}/{rel}"]),
            setup=put(rel, encoded(source, fmt, convert, **exif)),
            expect=expect,
        )

    cases = [
        predict(name, ext, fmt, convert, "ok") for name, (ext, fmt, convert) in CONVERSIONS.items()
    ]
    cases += [predict(name, "tiff", "TIFF", convert, "refuse") for name, convert in REFUSED.items()]
    cases += [
        predict(
            f"a JPEG stored under EXIF orientation {orientation}",
            "jpg",
            "JPEG",
            stored_turned(orientation),
            "ok",
            exif_orientation=orientation,
        )
        for orientation in (2, 3, 4, 5, 6, 7, 8, 9, 0xFFFF)  # 9, 65535: no such orientation
    ]
    cases.append(
        case(
            "predict a folder of every mode at once",
            k,
            predict_argv(fx, "{C}/out", images=["{C}/photos"]),
            setup=chain(
                *(
                    put(f"photos/{index:02d}.{ext}", encoded(source, fmt, convert))
                    for index, (ext, fmt, convert) in enumerate(CONVERSIONS.values())
                )
            ),
            expect="ok",
        )
    )
    cases.append(
        case(
            "track a folder of 16-bit greyscale frames",
            k,
            ["track", "{C}/frames", "--checkpoint", fx.p("ours.ckpt"), "--out", "{C}/out"],
            setup=frames(source, 3),
            expect="ok",
            timeout=300.0,
        )
    )
    return cases
