"""``handuq predict`` reads every image mode by its real range: a 16-bit scene gives the hands
of its 8-bit version (:mod:`handuq.data.image_io`, through :func:`load_image`)."""

import json

import numpy as np
import pytest
from PIL import Image

from handuq.cli import main
from handuq.data.detection_scenes import detection_scenes
from handuq.models import build_model, save_model_checkpoint


def test_cli_predict_16_bit_png_gives_the_hands_of_its_8_bit_version(tmp_path, capsys):
    """Catches: PIL's ``I;16 -> RGB`` clipping at 255, which made the scene white and found no
    hand where the 8-bit file has one (scene 7: a hand the detector finds in grey)."""
    pytest.importorskip("ai_edge_litert")
    scene = detection_scenes(8, seed=1)[7]
    grey = np.asarray(Image.fromarray(scene.image_rgb).convert("L"))
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(grey).save(folder / "eight.png")
    Image.fromarray(grey.astype(np.uint16) * 257).save(folder / "sixteen.png")
    with Image.open(folder / "sixteen.png") as stored:
        assert stored.mode == "I;16"
    checkpoint = tmp_path / "tiny.ckpt"
    save_model_checkpoint(build_model("tiny"), checkpoint)
    out = tmp_path / "out"
    code = main(["predict", str(folder), "--checkpoint", str(checkpoint), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    eight = json.loads((out / "eight.json").read_text())
    sixteen = json.loads((out / "sixteen.json").read_text())
    assert len(eight) >= 1
    assert sixteen == eight


def test_every_image_reader_of_the_package_is_the_one_reader(tmp_path):
    """Catches: a call site decoding with ``convert("RGB")`` by itself (predict and track's
    ``load_image``, the datasets' ``load_rgb``)."""
    from handuq.data.dataset import load_rgb
    from handuq.inference.inputs import load_image

    grey = np.arange(32 * 48, dtype=np.uint16).reshape(32, 48) % 256
    path = tmp_path / "sixteen.png"
    Image.fromarray(grey * 257).save(path)
    expected = np.repeat(grey.astype(np.uint8)[..., None], 3, axis=-1)
    np.testing.assert_array_equal(load_image(path), expected)
    np.testing.assert_array_equal(load_rgb(path), expected)
    np.testing.assert_array_equal(load_rgb(tmp_path / "a.tar", data=path.read_bytes()), expected)
    with Image.open(path) as image:
        np.testing.assert_array_equal(load_image(image), expected)
