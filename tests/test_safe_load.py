"""No file a user hands to handuq runs code (:mod:`handuq.safe_load`).

The unpickler on its own: allowed globals resolve, others are refused or, for checkpoints,
become inert stand-ins; Python 2 pickles of numpy arrays read. Then a checkpoint whose pickle
calls ``os.system``: each malicious file would create a marker file when unpickled by the
standard library. Every command that reads a checkpoint is run on one file of each format (a
legacy non-zip torch file, a plain pickle, a ``torch.save`` zip); each must exit 2 with one
line naming the file, and the marker must not exist. This catches any reader that falls back
to ``pickle.load`` (as ``torch.load``'s legacy format does through ``pickle_module.load``).
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from handuq.cli import main
from handuq.data.synth import generate_dataset
from handuq.errors import InputError
from handuq.safe_load import (
    NUMPY_GLOBALS,
    Opaque,
    RefusedGlobalError,
    RestrictedUnpickler,
    expanded_size,
    read_checkpoint,
    unpickle,
)

FORMATS = ("legacy", "plain-pickle", "zip")


class _Payload:
    """Unpickling this calls ``os.system(command)``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple:
        return (os.system, (self.command,))


def _malicious(path: Path, marker: Path, kind: str) -> Path:
    payload = {"state_dict": {"x": torch.zeros(1)}, "handuq": _Payload(f"touch {marker}")}
    if kind == "legacy":
        torch.save(payload, path, _use_new_zipfile_serialization=False)
    elif kind == "zip":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload))
    return path


def test_the_unpickler_resolves_only_its_list_and_refuses_or_stands_in_for_the_rest():
    data = pickle.dumps({"path": Path("/data"), "values": [1.5, 2]}, protocol=2)
    with pytest.raises(RefusedGlobalError, match="pathlib.PosixPath"):
        RestrictedUnpickler(io.BytesIO(data), NUMPY_GLOBALS).load()
    loaded = RestrictedUnpickler(io.BytesIO(data), NUMPY_GLOBALS, stand_in=Opaque).load()
    assert loaded == {"path": {}, "values": [1.5, 2]} and isinstance(loaded["path"], Opaque)
    allowed = {**NUMPY_GLOBALS, "pathlib.PosixPath": Path}
    assert RestrictedUnpickler(io.BytesIO(data), allowed).load()["path"] == Path("/data")


def _calling(module: str, name: str, marker: Path) -> bytes:
    """A protocol-0 pickle calling ``module.name(...)``, which would create ``marker``."""
    command = f"touch {marker}" if name == "system" else f"open({str(marker)!r}, 'w')"
    return f"c{module}\n{name}\n(S'{command}'\ntR.".encode()


@pytest.mark.parametrize(("module", "name"), [("os", "system"), ("builtins", "eval")])
def test_unpickle_refuses_a_forbidden_global_naming_the_file(tmp_path, module, name):
    control, marker = tmp_path / "control", tmp_path / "ran"
    pickle.loads(_calling(module, name, control))
    assert control.exists()  # the payload really runs under the standard unpickler
    path = tmp_path / "meta.pkl"
    path.write_bytes(_calling(module, name, marker))
    with pytest.raises(InputError) as caught:
        unpickle(path)
    assert f"{module}.{name}" in str(caught.value) and str(path) in str(caught.value)
    assert not marker.exists()


def test_unpickle_reports_unreadable_files_by_name(tmp_path):
    with pytest.raises(InputError, match="is a folder, not a regular file"):
        unpickle(tmp_path)
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(b"\x80\x02not a pickle")
    with pytest.raises(InputError, match=f"{broken}: not a readable pickle"):
        unpickle(broken)


def test_the_payload_really_runs_under_plain_pickle(tmp_path):
    """The fixture itself: unpickled by the standard library, the file does create the marker
    (otherwise every test below would pass for nothing)."""
    marker = tmp_path / "ran"
    path = _malicious(tmp_path / "evil.pkl", marker, "plain-pickle")
    subprocess.run(
        [sys.executable, "-c", f"import pickle; pickle.load(open({str(path)!r}, 'rb'))"],
        check=False,
    )
    assert marker.exists()


@pytest.mark.parametrize("kind", FORMATS)
def test_read_checkpoint_never_runs_the_payload(tmp_path, kind):
    marker = tmp_path / "ran"
    path = _malicious(tmp_path / "evil.ckpt", marker, kind)
    try:
        read_checkpoint(path)
    except Exception:  # noqa: BLE001 - refusing is fine; running is not
        pass
    assert not marker.exists()


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("safe") / "synth"
    generate_dataset(root, 4, 4, seed=0, size_px=64)
    return root


def _commands(evil: Path, data: Path, out: Path) -> dict[str, list[str]]:
    image = next((data / "evaluation" / "rgb").glob("*.jpg"))
    return {
        "import-checkpoint": ["import-checkpoint", str(evil), "--out", str(out / "m.ckpt")],
        "infer": ["infer", "--checkpoint", str(evil), "--dataset", "synthetic", "--root",
                  str(data), "--out", str(out / "pred")],
        "predict": ["predict", str(image), "--checkpoint", str(evil), "--out", str(out / "p")],
        "export-onnx": ["export-onnx", str(evil), str(out / "m.onnx")],
        "train init_checkpoint": ["train", "--preset", "tiny", "--set",
                                  f"data.train.0.root={data}", "--set",
                                  f"model.init_checkpoint={evil}", "--max-steps", "1",
                                  "--out", str(out / "run")],
    }  # fmt: skip


