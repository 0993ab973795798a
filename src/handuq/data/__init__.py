"""Datasets: FreiHAND and HO3D loaders, crops and augmentation, the CPU renderer and the
synthetic generator (see ``docs/data.md``).

Every source yields :class:`RawSample` records; :class:`HandDataset` turns any of them into the
sample dict of ``docs/ARCHITECTURE.md`` and :class:`MixedDataset` mixes several by weight.
"""

from handuq.data.dataset import HandDataset, MixedDataset
from handuq.data.freihand import FreiHAND
from handuq.data.ho3d import HO3D, write_ho3d_submission
from handuq.data.sample import RawSample
from handuq.data.synth import generate_dataset

__all__ = [
    "HO3D",
    "FreiHAND",
    "HandDataset",
    "MixedDataset",
    "RawSample",
    "generate_dataset",
    "write_ho3d_submission",
]
