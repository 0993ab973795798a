"""Class ``limits``: the images of ``predict`` (huge, 1-pixel, truncated, mislabelled,
looping symlinks, odd modes and formats), 2,000 boxes on one image and out-of-range
``predict`` options."""

from __future__ import annotations

import json
from pathlib import Path

from .cases import BIG, Case, Fx, case, chain, fifo, folder, link, put
from .commands import predict_argv


def image_cases(fx: Fx) -> list[Case]:
    k = "limits"
    img = fx.p
    images = {
        "a 9000x9000 PNG (tiny file)": ([img("big9000.png")], (), "refuse", None),
        "a 9000x9000 PNG with --max-pixels 10**8": (
            [img("big9000.png")],
            ("--max-pixels", "100000000"),
            "either",
            None,
        ),
        "a 4000x1 PNG": ([img("wide4000x1.png")], (), "either", None),
        "a 1x4000 PNG": ([img("tall1x4000.png")], (), "either", None),
        "a 1x1 PNG": ([img("one_px.png")], (), "either", None),
        "a zero-byte .png": (["{C}/empty.png"], (), "refuse", put("empty.png", b"")),
        "a truncated PNG": (
            ["{C}/cut.png"],
            (),
            "refuse",
            put("cut.png", lambda: Path(img("img.png")).read_bytes()[:200]),
        ),
        "a text file named .png": (["{C}/text.png"], (), "refuse", put("text.png", "hello\n")),
        "a JPEG header claiming 65500x65500": ([img("claim.jpg")], (), "refuse", None),
        "an image symlink loop": (
            ["{C}/a.png"],
            (),
            "refuse",
            chain(link("a.png", "{C}/b.png"), link("b.png", "{C}/a.png")),
        ),
        "a FIFO named .png": (["{C}/pipe.png"], (), "refuse", fifo("pipe.png")),
        "/dev/zero": (["/dev/zero"], (), "refuse", None),
        "a folder without images": (["{C}/empty_dir"], (), "either", folder("empty_dir")),
        "a folder named .png": (["{C}/dir.png"], (), "either", folder("dir.png")),
        "the same image twice": ([img("img.png"), img("img.png")], (), "either", None),
        "a 16-bit PNG": ([img("sixteen_bit.png")], (), "ok", None),
        "a CMYK JPEG": ([img("cmyk.jpg")], (), "ok", None),
        "an RGBA PNG": ([img("rgba.png")], (), "ok", None),
        "a palette GIF": ([img("palette.gif")], (), "ok", None),
        "a grayscale PNG": ([img("gray.png")], (), "ok", None),
        "a 1-bit PNG": ([img("one_bit.png")], (), "either", None),
        "an animated GIF": ([img("animated.gif")], (), "either", None),
        "a float32 TIFF": ([img("float.tiff")], (), "either", None),
    }
    cases = [
        case(
            f"predict {name}",
            k,
            predict_argv(fx, "{C}/out", *extra, images=paths),
            setup=setup,
            expect=expect,
            timeout=240,
        )
        for name, (paths, extra, expect, setup) in images.items()
    ]
    many = json.dumps({"img.png": [[8 + i % 10, 8, 56, 56] for i in range(2000)]})
    cases += [
        case(
            "predict 2,000 boxes on one image",
            k,
            predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json"),
            setup=put("boxes.json", many),
        ),
        case(
            "predict 2,000 boxes with --max-hands 2000 --no-overlay",
            k,
            predict_argv(
                fx, "{C}/out", "--boxes", "{C}/boxes.json", "--max-hands", "2000", "--no-overlay"
            ),
            setup=put("boxes.json", many),
            expect="either",
            timeout=400,
        ),
    ]
    options = {
        "--max-pixels 0": ("refuse",),
        "--max-pixels -1": ("refuse",),
        f"--max-pixels {BIG}": ("either",),
        "--rescale-factor 0": ("refuse",),
        "--rescale-factor -1": ("refuse",),
        "--rescale-factor nan": ("refuse",),
        "--rescale-factor inf": ("refuse",),
        "--rescale-factor 1e308": ("either",),
        "--confidence 0": ("refuse",),
        "--confidence 1": ("refuse",),
        "--confidence nan": ("refuse",),
        "--confidence 2": ("refuse",),
        "--confidence -1": ("refuse",),
        "--max-hands 0": ("refuse",),
        "--max-hands -1": ("refuse",),
        f"--max-hands {BIG}": ("either",),
        "--device cuda:99999999999999999999": ("refuse",),
    }
    cases += [
        case(f"predict {flags}", k, predict_argv(fx, "{C}/out", *flags.split()), expect=expect)
        for flags, (expect,) in options.items()
    ]
    return cases
