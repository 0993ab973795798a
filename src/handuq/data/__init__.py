"""Datasets: FreiHAND and HO3D loaders, crops and augmentation, the CPU renderer and the
synthetic generator (see ``docs/data.md``).

Every source yields :class:`RawSample` records; :class:`HandDataset` turns any of them into the
sample dict of ``docs/ARCHITECTURE.md`` and :class:`MixedDataset` mixes several by weight.
"""

from handuq.lazy import lazy_names

__all__ = [
    "HO3D",
    "FreiHAND",
    "HandDataset",
    "MixedDataset",
    "RawSample",
    "generate_dataset",
    "write_ho3d_submission",
]

# name -> its module; imported on first use, so that a light module of the package (the run
# config reads handuq.data.hamer_filters) does not import the loaders and the renderer
_LAZY = {
    "HO3D": "ho3d",
    "FreiHAND": "freihand",
    "HandDataset": "dataset",
    "MixedDataset": "dataset",
    "RawSample": "sample",
    "generate_dataset": "synth",
    "write_ho3d_submission": "ho3d",
}


__getattr__ = lazy_names(__name__, _LAZY)
