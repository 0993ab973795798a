"""The files a run folder and the demo read back (``curve.csv``, a feature file) go through
the one regular-file reader: a FIFO, ``/dev/zero`` or garbage is one ``InputError`` naming the
file, at once."""

import os

import pytest

from handuq.errors import InputError
from handuq.training.curve import read_curve
from handuq.training.features import FeatureDataset


def _hostile(tmp_path, kind):
    path = tmp_path / f"{kind}.file"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "zero":
        os.symlink("/dev/zero", path)
    else:
        path.write_bytes(b"step,val/loss\n1,not a number\n")
    return path


@pytest.mark.parametrize("kind", ["fifo", "zero", "garbage"])
@pytest.mark.parametrize("reader", [read_curve, FeatureDataset], ids=["curve.csv", "features"])
def test_a_file_that_is_not_a_file_or_not_its_kind_is_refused(tmp_path, kind, reader):
    path = _hostile(tmp_path, kind)
    with pytest.raises(InputError) as refused:
        reader(path)
    assert str(path) in str(refused.value)


def test_no_curve_yet_is_no_rows(tmp_path):
    assert read_curve(tmp_path / "curve.csv") == []
