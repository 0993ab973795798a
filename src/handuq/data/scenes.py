"""What the synthetic generator draws besides the hand itself: :class:`SceneConfig`, and the
named scenes of the demo and the run configs (:data:`SCENES`). Plain dataclasses, so that a run
config is checked without the renderer (:mod:`handuq.data.synth`) or torch.

Named scenes: ``freihand`` (the generator's FreiHAND-like defaults), ``front`` (hands seen from
the front, fingers up: no in-plane turn, no tilt, no back views) and ``front-occluded`` (those
views, 70 % of the images clean and the rest corrupted with occluders of twice the default
radius: the demo's data, where the corruption is what makes a hand hard;
``benchmarks/RESULTS_demo_heads.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from handuq.data.field_ranges import check_ranges, field_ranges, ranged

__all__ = ["DEFAULT_SCENE", "SCENES", "SCENE_RANGES", "SceneConfig", "get_scene"]


@dataclass(frozen=True)
class SceneConfig:
    """What the generator draws besides the hand itself (defaults: FreiHAND-like data).

    ``pose_scale`` multiplies the pose prior's component sizes :data:`handuq.data.synth.PCA_STD`;
    ``in_plane_deg``: turn about the optical axis, uniform in +-this; ``tilt_std_deg``: std of
    the tilt about a random axis in the image plane (clipped at 2.2 std); ``back_view_rate``:
    share of hands seen from the back; ``clean_fraction``: share of images without aleatoric
    corruption; ``occluder_scale``: multiplies the occluders' radii
    (:func:`handuq.data.corruption.sample_corruption`). Each must lie in its
    :data:`SCENE_RANGES` (beyond them a pose or a view overflows into NaN joints, or an
    occluder covers the whole image).
    """

    pose_scale: float = ranged(1.0, 0.0, 10.0)
    in_plane_deg: float = ranged(90.0, 0.0, 180.0)
    tilt_std_deg: float = ranged(35.0, 0.0, 180.0)
    back_view_rate: float = ranged(0.3, 0.0, 1.0)
    clean_fraction: float = ranged(0.25, 0.0, 1.0)
    occluder_scale: float = ranged(1.0, 0.0, 10.0)

    def __post_init__(self) -> None:
        check_ranges(self)

    def describe(self) -> str:
        """The fields that differ from the defaults, ``name=value`` (``defaults`` if none)."""
        changed = [
            f"{f.name}={getattr(self, f.name):g}"
            for f in fields(self)
            if getattr(self, f.name) != f.default
        ]
        return ", ".join(changed) or "defaults"


SCENE_RANGES = field_ranges(SceneConfig)  # the values each SceneConfig field accepts
DEFAULT_SCENE = SceneConfig()


_FRONT = SceneConfig(in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0)
SCENES: dict[str, SceneConfig] = {
    "freihand": SceneConfig(),
    "front": _FRONT,
    "front-occluded": replace(_FRONT, clean_fraction=0.7, occluder_scale=2.0),
}


def get_scene(name: str) -> SceneConfig:
    """The :class:`SceneConfig` called ``name``; ``ValueError`` lists the valid names."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; valid scenes: {', '.join(SCENES)}")
    return SCENES[name]
