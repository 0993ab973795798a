import errno
import gc
import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handuq.errors import InputError
from handuq.fileio import (
    atomic_open,
    check_output_path,
    check_writable_file,
    check_writable_folder,
    hold_folder,
    json_bytes,
    lock_file,
    open_bounded,
    open_npz,
    open_regular_file,
    parse_yaml,
    read_json,
    read_npy,
    read_yaml,
    sha256_file,
    write_json,
    write_npz,
    write_together,
)
from handuq.signals import Stopped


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


@pytest.mark.parametrize("stop", [KeyboardInterrupt, Stopped(signal.SIGTERM)])
def test_a_base_exception_removes_the_temporary_file(tmp_path, stop):
    """``handuq.signals`` raises ``Stopped`` (a BaseException) on a stop signal. Catches: a cleanup
    that handles ``Exception`` only, leaving ``.metrics.json.*.tmp`` behind."""
    target = tmp_path / "metrics.json"
    write_json(target, {"a": 1}, pretty=True)
    with pytest.raises(type(stop) if isinstance(stop, BaseException) else stop):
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


def test_json_takes_arrays_and_numpy_scalars(tmp_path):
    document = {"nll": None, "scale": np.float64(2.5), "counts": np.arange(3)}
    write_json(tmp_path / "metrics.json", document, pretty=True)
    text = (tmp_path / "metrics.json").read_text()
    assert text.startswith('{\n  "nll": null,') and text.endswith("}\n")
    back = read_json(tmp_path / "metrics.json")
    assert back == {"nll": None, "scale": 2.5, "counts": [0, 1, 2]}
    joints = np.random.default_rng(0).normal(size=(4, 21, 3))
    write_json(tmp_path / "xyz.json", joints)
    assert (tmp_path / "xyz.json").read_bytes() == json_bytes(joints)
    assert np.array_equal(np.asarray(read_json(tmp_path / "xyz.json")), joints)


@pytest.mark.parametrize("pretty", [True, False])
@pytest.mark.parametrize(
    "document, name",
    [
        ({"pose": {"mpjpe_mm": float("inf")}}, "pose.mpjpe_mm: inf"),
        ({"hands": [{"joints_m": np.array([[0.1, np.nan]])}]}, "hands.0.joints_m: 1 NaN"),
        ([[0.1, 0.2], [float("nan"), 0.3]], "1: 1 NaN"),
        ({"rho": np.float32("nan")}, "rho: 1 NaN"),
    ],
)
def test_nothing_non_finite_is_written_and_the_value_is_named(tmp_path, document, name, pretty):
    """Catches: ``write_json`` without :func:`check_finite` (orjson writes ``null`` for NaN,
    :mod:`json` writes ``NaN``) or a check that misses a nested value, a numpy scalar, or a
    list of floats; the old file must stay as it was."""
    target = tmp_path / "out.json"
    write_json(target, {"old": 1})
    with pytest.raises(InputError) as info:
        write_json(target, document, pretty=pretty)
    assert str(info.value).startswith(f"{target}: {name}")
    assert str(info.value).endswith("nothing written")
    assert read_json(target) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_npz_writes_check_every_array_by_name(tmp_path):
    target = tmp_path / "u.npz"
    write_npz(target, {"var": np.ones((2, 63)), "ids": np.arange(2)})
    with np.load(target, allow_pickle=False) as data:
        assert sorted(data.files) == ["ids", "var"]
    with pytest.raises(InputError, match=r"u.npz: cov_m2: 2 NaN or infinite values"):
        write_npz(target, {"cov_m2": np.array([np.inf, 1.0, -np.inf])})
    with np.load(target, allow_pickle=False) as data:
        assert sorted(data.files) == ["ids", "var"]


def _atomic_write(path):
    with atomic_open(path) as handle:
        handle.write("x")


