"""The boxes file read by the library (``handuq.inference.boxes``), as ``handuq predict
--boxes`` reads it: the same checks and the same one-line errors, without the command."""

import json

import numpy as np
import pytest

from handuq.errors import InputError
from handuq.inference.boxes import ImageBoxes, boxes_for, read_boxes
from handuq.inference.images import HandBox
from handuq.inference.limits import DEFAULT_MAX_HANDS

from .test_hostile_predict import BAD_BOXES

K = [[600, 0, 320], [0, 600, 240], [0, 0, 1]]


def test_a_boxes_file_reads_as_checked_hands_and_cameras(tmp_path):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({
        "a.jpg": [{"box": [120, 80, 260, 230], "is_right": False}, [300, 90, 420, 220]],
        "b.png": {"hands": [{"box": [10, 20, 200, 210]}], "K": K},
    }))  # fmt: skip
    boxes = read_boxes(path)
    assert sorted(boxes) == ["a.jpg", "b.png"]
    a, b = boxes["a.jpg"], boxes["b.png"]
    assert isinstance(a, ImageBoxes) and a.K is None
    assert a.hands == [HandBox((120, 80, 260, 230), False), HandBox((300, 90, 420, 220), True)]
    assert b.K.dtype == np.float64 and b.K.tolist() == K


def test_an_image_is_named_by_its_path_then_its_file_name_then_its_stem():
    entries = {name: ImageBoxes([], None) for name in ("photos/a.jpg", "a.jpg", "a", "b")}
    assert boxes_for("photos/a.jpg", entries) == ("photos/a.jpg", entries["photos/a.jpg"])
    assert boxes_for("other/a.jpg", entries) == ("a.jpg", entries["a.jpg"])
    assert boxes_for("other/b.png", entries) == ("b", entries["b"])
    assert boxes_for("c.png", entries) == (None, None)


@pytest.mark.parametrize("content, problem", BAD_BOXES)
def test_the_library_raises_the_commands_one_line_errors(tmp_path, content, problem):
    """The messages ``handuq predict`` prints (``test_hostile_predict.py``) come from here."""
    path = tmp_path / "boxes.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(InputError) as info:
        read_boxes(path, max_hands=DEFAULT_MAX_HANDS)
    assert str(info.value) == f"{path}: entry 'b.png': {problem}"


def test_a_file_that_is_not_an_object_is_refused(tmp_path):
    path = tmp_path / "boxes.json"
    path.write_text("[[1, 2, 3, 4]]")
    with pytest.raises(InputError) as info:
        read_boxes(path)
    assert str(info.value) == f"{path}: expected an object {{image name: hands}}"
