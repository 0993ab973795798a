"""JSON reading with errors that name the file, and compact numeric JSON writing."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from handuq.errors import InputError
from handuq.fileio import atomic_open

__all__ = ["read_json", "read_array_list", "write_json"]


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file; a missing or malformed file raises :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        return orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as error:
        raise InputError(path, f"not valid JSON ({error})") from None


def read_array_list(
    path: str | os.PathLike[str], shape: tuple[int, ...], count: int | None = None
) -> np.ndarray:
    """Read a JSON list of arrays of ``shape`` into ``(N, *shape)`` float64.

    Raises :class:`InputError` naming the file when the entries have another shape or the
    list does not have ``count`` entries.
    """
    data = read_json(path)
    try:
        array = np.asarray(data, dtype=np.float64)
    except (ValueError, TypeError):
        raise InputError(
            path, f"expected a list of {shape} arrays, entries differ in shape"
        ) from None
    size = int(np.prod(shape))
    if array.ndim == 0 or array.size != len(array) * size:
        raise InputError(path, f"expected entries of shape {shape}, got {array.shape[1:]}")
    array = array.reshape(len(array), *shape)
    if count is not None and len(array) != count:
        raise InputError(path, f"expected {count} entries, got {len(array)}")
    return array


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` (numpy arrays allowed) as compact JSON, atomically."""
    with atomic_open(path, "wb") as handle:
        handle.write(orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY))