@pytest.mark.parametrize("kind", FORMATS)
@pytest.mark.parametrize(
    "command", ["import-checkpoint", "infer", "predict", "export-onnx", "train init_checkpoint"]
)
def test_every_command_refuses_without_running_the_payload(
    tmp_path, data_root, capsys, kind, command
):
    marker = tmp_path / "ran"
    evil = _malicious(tmp_path / "evil.ckpt", marker, kind)
    code = main(_commands(evil, data_root, tmp_path)[command])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert not marker.exists()
    assert len(err.splitlines()) == 1 and str(evil) in err, err
    assert not (tmp_path / "run").exists()  # a refused run leaves no run folder


@pytest.mark.parametrize("kind", FORMATS)
def test_resume_from_a_malicious_last_ckpt_does_not_run_it(tmp_path, data_root, capsys, kind):
    marker = tmp_path / "ran"
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    evil = _malicious(run / "checkpoints" / "last.ckpt", marker, kind)
    code = main(["train", "--preset", "tiny", "--set", f"data.train.0.root={data_root}",
                 "--max-steps", "2", "--out", str(run), "--resume"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert not marker.exists()
    assert str(evil) in err, err


def test_unpickle_reads_plain_meta_pickles(tmp_path):
    meta = {"handPose": np.arange(48.0), "camMat": np.eye(3), "handBoundingBox": [1, 2, 3, 4]}
    meta["objName"], meta["scale"] = "mug", np.float32(0.5)
    path = tmp_path / "0000.pkl"
    path.write_bytes(pickle.dumps(meta, protocol=2))
    loaded = unpickle(path)
    np.testing.assert_array_equal(loaded["handPose"], meta["handPose"])
    assert loaded["objName"] == "mug" and loaded["scale"] == np.float32(0.5)
    assert loaded["handBoundingBox"] == [1, 2, 3, 4]


def test_python2_str_payload_decodes_as_latin1(tmp_path):
    # Python 2 str objects (opcode SHORT_BINSTRING) hold raw bytes; latin1 maps them 1:1.
    payload = textwrap.dedent(
        """\
        (dp0
        S'bs_style'
        p1
        S'l\\xe9s'
        p2
        s."""
    ).encode()
    path = tmp_path / "py2.pkl"
    path.write_bytes(payload)
    assert unpickle(path) == {"bs_style": "l\xe9s"}


def test_python2_numpy_array_pickle(tmp_path):
    # What numpy wrote under Python 2 (protocol 2): the raw data is a py2 str (SHORT_BINSTRING)
    # and the module is spelled numpy.core.multiarray.
    raw = struct.pack("<3d", 1.5, -2.0, 3.25)
    payload = (
        b"\x80\x02}q\x00U\x01aq\x01"
        b"cnumpy.core.multiarray\n_reconstruct\nq\x02cnumpy\nndarray\nq\x03"
        b"K\x00\x85q\x04U\x01bq\x05\x87q\x06Rq\x07"
        b"(K\x01K\x03\x85q\x08cnumpy\ndtype\nq\tU\x02f8q\nK\x00K\x01\x87q\x0bRq\x0c"
        b"(K\x03U\x01<q\rNNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tq\x0eb"
        b"\x89U\x18" + raw + b"q\x0ftq\x10bs."
    )
    path = tmp_path / "py2_array.pkl"
    path.write_bytes(payload)
    loaded = unpickle(path)
    assert loaded["a"].dtype == np.float64
    np.testing.assert_array_equal(loaded["a"], [1.5, -2.0, 3.25])


def _laughs(depth: int) -> list:
    value: list = [0.0]
    for _ in range(depth):
        value = [value, value]
    return value


def test_expanded_size_counts_each_reference_and_a_cycle_once():
    assert expanded_size(_laughs(3), 10**6) == 2**4 - 1 + 2**3  # lists, then the floats
    shared = [1, 2]
    assert expanded_size({"a": shared, "b": (shared, shared)}, 100) == 1 + 2 + 3 + (
        1 + 2 * 3
    )  # the dict, its keys, then its values
    cycle: list = []
    cycle.append(cycle)
    assert expanded_size(cycle, 100) == 2
    assert expanded_size(_laughs(60), 1000) == 1001  # capped: the count stays a small integer
    deep: list = []
    for _ in range(100_000):  # nesting deeper than Python's recursion limit
        deep = [deep]
    assert expanded_size(deep, 10**6) == 100_001


def test_a_billion_laughs_pickle_is_refused_within_a_second(tmp_path):
    """A 300-byte pickle of repeated references expanding to 2**40 values (numpy walked it
    into an array for minutes before a MemoryError): refused when loaded, naming the file."""
    import time

    path = tmp_path / "laughs.pkl"
    path.write_bytes(pickle.dumps([{"keypoints_2d": _laughs(40)}]))
    started = time.perf_counter()
    with pytest.raises(InputError, match=r"laughs\.pkl: .*more than the 10,000,000 values"):
        unpickle(path)
    with pytest.raises(pickle.UnpicklingError, match="billion-laughs"):
        RestrictedUnpickler(io.BytesIO(path.read_bytes()), NUMPY_GLOBALS).load()
    assert time.perf_counter() - started < 1.0
    fine = {"shapedirs": np.zeros((778, 3, 10)), "rows": [[1.0] * 63] * 1000}
    path.write_bytes(pickle.dumps(fine))
    assert unpickle(path)["rows"] == fine["rows"]
