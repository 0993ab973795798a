import errno
import json
import os

import pytest

from handuq.cli import Terminated
from handuq.errors import InputError
from handuq.fileio import (
    atomic_open,
    check_writable_file,
    check_writable_folder,
    write_json_atomic,
)


def test_failed_write_leaves_old_file(tmp_path):
    target = tmp_path / "metrics.json"
    write_json_atomic(target, {"a": 1})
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
        write_json_atomic(tmp_path / "a.json", [1])
    finally:
        os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("stop", [KeyboardInterrupt, Terminated])
def test_a_base_exception_removes_the_temporary_file(tmp_path, stop):
    """``handuq.cli`` raises ``Terminated`` (a BaseException) on SIGTERM. Catches: a cleanup
    that handles ``Exception`` only, leaving ``.metrics.json.*.tmp`` behind."""
    target = tmp_path / "metrics.json"
    write_json_atomic(target, {"a": 1})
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
    write_json_atomic(target, {"a": 1})

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("handuq.fileio.os.fsync", full)
    with pytest.raises(OSError) as info:
        write_json_atomic(target, {"a": 2})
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
