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

Every reader is bounded in what a pickle expands to: :meth:`RestrictedUnpickler.load` refuses
an object whose shared containers, counted each time they are referenced, hold more than
:data:`MAX_PICKLE_VALUES` values (a "billion laughs": walking it into arrays took minutes and
gigabytes), before anything walks it.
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
from handuq.fileio import open_regular_file

__all__ = [
    "MAX_PICKLE_VALUES",
    "NUMPY_GLOBALS",
    "ExpansionError",
    "Opaque",
    "RefusedGlobalError",
    "RestrictedUnpickler",
    "expanded_size",
    "read_checkpoint",
    "unpickle",
]


MAX_PICKLE_VALUES = 10**7  # a MANO model or a data.pyd holds thousands; arrays count once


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

    def load(self) -> Any:
        """The unpickled object, once :func:`expanded_size` shows that walking it (as numpy
        does, converting nested lists) visits at most :data:`MAX_PICKLE_VALUES` values.

        Raises:
            ExpansionError: a pickle of repeated references (a "billion laughs").
        """
        loaded = super().load()
        if expanded_size(loaded, MAX_PICKLE_VALUES) > MAX_PICKLE_VALUES:
            raise ExpansionError
        return loaded

    def find_class(self, module: str, name: str) -> Any:
        key = f"{module}.{name}"
        if key in self.allowed:
            return self.allowed[key]
        if self.stand_in is None:
            raise RefusedGlobalError(key)
        return self.stand_in


class ExpansionError(pickle.UnpicklingError):
    """A pickle whose repeated references expand to more than :data:`MAX_PICKLE_VALUES`."""

    def __init__(self) -> None:
        super().__init__(
            f"its repeated references expand to more than the {MAX_PICKLE_VALUES:,} values "
            "a pickle may hold: a billion-laughs pickle"
        )


_CONTAINERS = (list, tuple, dict, set, frozenset)


def _children(value: Any) -> Any:
    """The values ``value`` holds, for :func:`expanded_size` (empty for a leaf)."""
    if isinstance(value, dict):
        return [*value.keys(), *value.values()]
    if isinstance(value, _CONTAINERS):
        return value
    if isinstance(value, np.ndarray) and value.dtype == object:
        return value.reshape(-1)
    return ()


def expanded_size(obj: Any, limit: int) -> int:
    """The number of values in ``obj`` with every shared container counted each time it is
    referenced (a cycle's back-reference once), each container walked once; capped at
    ``limit + 1``. Iterative: the nesting may be deep."""
    sizes: dict[int, int] = {}
    stack: list[tuple[Any, bool]] = [(obj, False)]
    while stack:
        value, walked = stack.pop()
        if walked:
            total = 1 + sum(sizes.get(id(child), 1) for child in _children(value))
            sizes[id(value)] = min(total, limit + 1)
            continue
        if id(value) in sizes:
            continue
        children = _children(value)
        sizes[id(value)] = 1  # until its children are counted: a cycle counts once
        if len(children):
            stack.append((value, True))
            stack.extend((child, False) for child in children if id(child) not in sizes)
    return sizes[id(obj)]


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
        with open_regular_file(path) as handle:
            return RestrictedUnpickler(handle, allowed, encoding="latin1").load()
    except InputError:
        raise
    except (RefusedGlobalError, ExpansionError) as error:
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
    open_regular_file(path).close()  # a FIFO, a device, a socket or a folder is refused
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
