import errno
import gc
import json
import os

import numpy as np
import pytest

from handuq.cli import Terminated
from handuq.errors import InputError
from handuq.fileio import (
    atomic_open,
    check_writable_file,
    check_writable_folder,
    json_bytes,
    read_json,
    write_json,
)


def test_failed_write_leaves_old_file(tmp_path):
    target = tmp_path / "metrics.json"
    write_json(target, {"a": 1}, pretty=True)
    with pytest.raises(RuntimeError):
        with atomic_open(target) as handle:
            handle.write("half")
            raise RuntimeError("boom")
    assert target.read_text().strip().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_failed_first_write_leaves_nothing(tmp_path):
    target = tmp_path / "sub" / "x.json"
    with pytest.raises(RuntimeError):
        with atomic_open(target) as handle:
            handle.write("half")
            raise RuntimeError("boom")
    assert not target.exists()


def test_written_files_get_the_usual_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", [1])
    finally:
        os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("stop", [KeyboardInterrupt, Terminated])
def test_a_base_exception_removes_the_temporary_file(tmp_path, stop):
    """``handuq.cli`` raises ``Terminated`` (a BaseException) on SIGTERM. Catches: a cleanup
    that handles ``Exception`` only, leaving ``.metrics.json.*.tmp`` behind."""
    target = tmp_path / "metrics.json"
    write_json(target, {"a": 1}, pretty=True)
    with pytest.raises(stop):
        with atomic_open(target) as handle:
            handle.write("half")
            raise stop
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    assert json.loads(target.read_text()) == {"a": 1}


def test_a_full_disk_names_the_target_and_keeps_the_old_file(tmp_path, monkeypatch):
    """The disk fills up when the data is flushed (an OSError without a file name). Catches:
    the bare error reaching the CLI, whose line then names no file."""
    target = tmp_path / "metrics.json"
    write_json(target, {"a": 1}, pretty=True)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("handuq.fileio.os.fsync", full)
    with pytest.raises(OSError) as info:
        write_json(target, {"a": 2}, pretty=True)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    assert json.loads(target.read_text()) == {"a": 1}


def test_writability_checks_refuse_without_creating(tmp_path):
    """Catches: a check that creates the folder it probes, or that root's permissions fool
    (a path below a regular file and ``/proc`` fail for root too)."""
    (tmp_path / "file").write_text("x")
    check_writable_folder(tmp_path / "new" / "deeper")
    check_writable_file(tmp_path / "new" / "model.onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    cases = [
        (check_writable_folder, tmp_path / "file" / "out", "is a file, not a folder"),
        (check_writable_folder, tmp_path / "file", "is a file, not a folder"),
        (check_writable_folder, "/proc/handuq_out", "cannot write in /proc"),
        (check_writable_file, tmp_path / "file" / "x.onnx", "is a file, not a folder"),
        (check_writable_file, tmp_path, "is a folder"),
    ]
    for check, path, problem in cases:
        with pytest.raises(InputError, match=problem) as info:
            check(path)
        assert str(info.value).startswith(f"{path}: ")


def test_pretty_json_keeps_non_finite_numbers_and_compact_json_takes_arrays(tmp_path):
    document = {"nll": float("nan"), "scale": np.float64(2.5), "counts": np.arange(3)}
    write_json(tmp_path / "metrics.json", document, pretty=True)
    text = (tmp_path / "metrics.json").read_text()
    assert text.startswith('{\n  "nll": NaN,') and text.endswith("}\n")
    back = read_json(tmp_path / "metrics.json")
    assert np.isnan(back["nll"]) and back["scale"] == 2.5 and back["counts"] == [0, 1, 2]
    joints = np.random.default_rng(0).normal(size=(4, 21, 3))
    write_json(tmp_path / "xyz.json", joints)
    assert (tmp_path / "xyz.json").read_bytes() == json_bytes(joints)
    assert np.array_equal(np.asarray(read_json(tmp_path / "xyz.json")), joints)


def test_bad_json_is_one_line_naming_the_file(tmp_path):
    (tmp_path / "bad.json").write_text("[[1.0, 2.0")
    (tmp_path / "folder.json").mkdir()
    cases = [("bad.json", "malformed or truncated JSON"), ("none.json", "file not found"),
             ("folder.json", "cannot read")]  # fmt: skip
    for name, problem in cases:
        with pytest.raises(InputError, match=problem) as info:
            read_json(tmp_path / name)
        assert str(info.value).startswith(f"{tmp_path / name}: ")
        assert "\n" not in str(info.value)


@pytest.mark.parametrize("enabled", [True, False])
def test_reading_restores_the_garbage_collector(tmp_path, enabled):
    good, bad = tmp_path / "ok.json", tmp_path / "bad.json"
    good.write_text("[[1.0, 2.0]]")
    bad.write_text("[[1.0, 2.0")
    (gc.enable if enabled else gc.disable)()
    try:
        assert read_json(good) == [[1.0, 2.0]]
        assert gc.isenabled() == enabled
        with pytest.raises(InputError, match="malformed"):
            read_json(bad)
        assert gc.isenabled() == enabled
    finally:
        gc.enable()