def test_outputs_replace_only_regular_files(tmp_path):
    """The one output-path policy, through every writer (``atomic_path`` calls it). Catches:
    ``os.replace`` turning a pipe, a link or a device into a regular file (``export-onnx CKPT
    /dev/null`` as root did), and outputs created under ``/dev``, ``/proc`` or ``/sys``."""
    (tmp_path / "real.json").write_text("[1]")
    os.mkfifo(tmp_path / "pipe")
    os.symlink(tmp_path / "real.json", tmp_path / "link.json")
    os.symlink(tmp_path / "nowhere", tmp_path / "dangling.json")
    os.symlink("/dev", tmp_path / "devices")
    cases = [
        (tmp_path / "pipe", "is not a regular file"),
        (tmp_path / "link.json", "is a symbolic link"),
        (tmp_path / "dangling.json", "is a symbolic link"),
        (tmp_path, "is a folder"),
        (Path("/dev/null"), "cannot write in /dev"),
        (tmp_path / "devices" / "handuq.json", "cannot write in /dev"),
        (Path("/proc/handuq.json"), "cannot write in /proc"),
        (Path("/sys/handuq.json"), "cannot write in /sys"),
    ]
    for path, problem in cases:
        for write in (_atomic_write, lambda p: write_json(p, [1]), check_writable_file):
            with pytest.raises(InputError, match=problem) as info:
                write(path)
            assert str(info.value).startswith(f"{path}: ")
    assert stat.S_ISFIFO((tmp_path / "pipe").lstat().st_mode)
    assert (tmp_path / "link.json").is_symlink() and (tmp_path / "real.json").read_text() == "[1]"
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    write_json(tmp_path / "real.json", [2])  # a regular file is replaced
    assert read_json(tmp_path / "real.json") == [2]
    for folder in (Path("/dev/shm"),):
        if folder.is_dir():
            check_output_path(folder / "handuq-scratch.json")  # memory-backed storage


def test_bad_json_is_one_line_naming_the_file(tmp_path):
    (tmp_path / "bad.json").write_text("[[1.0, 2.0")
    (tmp_path / "folder.json").mkdir()
    (tmp_path / "deep.json").write_text("[" * 10_000 + "]" * 10_000)
    (tmp_path / "deep_objects.json").write_text('{"a":' * 10_000 + "1" + "}" * 10_000)
    (tmp_path / "twice.json").write_text('{"boxes": [], "is_right": true, "is_right": false}')
    (tmp_path / "big.json").write_text("[" + "0," * 600 + "0]")
    cases = [
        ("bad.json", "malformed or truncated JSON"),
        ("none.json", "file not found"),
        ("folder.json", "is a folder, not a regular file"),
        ("deep.json", "nested 10000 levels deep, more than the 32 allowed"),
        ("deep_objects.json", "nested 10000 levels deep, more than the 32 allowed"),
        ("twice.json", "the key 'is_right' appears twice in one object"),
        ("big.json", "1203 bytes, more than the 1000 this file may hold"),
    ]
    for name, problem in cases:
        with pytest.raises(InputError, match=problem) as info:
            read_json(tmp_path / name, max_bytes=1000 if name == "big.json" else 10**6)
        assert str(info.value).startswith(f"{tmp_path / name}: ")
        assert "\n" not in str(info.value)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    """``read_json`` of a FIFO with no writer blocked for ever in ``open``. Catches the reader
    opening without ``O_NONBLOCK`` (the alarm then ends the blocked ``open`` after 10 s)."""
    os.mkfifo(tmp_path / "boxes.json")

    def blocked(signum, frame):
        raise TimeoutError("the reader blocked on a FIFO")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(10)
    try:
        for reader in (read_json, read_yaml):
            with pytest.raises(InputError, match="boxes.json: is a FIFO, not a regular file"):
                reader(tmp_path / "boxes.json")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_json_depth_ignores_brackets_in_strings_and_reads_nan(tmp_path):
    """Catches a depth scan that counts brackets (or escaped quotes) inside strings."""
    brackets = "[" * 36
    text = f'{{"path": "a{brackets}\\\\", "q": "\\"{brackets}", "v": [NaN, 1]}}'
    (tmp_path / "ok.json").write_text(text)
    data = read_json(tmp_path / "ok.json")
    assert data["path"].endswith("\\") and data["q"].startswith('"[')
    assert np.isnan(data["v"][0])
    (tmp_path / "at_limit.json").write_text("[" * 32 + "]" * 32)
    assert read_json(tmp_path / "at_limit.json") is not None
    (tmp_path / "over.json").write_text("[" * 33 + "]" * 33)
    with pytest.raises(InputError, match="nested 33 levels deep"):
        read_json(tmp_path / "over.json")


