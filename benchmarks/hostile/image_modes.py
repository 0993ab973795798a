"""The ``image-modes`` class: Images in every mode PIL opens (16/32-bit, float, palette, CMYK,
alpha) and with an EXIF orientation, against their 8-bit, upright versions."""

from __future__ import annotations

from .cases import Case, Fx


def image_modes_cases(fx: Fx) -> list[Case]:
    return []
