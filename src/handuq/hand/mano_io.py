"""Reading and writing MANO model files without chumpy and without executing pickled code.

``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (2017) are Python 2 pickles of a dict whose values are
numpy arrays, a ``scipy.sparse.csc_matrix`` (``J_regressor``) and chumpy objects (``Ch``, whose
value is its ``x``; ``Select``, the entries ``a.ravel()[idxs]`` reshaped to
``preferred_shape``; and a few other reorderings). :func:`load_mano` reads them with
:func:`handuq.safe_load.unpickle`: only the globals in :data:`ALLOWED_GLOBALS` resolve, numpy's
own array reconstruction runs, and every other allowed class becomes an inert :class:`_Pickled`
record of its arguments and state, turned into plain arrays afterwards. Any other global
(``os.system``, ``builtins.eval``, ...) is refused with :class:`handuq.errors.InputError` before
it is called. ``.npz`` files (:func:`save_mano_npz`) load with ``allow_pickle=False``.
"""

from __future__ import annotations

import os
import types
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from handuq.errors import InputError
from handuq.fileio import open_npz, write_npz
from handuq.safe_load import NUMPY_GLOBALS, unpickle
from handuq.topology import NUM_BETAS, NUM_FACES, NUM_MANO_JOINTS, NUM_VERTICES

__all__ = ["ALLOWED_GLOBALS", "ManoData", "load_mano", "save_mano_npz"]

_NUM_POSE = 3 * (NUM_MANO_JOINTS - 1)  # 45
MANO_BYTES = 2**28  # a MANO model is about 20 MB (posedirs 6890 x 3 x 135 float64)
# key -> (shape, dtype kind) as in MANO_RIGHT.pkl ("f" float, "i" integer)
_SCHEMA: dict[str, tuple[tuple[int, ...], str]] = {
    "v_template": ((NUM_VERTICES, 3), "f"),
    "f": ((NUM_FACES, 3), "i"),
    "J_regressor": ((NUM_MANO_JOINTS, NUM_VERTICES), "f"),
    "weights": ((NUM_VERTICES, NUM_MANO_JOINTS), "f"),
    "kintree_table": ((2, NUM_MANO_JOINTS), "i"),
    "shapedirs": ((NUM_VERTICES, 3, NUM_BETAS), "f"),
    "posedirs": ((NUM_VERTICES, 3, 9 * (NUM_MANO_JOINTS - 1)), "f"),
    "hands_components": ((_NUM_POSE, _NUM_POSE), "f"),
    "hands_mean": ((_NUM_POSE,), "f"),
}


@dataclass(frozen=True)
class ManoData:
    """A MANO model as plain numpy arrays, with the keys and shapes of ``MANO_RIGHT.pkl``.

    Floats are float64, integers int64 (``f`` as int64 too; MANO stores uint32).
    ``J_regressor`` is dense. ``hands_components`` rows are the pose PCA basis in the 45-d
    axis-angle space of the 15 articulated joints (MANO order), ``hands_mean`` the mean pose.
    """

    v_template: np.ndarray  # (778, 3) m
    f: np.ndarray  # (1538, 3) vertex ids
    J_regressor: np.ndarray  # (16, 778)  # noqa: N815 - MANO's key
    weights: np.ndarray  # (778, 16)
    kintree_table: np.ndarray  # (2, 16): parent row, joint id row
    shapedirs: np.ndarray  # (778, 3, 10) m per unit beta
    posedirs: np.ndarray  # (778, 3, 135) m per unit of (R - I)
    hands_components: np.ndarray  # (45, 45)
    hands_mean: np.ndarray  # (45,) rad

    def as_dict(self) -> dict[str, np.ndarray]:
        """The arrays by MANO key."""
        return {field.name: getattr(self, field.name) for field in fields(self)}


class _Pickled:
    """Inert stand-in for an allowed non-numpy class: keeps the arguments and the state."""

    module: str = ""
    name: str = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> _Pickled:
        obj = object.__new__(cls)
        obj.args = args
        obj.state = None
        return obj

    def __setstate__(self, state: Any) -> None:
        self.state = state


def _stand_in(module: str, name: str) -> type[_Pickled]:
    return type(name, (_Pickled,), {"module": module, "name": name})


def _mano_globals() -> dict[str, Any]:
    table = dict(NUMPY_GLOBALS)
    sparse_modules = {
        "csc_matrix": ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse"),
        "csr_matrix": ("scipy.sparse.csr", "scipy.sparse._csr", "scipy.sparse"),
        "coo_matrix": ("scipy.sparse.coo", "scipy.sparse._coo", "scipy.sparse"),
    }
    for name, modules in sparse_modules.items():
        for module in modules:
            table[f"{module}.{name}"] = _stand_in(module, name)
    chumpy = {
        "chumpy.ch": ("Ch",),
        "chumpy.reordering": (
            "Select",
            "Reshape",
            "transpose",
            "Concatenate",
            "AtleastNd",
            "Tile",
            "Repeat",
        ),
        "chumpy.ch_ops": ("add", "subtract", "multiply"),
    }
    for module, names in chumpy.items():
        for name in names:
            table[f"{module}.{name}"] = _stand_in(module, name)
    return table


#: ``module.name`` globals a MANO pickle may name (:data:`handuq.safe_load.NUMPY_GLOBALS`
#: and the chumpy / scipy.sparse stand-ins); anything else is refused.
ALLOWED_GLOBALS: Mapping[str, Any] = types.MappingProxyType(_mano_globals())