@pytest.mark.parametrize(
    "text, problem",
    [
        ("a: 1\nb: 2\na: 3\n", "line 3, column 1: the key 'a' appears twice in one mapping"),
        (
            "x: !!python/object/apply:os.system [echo hi]\n",
            "line 1, column 4: could not determine a constructor for the tag "
            "'tag:yaml.org,2002:python/object/apply:os.system'",
        ),
        (
            "a: " + "[" * 10_000 + "]" * 10_000 + "\n",
            "line 1, column 1003: exceeded maximum nesting depth",
        ),
        ("a: " + "[" * 40 + "]" * 40 + "\n", "line 1, column 35: nested more than 32 levels deep"),
        (
            "l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n"
            + "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]\n" for i in range(1, 9)),
            "line 1, column 1: its aliases expand to 1.23e+09 values (at most 1,000,000): "
            "a billion-laughs document",
        ),
        ("a: [1, 2\n", "line 2, column 1: did not find expected ',' or ']'"),
        ("a: 1\n b: 2\n", "line 2, column 3: mapping values are not allowed in this context"),
    ],
    ids=[
        "repeated-key",
        "python-tag",
        "deep",
        "deeper-than-32",
        "billion-laughs",
        "unclosed",
        "indentation",
    ],  # fmt: skip
)
def test_yaml_is_read_within_bounds_in_one_line(tmp_path, text, problem):
    """Catches PyYAML's own errors reaching the user (4-8 lines, or a RecursionError for deep
    nesting), the last of two repeated keys winning silently, a tag that builds objects, and
    aliases expanding to a billion values (9 lines of text; whatever walks the value, such as
    an error message showing it, then runs out of memory)."""
    path = tmp_path / "run.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_yaml(path)
    assert str(info.value) == f"{path}: not valid YAML: {problem}"


def test_yaml_files_are_bounded_and_utf8(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_bytes(b"optim:\n  lr: 1e-5\nname: caf\xe9\n")
    with pytest.raises(InputError, match=r"run.yaml: not UTF-8 text \(byte 27\)"):
        read_yaml(path)
    path.write_text("a: [" + "1, " * 1000 + "1]\n")
    with pytest.raises(InputError, match="3007 bytes, more than the 1000"):
        read_yaml(path, max_bytes=1000)
    assert read_yaml(path)["a"][-1] == 1
    assert parse_yaml("[0.9, 0.99]") == [0.9, 0.99]
    assert parse_yaml("lr: &lr 1.0e-4\nhead_lr: *lr\n") == {"lr": 1e-4, "head_lr": 1e-4}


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


def test_sha256_file_is_the_digest_of_the_bytes_and_names_an_unreadable_file(tmp_path):
    data = bytes(range(256)) * 5000  # over one 1 MiB chunk
    (tmp_path / "blob").write_bytes(data)
    assert sha256_file(tmp_path / "blob") == hashlib.sha256(data).hexdigest()
    with pytest.raises(InputError) as info:
        sha256_file(tmp_path / "missing")
    assert str(info.value) == f"{tmp_path / 'missing'}: file not found"


def test_a_held_folder_refuses_a_second_writer_and_leaves_nothing(tmp_path):
    """Catches: a second ``hold_folder`` of one folder (the second ``train`` into one run
    folder) taken while the first still holds it."""
    out = tmp_path / "new" / "out"
    with hold_folder(out):
        assert lock_file(out) == tmp_path / "new" / ".out.lock"
        assert not out.exists()  # the lock makes no folder look like a run
        with pytest.raises(InputError, match="another handuq command is writing") as refused:
            with hold_folder(tmp_path / "new" / ".." / "new" / "out"):
                pass
        assert refused.value.path == str(tmp_path / "new" / ".." / "new" / "out")
        probe = subprocess.run(
            [sys.executable, "-c", f"from handuq.fileio import hold_folder\n"
             f"with hold_folder({str(out)!r}): pass"],
            capture_output=True, text=True,
        )  # fmt: skip
        assert probe.returncode != 0 and "another handuq command" in probe.stderr
    assert list(tmp_path.iterdir()) == []  # the lock file and the folder made for it are gone
    with hold_folder(out):  # free again
        pass


def test_a_socket_is_named_as_a_socket(tmp_path):
    """os.open fails on a socket (ENXIO): the refusal says what it is, not "cannot open"."""
    import socket

    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(tmp_path / "s"))
        with pytest.raises(InputError, match=r"/s: is a socket, not a regular file$"):
            open_regular_file(tmp_path / "s")


