"""Arrays from JSON files (FreiHAND's layout: a list of per-sample arrays), validated."""

from __future__ import annotations

import os

import numpy as np

from handuq.errors import InputError
from handuq.fileio import read_json

__all__ = ["read_array_list"]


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