def _sparse_to_dense(obj: _Pickled) -> np.ndarray:
    state = obj.state if isinstance(obj.state, dict) else {}
    shape = tuple(int(s) for s in state.get("_shape", state.get("shape", ())))
    data = np.asarray(state["data"])
    if obj.name == "coo_matrix":
        matrix = sp.coo_matrix((data, (state["row"], state["col"])), shape=shape)
    else:
        cls = sp.csc_matrix if obj.name == "csc_matrix" else sp.csr_matrix
        matrix = cls((data, state["indices"], state["indptr"]), shape=shape)
    return np.asarray(matrix.todense())


def _chumpy_value(obj: _Pickled) -> np.ndarray:
    state = obj.state if isinstance(obj.state, dict) else {}
    name = obj.name
    if name == "Ch":
        return np.asarray(_to_plain(state["x"]))
    a = np.asarray(_to_plain(state.get("a", state.get("x"))))
    if name == "Select":
        result = a.ravel()[np.asarray(_to_plain(state["idxs"])).ravel()]
        if "preferred_shape" in state:
            result = result.reshape(_to_plain(state["preferred_shape"]))
        return result
    if name == "Reshape":
        return a.reshape(_to_plain(state["newshape"]))
    if name == "transpose":
        return np.transpose(a, axes=_to_plain(state.get("axes")))
    if name == "AtleastNd":
        return {1: np.atleast_1d, 2: np.atleast_2d, 3: np.atleast_3d}[state["ndims"]](a)
    if name == "Tile":
        return np.tile(a, _to_plain(state["reps"]))
    if name == "Repeat":
        return np.repeat(a, state["repeats"], state.get("axis"))
    if name == "Concatenate":
        parts = [np.asarray(_to_plain(state[t])) for t in state["dterms"]]
        return np.concatenate(parts, axis=state["axis"])
    operands = [np.asarray(_to_plain(state[k])) for k in ("a", "b")]
    return {"add": np.add, "subtract": np.subtract, "multiply": np.multiply}[name](*operands)


def _to_plain(value: Any) -> Any:
    """Replace stand-ins (recursively) by numpy arrays."""
    if isinstance(value, _Pickled):
        if value.module.startswith("scipy.sparse"):
            return _sparse_to_dense(value)
        return _chumpy_value(value)
    if isinstance(value, dict):
        return {key: _to_plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_to_plain(item) for item in value)
    return value


def _validate(raw: dict[str, Any], path: Path) -> ManoData:
    arrays: dict[str, np.ndarray] = {}
    for key, (shape, kind) in _SCHEMA.items():
        if key not in raw:
            raise InputError(path, f"missing MANO key {key!r}")
        try:
            array = np.asarray(raw[key])
        except (TypeError, ValueError) as error:
            raise InputError(path, f"MANO key {key!r} is not an array ({error})") from None
        if array.shape != shape:
            raise InputError(path, f"MANO key {key!r}: expected shape {shape}, got {array.shape}")
        if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
            raise InputError(path, f"MANO key {key!r}: expected real numbers, got {array.dtype}")
        if not np.all(np.isfinite(array)):
            bad = int(np.size(array) - np.count_nonzero(np.isfinite(array)))
            raise InputError(path, f"MANO key {key!r}: {bad} non-finite values (NaN or inf)")
        if kind != "f" and not np.array_equal(array, np.round(array)):
            raise InputError(path, f"MANO key {key!r}: expected integer ids, got fractions")
        target = np.float64 if kind == "f" else np.int64
        arrays[key] = np.ascontiguousarray(array, dtype=target)
    if arrays["f"].min() < 0 or arrays["f"].max() >= NUM_VERTICES:
        raise InputError(path, f"MANO key 'f': vertex ids outside 0..{NUM_VERTICES - 1}")
    return ManoData(**arrays)


def _read_pickle(path: Path) -> Any:
    """Unpickle a MANO ``.pkl`` with :data:`ALLOWED_GLOBALS`; stand-ins for chumpy and
    scipy.sparse objects come back as numpy arrays."""
    raw = unpickle(path, ALLOWED_GLOBALS)
    try:
        return _to_plain(raw)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as error:
        raise InputError(path, f"cannot rebuild a chumpy/sparse value ({error!r})") from None


def _load_npz(path: Path) -> dict[str, Any]:
    try:
        with open_npz(path, MANO_BYTES) as archive:
            return {key: archive[key] for key in archive.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
        raise InputError(path, f"not a readable MANO .npz ({error})") from None


def load_mano(path: str | os.PathLike[str]) -> ManoData:
    """Read a MANO model from ``.pkl`` (restricted unpickler) or ``.npz`` (no pickle).

    Raises :class:`~handuq.errors.InputError` naming the file for a missing or unreadable
    file, a refused pickle global, or a missing key / wrong shape.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "MANO model file not found")
    if not path.is_file():
        raise InputError(path, "not a regular file (a folder, device or pipe); give a MANO file")
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        raw = _read_pickle(path)
        if not isinstance(raw, dict):
            raise InputError(path, f"expected a dict of MANO arrays, got {type(raw).__name__}")
    elif suffix == ".npz":
        raw = _load_npz(path)
    else:
        raise InputError(path, f"expected a MANO .pkl or .npz file, got {suffix or 'no suffix'!r}")
    return _validate(raw, path)


def save_mano_npz(data: ManoData, path: str | os.PathLike[str]) -> Path:
    """Write ``data`` as an uncompressed pickle-free ``.npz``, atomically; returns the path."""
    path = Path(path)
    write_npz(path, data.as_dict())
    return path
