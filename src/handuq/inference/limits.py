"""The limits an input image must keep, and the most hands it has (``handuq predict`` reads
them for its flags without importing torch or numpy)."""

from PIL import Image

__all__ = [
    "DEFAULT_MAX_HANDS",
    "DEFAULT_MAX_PIXELS",
    "MAX_ASPECT_RATIO",
    "MAX_DECODABLE_PIXELS",
    "MIN_SIDE_PX",
]

DEFAULT_MAX_HANDS = 4  # hands detected (or given in --boxes) per image unless --max-hands says
DEFAULT_MAX_PIXELS = 40_000_000  # pixels per image unless --max-pixels says otherwise
MAX_DECODABLE_PIXELS = 2 * Image.MAX_IMAGE_PIXELS  # above it PIL refuses to open an image
MIN_SIDE_PX = 16
MAX_ASPECT_RATIO = 20
