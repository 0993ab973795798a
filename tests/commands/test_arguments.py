"""The argument helpers: every path argument refuses an empty path in one line."""

import re

import pytest

from handuq.cli import main

PATHS = {  # the command's argv with the path argument under test as ""
    "predict IMAGES_OR_FOLDER": ["predict", "", "--out", "{out}"],
    "predict --out": ["predict", "a.png", "--out", ""],
    "predict --checkpoint": ["predict", "a.png", "--checkpoint", "", "--out", "{out}"],
    "predict --boxes": ["predict", "a.png", "--boxes", "", "--out", "{out}"],
    "track VIDEO_OR_FRAMES_FOLDER": ["track", "", "--out", "{out}"],
    "track --out": ["track", "clip.mp4", "--out", ""],
    "track --checkpoint": ["track", "clip.mp4", "--checkpoint", "", "--out", "{out}"],
    "infer --checkpoint": [
        "infer", "--checkpoint", "", "--dataset", "synthetic", "--root", "r", "--out", "{out}"
    ],
    "infer --root": [
        "infer", "--checkpoint", "m.ckpt", "--dataset", "synthetic", "--root", "", "--out", "{out}"
    ],
    "infer --out": [
        "infer", "--checkpoint", "m.ckpt", "--dataset", "synthetic", "--root", "r", "--out", ""
    ],
}  # fmt: skip


@pytest.mark.parametrize("argv", PATHS.values(), ids=PATHS.keys())
def test_an_empty_path_is_refused_in_one_line(tmp_path, monkeypatch, capsys, argv):
    """Catches: ``predict ''`` reading ``Path('')``, the current folder, and predicting every
    photo in it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "photo.png").write_bytes(b"")  # what predict '' would have read
    argv = [a.replace("{out}", str(tmp_path / "out")) for a in argv]
    assert main(argv) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    command = argv[0]
    assert re.fullmatch(
        rf"handuq {command}: error: argument \S+: an empty path \(see handuq {command} --help\)",
        line,
    )
    assert not (tmp_path / "out").exists()
