"""MANO loading (no chumpy, no pickled code), the procedural stand-in hand, the smplx layer.

``load_mano(path)`` reads ``MANO_RIGHT.pkl`` or a converted ``.npz``; ``procedural_mano()`` is
the embedded stand-in (see :mod:`handuq.hand.procedural` and ``docs/hand.md``);
``HandLayer`` poses either through smplx and returns 21 joints in the OpenPose order.
"""

from handuq.hand.layer import HandLayer, HandOutput, build_hand_layer, default_mano_path
from handuq.hand.mano_io import ManoData, load_mano, restricted_load, save_mano_npz
from handuq.hand.procedural import procedural_mano

__all__ = [
    "HandLayer",
    "HandOutput",
    "ManoData",
    "build_hand_layer",
    "default_mano_path",
    "load_mano",
    "procedural_mano",
    "restricted_load",
    "save_mano_npz",
]
