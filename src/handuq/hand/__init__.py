"""MANO loading (no chumpy, no pickled code), the procedural stand-in hand, the smplx layer.

``load_mano(path)`` reads ``MANO_RIGHT.pkl`` or a converted ``.npz``; ``procedural_mano()`` is
the embedded stand-in (see :mod:`handuq.hand.procedural` and ``docs/hand.md``);
``HandLayer`` poses either through smplx and returns 21 joints in the OpenPose order. The
layer (torch, smplx) is imported on first use, so file conversion stays light.
"""

from handuq.hand.mano_io import ManoData, load_mano, save_mano_npz
from handuq.hand.procedural import procedural_mano

__all__ = [
    "HandLayer",
    "HandOutput",
    "ManoData",
    "build_hand_layer",
    "default_mano_path",
    "load_mano",
    "procedural_mano",
    "save_mano_npz",
]

_LAYER_NAMES = ("HandLayer", "HandOutput", "build_hand_layer", "default_mano_path")


def __getattr__(name: str):  # noqa: ANN202 - module attribute
    if name in _LAYER_NAMES:
        from handuq.hand import layer

        return getattr(layer, name)
    raise AttributeError(f"module 'handuq.hand' has no attribute {name!r}")
