"""HaMeR's data filters (its ``DATASETS.*`` keys, lower case), read by
:mod:`handuq.data.hamer_tars` and held by the run config as ``data.hamer_filters``."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["HamerFilters", "check_filters"]


@dataclass(frozen=True)
class HamerFilters:
    """HaMeR's data filters (``DATASETS.*``), with ``data_filtering/low1.yaml``'s values.

    Maps (a hand's labels change), applied in HaMeR's order:
    ``suppress_kp_conf_thresh`` (> 0: 2-D confidences below it become 0),
    ``suppress_betas_thresh`` (> 0: ``has_betas`` off when any ``|beta|`` exceeds it),
    ``poses_betas_simultaneous`` (``has_hand_pose`` and ``has_betas`` both on only if both
    were). Selections (a hand is dropped), after the maps: ``filter_no_poses`` (no
    ``has_hand_pose``), ``filter_num_kp`` (> 0: keep hands with more than that many 2-D
    confidences above ``filter_num_kp_thresh``), ``filter_reproj_thresh`` (> 0: drop hands
    whose fitting ``reprojection_loss`` is not below it; hands without one are kept),
    ``filter_min_bbox_size`` (> 0: keep hands whose smaller box side, px, exceeds it).
    Last, ``betas_reg`` (HaMeR's ``BETAS_REG``, on in its and the release's training configs):
    a hand without betas gets betas 0 with ``has_betas`` on, so its shape is regressed to the
    mean. ``suppress_bad_poses`` needs HaMeR's AMASS pose histogram, which handuq does not have:
    true is refused.
    """

    suppress_kp_conf_thresh: float = 0.3
    filter_num_kp: int = 4
    filter_num_kp_thresh: float = 0.0
    filter_reproj_thresh: float = 31000.0
    suppress_betas_thresh: float = 3.0
    suppress_bad_poses: bool = False
    poses_betas_simultaneous: bool = True
    filter_no_poses: bool = False
    filter_min_bbox_size: float = 0.0
    betas_reg: bool = True


def check_filters(filters: HamerFilters) -> None:
    """Refuse what handuq cannot run: ``suppress_bad_poses`` (``ValueError``)."""
    if filters.suppress_bad_poses:
        raise ValueError(
            "suppress_bad_poses needs HaMeR's AMASS pose histogram, which handuq does not have; "
            "set it false"
        )