def test_open_bounded_refuses_a_file_over_its_bound_before_reading(tmp_path):
    (tmp_path / "big").write_bytes(bytes(101))
    with open_bounded(tmp_path / "big", 101) as handle:
        assert len(handle.read()) == 101
    with pytest.raises(InputError, match=r"big: 101 bytes, more than the 100 this file may hold"):
        open_bounded(tmp_path / "big", 100)


def _npy_header(shape: tuple[int, ...]) -> bytes:
    import io

    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue()


def test_array_headers_claiming_more_than_the_file_holds_are_refused_before_allocating(tmp_path):
    """A 200-byte .npy or .npz member claiming 256 TiB: refused naming the file and the member,
    not a MemoryError (numpy allocates the claimed array before reading into it)."""
    import zipfile

    claim = (2**45,)
    (tmp_path / "a.npy").write_bytes(_npy_header(claim) + bytes(64))
    with zipfile.ZipFile(tmp_path / "a.npz", "w") as archive:
        archive.writestr("cov.npy", _npy_header(claim) + bytes(64))
    with pytest.raises(InputError, match=r"a\.npy: the array: its header claims shape \(35184"):
        read_npy(tmp_path / "a.npy", 2**20)
    with pytest.raises(InputError, match=r"a\.npz: cov\.npy: its header claims shape \(35184"):
        with open_npz(tmp_path / "a.npz", 2**20):
            pass
    np.save(tmp_path / "b.npy", np.arange(6.0))
    np.savez(tmp_path / "b.npz", cov=np.arange(6.0))
    assert read_npy(tmp_path / "b.npy", 2**20).tolist() == list(range(6))
    with open_npz(tmp_path / "b.npz", 2**20) as archive:
        assert archive["cov"].tolist() == list(range(6))
    np.savez_compressed(tmp_path / "c.npz", cov=np.zeros(1000))  # 8 kB in 0.3 kB
    with pytest.raises(InputError, match=r"c\.npz: cov\.npy: claims 8128 bytes, more than the"):
        with open_npz(tmp_path / "c.npz", 2000):
            pass


def _failing_fsync(monkeypatch, failing_call):
    """``os.fsync`` failing on its ``failing_call``-th call as a full disk does (ENOSPC, no
    file name)."""
    calls = []
    sync = os.fsync

    def fsync(fd):
        calls.append(fd)
        if len(calls) == failing_call:
            raise OSError(errno.ENOSPC, "No space left on device")
        sync(fd)

    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.parametrize("failing_call", [1, 2])
def test_files_written_together_land_all_or_none(tmp_path, monkeypatch, failing_call):
    """Catches: writing a set one file at a time (a full disk on the second file left the
    first: predict's JSON without its PNG); the old versions stay, nothing temporary does."""
    png, record = tmp_path / "out" / "a.png", tmp_path / "out" / "a.json"
    write_together({png: b"new png", record: b"[1]"})
    assert png.read_bytes() == b"new png" and record.read_bytes() == b"[1]"
    png.unlink()
    record.write_bytes(b"[0]")
    _failing_fsync(monkeypatch, failing_call)
    with pytest.raises(OSError) as error:
        write_together({png: b"newer png", record: b"[2]"})
    failed = png if failing_call == 1 else record
    assert error.value.filename == str(failed) and error.value.errno == errno.ENOSPC
    assert not png.exists() and record.read_bytes() == b"[0]"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.json"]


def test_a_rename_failing_part_way_removes_the_files_already_renamed(tmp_path, monkeypatch):
    png, record = tmp_path / "a.png", tmp_path / "a.json"
    replace = os.replace

    def replace_once(source, target):
        if Path(target) == record:
            raise OSError(errno.EIO, "Input/output error")
        replace(source, target)

    monkeypatch.setattr(os, "replace", replace_once)
    with pytest.raises(OSError, match="Input/output error") as error:
        write_together({png: b"png", record: b"[]"})
    assert error.value.filename == str(record)
    assert list(tmp_path.iterdir()) == []


def test_a_target_that_is_not_a_file_refuses_the_whole_set(tmp_path):
    (tmp_path / "a.png").mkdir()
    with pytest.raises(InputError, match="a.png"):
        write_together({tmp_path / "a.json": b"[]", tmp_path / "a.png": b"png"})
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]
