"""MANO files: chumpy-style pickles read without chumpy, refused globals, .npz round trip."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handuq.cli import main
from handuq.errors import InputError
from handuq.hand import load_mano, procedural_mano, save_mano_npz

# Stand-in chumpy, written to a temporary folder as a package named ``chumpy``: the same
# pickled state as mattloper/chumpy (``Ch.__getstate__`` drops ``_parents`` and ``_cache``;
# ``Ch`` keeps its value in ``x``; ``Select`` keeps ``a``, ``idxs`` and ``preferred_shape``).
_CHUMPY_CH = """
import weakref
import numpy as np

class Ch(object):
    dterms = ["x"]
    terms = []

    def __init__(self, x=None):
        self.x = np.asarray(x, np.float64)
        self._dirty_vars = set(["x"])
        self._itr = None
        self._parents = weakref.WeakKeyDictionary()
        self._cache = {"r": None, "drs": weakref.WeakKeyDictionary()}
        self._depends_on_deps = {}
        self._make_dense = False
        self._make_sparse = False

    def __getstate__(self):
        state = dict(self.__dict__)
        del state["_parents"]
        del state["_cache"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
"""
_CHUMPY_REORDERING = """
import numpy as np
from .ch import Ch

class Permute(Ch):
    pass

class Select(Permute):
    terms = ["idxs", "preferred_shape"]
    dterms = ["a"]

    def __init__(self, a, idxs, preferred_shape):
        Ch.__init__(self, 0.0)
        del self.x
        self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape
"""
# Runs with the stand-in chumpy importable: builds MANO_RIGHT-like pickles and the expected
# plain arrays. shapedirs is a Select over a Ch holding it in a shuffled order.
_WRITER = """
import pickle, sys
import numpy as np
import scipy.sparse as sp
import chumpy.ch as ch
import chumpy.reordering as ro

src = np.load(sys.argv[1])
rng = np.random.default_rng(0)
shapedirs = src["shapedirs"]
perm = rng.permutation(shapedirs.size)
stored = np.empty(shapedirs.size)
stored[perm] = shapedirs.ravel()
raw = {
    "v_template": ch.Ch(src["v_template"]),
    "f": src["f"].astype(np.uint32),
    "J_regressor": sp.csc_matrix(src["J_regressor"]),
    "weights": ch.Ch(src["weights"]),
    "kintree_table": src["kintree_table"],
    "shapedirs": ro.Select(ch.Ch(stored), perm, shapedirs.shape),
    "posedirs": ch.Ch(src["posedirs"]),
    "hands_components": src["hands_components"],
    "hands_mean": src["hands_mean"],
    "hands_coeffs": rng.standard_normal((4, 45)),
    "bs_style": "lbs",
    "bs_type": "lrotmin",
    "J": ch.Ch(src["J_regressor"] @ src["v_template"]),
}
with open(sys.argv[2], "wb") as handle:
    pickle.dump(raw, handle, protocol=2)
"""
# Modern module names -> the 2017 (Python 2 era) spellings found in the published files.
_OLD_SPELLINGS = {
    b"numpy._core.multiarray\n": b"numpy.core.multiarray\n",
    b"scipy.sparse._csc\n": b"scipy.sparse.csc\n",
}


@pytest.fixture(scope="module")
def chumpy_pickle(tmp_path_factory) -> tuple[Path, Path]:
    """A chumpy-style MANO pickle (``.pkl``) and the arrays it holds (``.npz``)."""
    root = tmp_path_factory.mktemp("chumpy_pickle")
    package = root / "standin" / "chumpy"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "ch.py").write_text(_CHUMPY_CH)
    (package / "reordering.py").write_text(_CHUMPY_REORDERING)
    expected = root / "expected.npz"
    save_mano_npz(procedural_mano(), expected)
    pkl = root / "MANO_RIGHT.pkl"
    subprocess.run(
        [sys.executable, "-c", _WRITER, str(expected), str(pkl)],
        check=True,
        cwd=root / "standin",
        env={"PYTHONPATH": str(root / "standin"), "PATH": ""},
    )
    return pkl, expected


_READER = """
import json, sys
import numpy as np
try:
    import chumpy
    print(json.dumps({"chumpy": True}))
    sys.exit(0)
except ImportError:
    pass
from handuq.hand import load_mano
data = load_mano(sys.argv[1])
expected = np.load(sys.argv[2], allow_pickle=False)
diff = {k: float(np.abs(getattr(data, k) - expected[k]).max()) for k in expected.files}
dtypes = {k: str(getattr(data, k).dtype) for k in expected.files}
print(json.dumps({"chumpy": False, "diff": diff, "dtypes": dtypes}))
"""


@pytest.mark.parametrize("spelling", ["current", "2017"])
def test_chumpy_pickle_loads_without_chumpy(chumpy_pickle, tmp_path, spelling):
    pkl, expected = chumpy_pickle
    payload = pkl.read_bytes()
    assert b"chumpy.ch\nCh\n" in payload and b"chumpy.reordering\nSelect\n" in payload
    if spelling == "2017":
        for new, old in _OLD_SPELLINGS.items():
            assert new in payload
            payload = payload.replace(new, old)
        pkl = tmp_path / "MANO_RIGHT.pkl"
        pkl.write_bytes(payload)
    result = subprocess.run(
        [sys.executable, "-c", _READER, str(pkl), str(expected)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=True,
    )
    report = json.loads(result.stdout)
    assert report["chumpy"] is False  # the reading process cannot import chumpy
    assert report["diff"].keys() == set(np.load(expected).files)
    assert max(report["diff"].values()) == 0.0
    assert report["dtypes"]["f"] == "int64" and report["dtypes"]["v_template"] == "float64"


def _malicious_pickle(path: Path, marker: Path, module: str, name: str) -> None:
    """A protocol-0 pickle calling ``module.name(command)`` inside a MANO-like dict."""
    command = f"touch {marker}" if name == "system" else f"open({str(marker)!r}, 'w')"
    payload = (
        b"(dp0\nS'v_template'\np1\n" + f"c{module}\n{name}\n(S'{command}'\ntR".encode() + b"p2\ns."
    )
    path.write_bytes(payload)


@pytest.mark.parametrize(("module", "name"), [("os", "system"), ("builtins", "eval")])
def test_pickle_with_forbidden_global_is_refused_and_not_run(tmp_path, module, name):
    marker = tmp_path / "executed"
    path = tmp_path / "MANO_RIGHT.pkl"
    _malicious_pickle(path, marker, module, name)
    # the payload really runs under the standard unpickler (checked on a copy of the marker)
    control = tmp_path / "control"
    _malicious_pickle(tmp_path / "control.pkl", control, module, name)
    pickle.loads((tmp_path / "control.pkl").read_bytes())
    assert control.exists()
    with pytest.raises(InputError) as caught:
        load_mano(path)
    assert f"{module}.{name}" in str(caught.value) and str(path) in str(caught.value)
    assert not marker.exists()


def test_npz_round_trip_is_pickle_free(tmp_path):
    data = procedural_mano()
    path = save_mano_npz(data, tmp_path / "sub" / "mano.npz")
    with np.load(path, allow_pickle=False) as archive:
        assert sorted(archive.files) == sorted(data.as_dict())
    loaded = load_mano(path)
    for key, value in data.as_dict().items():
        np.testing.assert_array_equal(getattr(loaded, key), value)
    assert [p.name for p in path.parent.iterdir()] == ["mano.npz"]  # no temporary left


def test_convert_mano_command_round_trip(chumpy_pickle, tmp_path, capsys):
    pkl, expected = chumpy_pickle
    out = tmp_path / "MANO_RIGHT.npz"
    assert main(["convert-mano", str(pkl), str(out)]) == 0
    with np.load(out, allow_pickle=False) as converted, np.load(expected) as reference:
        for key in reference.files:
            np.testing.assert_array_equal(converted[key], reference[key])
    assert str(out) in capsys.readouterr().out


def test_convert_mano_bad_input_is_one_line_exit_2(tmp_path, capsys):
    missing = tmp_path / "absent.pkl"
    assert main(["convert-mano", str(missing), str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(missing) in err
    corrupt = tmp_path / "corrupt.pkl"
    corrupt.write_bytes(b"\x80\x02not a pickle")
    assert main(["convert-mano", str(corrupt), str(tmp_path / "o.npz")]) == 2
    assert str(corrupt) in capsys.readouterr().err
    assert not (tmp_path / "o.npz").exists()
    assert main(["convert-mano", str(missing), str(tmp_path / "o.pkl")]) == 2
    assert ".npz" in capsys.readouterr().err


def test_wrong_shape_and_missing_key_name_the_key(tmp_path):
    arrays = procedural_mano().as_dict()
    bad = dict(arrays, weights=arrays["weights"][:, :15])
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(InputError, match=r"weights.*\(778, 16\).*\(778, 15\)"):
        load_mano(tmp_path / "bad.npz")
    missing = {k: v for k, v in arrays.items() if k != "hands_mean"}
    with open(tmp_path / "missing.pkl", "wb") as handle:
        pickle.dump(missing, handle, protocol=2)
    with pytest.raises(InputError, match="hands_mean"):
        load_mano(tmp_path / "missing.pkl")


@pytest.mark.parametrize("where", ["/dev/zero", "folder.pkl"])
def test_a_path_that_is_not_a_file_is_named_as_such(tmp_path, where):
    """``convert-mano /dev/zero`` said "MANO model file not found". Catches a device or a folder
    reported as missing."""
    path = Path(where) if where.startswith("/") else tmp_path / where
    if not path.exists():
        path.mkdir()
    with pytest.raises(InputError) as info:
        load_mano(path)
    assert str(info.value) == (
        f"{path}: not a regular file (a folder, device or pipe); give a MANO file"
    )
    with pytest.raises(InputError, match="MANO model file not found"):
        load_mano(tmp_path / "absent.pkl")
