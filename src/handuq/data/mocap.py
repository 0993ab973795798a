"""HaMeR's mocap set: unpaired MANO poses, the "real" hands of its pose discriminator.

The file (``freihand_mocap.npz`` in HaMeR's training data) holds ``hand_pose (N, 48)``
(axis-angle, the global orientation first) and ``betas (N, 10)``. As HaMeR's
``MoCapDataset``, the global orientation is dropped: a mocap hand is ``hand_pose (45,)``
(15 joints x 3, the full pose, ``flat_hand_mean=True``) and ``betas (10,)``.

The file is read with ``np.load(allow_pickle=False)`` (no code runs), each array checked for
its shape, a real dtype and finite values, each bounded in size before it is decompressed.

Draws are a function of ``(seed, step)`` alone, so a resumed run draws what the uninterrupted
run drew: as in :class:`handuq.training.sampling.StepSampler`, the draws of a run form one
sequence of passes over the ``N`` hands, pass ``p`` a permutation seeded by ``(seed, p)``
(HaMeR shuffles its mocap loader the same way, one permutation per epoch), and step ``s``
takes positions ``[s G, (s + 1) G)`` of it, ``G = count x world_size``, rank ``r`` the
``r``-th slice of ``count``.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from handuq.errors import InputError
from handuq.fileio import open_regular_file
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS, NUM_MANO_JOINTS

__all__ = ["MAX_ARRAY_BYTES", "MocapPoses"]

MAX_ARRAY_BYTES = 2**30  # FreiHAND's mocap set is about 25 MB
_ARRAYS = {"hand_pose": 3 * NUM_MANO_JOINTS, "betas": NUM_BETAS}


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """``hand_pose`` and ``betas`` of an ``.npz``, each at most :data:`MAX_ARRAY_BYTES`."""
    arrays = {}
    with open_regular_file(path) as handle:
        try:
            with zipfile.ZipFile(handle) as archive:
                for name in _ARRAYS:
                    try:
                        info = archive.getinfo(f"{name}.npy")
                    except KeyError:
                        found = ", ".join(n.removesuffix(".npy") for n in archive.namelist())
                        raise InputError(
                            path, f"no '{name}' array (it holds: {found or 'nothing'})"
                        ) from None
                    if info.file_size > MAX_ARRAY_BYTES:
                        raise InputError(
                            path, f"{name}: {info.file_size} bytes, more than {MAX_ARRAY_BYTES}"
                        )
                    with archive.open(info) as member:
                        arrays[name] = np.lib.format.read_array(member, allow_pickle=False)
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
            raise InputError(path, f"not a readable .npz archive ({error})") from None
        except MemoryError:  # an array header claiming more than the archive holds
            raise InputError(path, "an array's header claims more memory than exists") from None
    return arrays


class MocapPoses:
    """The mocap hands of an ``.npz``: ``hand_pose (N, 45)`` and ``betas (N, 10)`` float32.

    Raises:
        InputError: naming the file: missing, not an ``.npz``, an array missing, too large,
            of the wrong shape or dtype, with NaN or infinite values, no hands.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        arrays = _read_arrays(self.path)
        for name, width in _ARRAYS.items():
            array = arrays[name]
            if array.dtype.kind not in "fiu":
                raise InputError(self.path, f"{name}: expected real numbers, got {array.dtype}")
            if array.ndim != 2 or array.shape[1] != width:
                raise InputError(
                    self.path, f"{name}: expected shape (N, {width}), got {array.shape}"
                )
            bad = int(np.sum(~np.isfinite(array)))
            if bad:
                raise InputError(self.path, f"{name}: {bad} NaN or infinite values")
        count = {name: len(a) for name, a in arrays.items()}
        if count["hand_pose"] != count["betas"]:
            raise InputError(
                self.path,
                f"{count['hand_pose']} hand_pose rows but {count['betas']} betas rows",
            )
        if count["hand_pose"] == 0:
            raise InputError(self.path, "no hands (0 rows)")
        self.hand_pose = np.ascontiguousarray(arrays["hand_pose"][:, 3:], dtype=np.float32)
        self.betas = np.ascontiguousarray(arrays["betas"], dtype=np.float32)

    def __len__(self) -> int:
        return len(self.betas)

    def _pass_order(self, index: int, seed: int) -> np.ndarray:
        return np.random.default_rng([seed, index]).permutation(len(self))

    def indices(
        self, count: int, seed: int, step: int, rank: int = 0, world_size: int = 1
    ) -> np.ndarray:
        """``(count,)`` the hands drawn at ``step`` by ``rank`` of ``world_size`` (see the
        module docstring)."""
        if count < 0 or step < 0 or not 0 <= rank < world_size:
            raise ValueError(
                f"need count >= 0, step >= 0, 0 <= rank < world_size; got count {count}, "
                f"step {step}, rank {rank}, world_size {world_size}"
            )
        first = (step * world_size + rank) * count
        chosen = []
        position = first
        while position < first + count:
            index, offset = divmod(position, len(self))
            take = min(len(self) - offset, first + count - position)
            chosen.append(self._pass_order(index, seed)[offset : offset + take])
            position += take
        return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)

    def batch(
        self, count: int, seed: int, step: int, rank: int = 0, world_size: int = 1
    ) -> dict[str, torch.Tensor]:
        """``{"hand_pose": (count, 45), "betas": (count, 10)}`` float32 tensors (axis-angle,
        the 15 joints below the wrist) of :meth:`indices`."""
        chosen = self.indices(count, seed, step, rank, world_size)
        return {
            "hand_pose": torch.from_numpy(self.hand_pose[chosen]).reshape(
                -1, 3 * NUM_HAND_POSE_JOINTS
            ),
            "betas": torch.from_numpy(self.betas[chosen]),
        }
