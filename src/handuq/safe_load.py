"""Reading files that hold pickles (MANO models, HO3D meta files, checkpoints) without running
code from them.

One mechanism serves every reader: :class:`RestrictedUnpickler` resolves a pickle's global
(``module.name``) only from an allow-list, a mapping to the object the pickle gets; nothing is
imported by name, so no callable off the list (``os.system``, ``builtins.eval``) can be
reached. A global off the list is refused, or, where a reader asks for it, replaced by an
inert stand-in class. The readers differ only in their list:

=========================  ================================================  ===============
reader                     allow-list                                        other globals
=========================  ================================================  ===============
:func:`unpickle`           :data:`NUMPY_GLOBALS` (HO3D meta files), or the   refused
                           caller's (MANO adds chumpy / scipy.sparse
                           stand-ins: :mod:`handuq.hand.mano_io`)
:func:`read_checkpoint`    torch's ``weights_only`` list                     :class:`Opaque`
=========================  ================================================  ===============
"""

from __future__ import annotations

import builtins
import codecs
import importlib
import os
import pickle
import types
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from handuq.errors import InputError

__all__ = [
    "NUMPY_GLOBALS",
    "Opaque",
    "RefusedGlobalError",
    "RestrictedUnpickler",
    "read_checkpoint",
    "unpickle",
]


class RefusedGlobalError(pickle.UnpicklingError):
    """A pickle named a global that is not on the reader's allow-list."""

    def __init__(self, name: str) -> None:
        super().__init__(f"refusing to load pickle global {name} (not allowed)")
        self.name = name


class RestrictedUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` whose globals come only from ``allowed``.

    Args:
        file: the binary file to read.
        allowed: ``"module.name"`` -> the object the pickle gets for that global.
        stand_in: what any other global becomes; ``None`` refuses it
            (:class:`RefusedGlobalError`, before anything is called).
        **kwargs: :class:`pickle.Unpickler`'s (``encoding``, ...).
    """

    def __init__(
        self,
        file: IO[bytes],
        allowed: Mapping[str, Any],
        stand_in: type | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(file, **kwargs)
        self.allowed = allowed
        self.stand_in = stand_in

    def find_class(self, module: str, name: str) -> Any:
        key = f"{module}.{name}"
        if key in self.allowed:
            return self.allowed[key]
        if self.stand_in is None:
            raise RefusedGlobalError(key)
        return self.stand_in


def _multiarray_attr(name: str) -> Any:
    for module in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            return getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"numpy has no multiarray.{name}")


def _copyreg_reconstructor(cls: type, base: type, state: Any) -> Any:
    """``copy_reg._reconstructor`` limited to allowed classes (protocol 0/1 pickles)."""
    if base is not object or state is not None:
        raise pickle.UnpicklingError(f"unsupported _reconstructor({cls!r}, {base!r})")
    return cls.__new__(cls)


def _numpy_globals() -> dict[str, Any]:
    table: dict[str, Any] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        table[f"{module}._reconstruct"] = _multiarray_attr("_reconstruct")
        table[f"{module}.scalar"] = _multiarray_attr("scalar")
    for module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray"):
        table[f"{module}.ndarray"] = np.ndarray
        table[f"{module}.dtype"] = np.dtype
    names = ("set", "frozenset", "object", "list", "dict", "tuple", "int", "float", "bool")
    for builtins_module in ("__builtin__", "builtins"):
        for name in (*names, "str", "complex"):
            table[f"{builtins_module}.{name}"] = getattr(builtins, name)
    table["_codecs.encode"] = codecs.encode
    for module in ("copy_reg", "copyreg"):
        table[f"{module}._reconstructor"] = _copyreg_reconstructor
    return table


#: Plain Python containers and numpy arrays and scalars, as Python 2 and 3 pickle them.
NUMPY_GLOBALS: Mapping[str, Any] = types.MappingProxyType(_numpy_globals())


def unpickle(path: str | os.PathLike[str], allowed: Mapping[str, Any] = NUMPY_GLOBALS) -> Any:
    """Unpickle the file ``path`` resolving only the globals of ``allowed`` (latin1 decodes
    Python 2 strings byte for byte).

    Raises:
        InputError: naming the file, for a global off the list, an unreadable file or a
            broken pickle.
    """
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            return RestrictedUnpickler(handle, allowed, encoding="latin1").load()
    except RefusedGlobalError as error:
        raise InputError(path, str(error)) from None
    except OSError as error:
        raise InputError(path, f"cannot read file ({error.strerror or error})") from None
    except Exception as error:  # noqa: BLE001 - any unpickling failure is bad input
        raise InputError(path, f"not a readable pickle ({type(error).__name__}: {error})") from None


class Opaque(dict):
    """Stand-in for a class a checkpoint pickles that is not a tensor building block: an empty
    dict whatever the pickle gives it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def __setstate__(self, state: Any) -> None:
        """Drop the state: only tensors are read from checkpoints."""


def _torch_pickle_module(allowed: Mapping[str, Any]) -> types.SimpleNamespace:
    """A ``pickle_module`` for ``torch.load`` whose two entry points (``Unpickler``, for the zip
    and legacy formats, and ``load``, for the legacy format's header records and a plain
    pickle) both resolve only ``allowed``, other globals becoming :class:`Opaque`."""

    class Unpickler(RestrictedUnpickler):
        def __init__(self, file: IO[bytes], **kwargs: Any) -> None:
            super().__init__(file, allowed, Opaque, **kwargs)

    def load(file: IO[bytes], **kwargs: Any) -> Any:
        return Unpickler(file, **kwargs).load()

    return types.SimpleNamespace(
        __name__="handuq_restricted_pickle", Unpickler=Unpickler, load=load
    )


def read_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> Any:
    """``torch.load`` of the file ``path`` without running code from it.

    Tries ``weights_only=True`` (memory-mapped); a checkpoint whose metadata pickles other
    classes (HaMeR's yacs config, a path in Lightning's hyper-parameters) is read again with
    torch's ``weights_only`` allow-list, those classes becoming :class:`Opaque`.

    Raises:
        InputError: the file is missing or is not a torch checkpoint.
    """
    import torch  # here, so that the numpy pickles of MANO and HO3D load without torch
    from torch._weights_only_unpickler import _get_allowed_globals

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=True)
    except Exception:  # noqa: BLE001 - retried below, where a real failure is reported
        pass
    pickle_module = _torch_pickle_module(_get_allowed_globals())
    try:
        return torch.load(
            path, map_location=map_location, weights_only=False, pickle_module=pickle_module
        )
    except Exception as error:  # noqa: BLE001 - any failure means "not a readable checkpoint"
        raise InputError(path, f"not a readable torch checkpoint ({error})") from None
