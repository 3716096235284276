"""One pair's flow measurement, as every stats source yields it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import rotation_angle_deg


@dataclass
class PairStats:
    sequence: str
    frame0: str
    frame1: str
    rotation_deg: float
    translation_m: float | None
    rot_flow_px: float
    trans_flow_px: float
    num_points: int
    # mean length of the translational flow that no single depth explains (measure.constant_depth_residual)
    depth_parallax_px: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


# The fewest inliers a pose is measured from when it is re-estimated from matches (COLMAP's two-view
# geometry's default min_num_inliers): a five-point pose from a dozen points can be anything (133 deg
# on one stored 7-Scenes pair, 11 inliers, its depth parallax 6e14 px), and one such pair ruled a
# whole table's means.
MIN_POSE_INLIERS = 15

# Why a pair was not measured (stats.json's ``skipped``), and what each reason means
SKIP_REASONS = {
    "no_pose": "a frame has no ground-truth pose (TUM: none within 20 ms of it; 7-Scenes: pose file missing or inf)",
    "no_depth": "the first frame has no depth map",
    "not_in_ground_truth": "a frame is not among the ground truth's frames",
    "no_valid_depth": "no pixel with valid depth (for a dataset: inside the stored image)",
    "unmatched": f"too few matches, no pose from them, or a pose on fewer than {MIN_POSE_INLIERS} inliers",
    "unreadable": "a frame could not be read",
}


@dataclass
class SkippedPair:
    """A pair a source yields but that cannot be measured, and why (a key of ``SKIP_REASONS``)."""

    sequence: str
    frame0: str
    frame1: str
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def pair_stats(
    seq: str,
    f0: str,
    f1: str,
    R,
    t,
    rot: np.ndarray,
    trans: np.ndarray,
    metric_t: bool,
    parallax: np.ndarray | None = None,
) -> PairStats | None:
    """A pair's mean flow magnitudes from its flow vectors (N, 2): rotational, translational and, when
    given, the depth parallax (the translational flow's residual at the best constant depth)."""
    if len(rot) == 0:
        return None
    return PairStats(
        seq,
        f0,
        f1,
        rotation_angle_deg(R),
        float(np.linalg.norm(t)) if metric_t else None,
        float(np.linalg.norm(rot, axis=1).mean()),
        float(np.linalg.norm(trans, axis=1).mean()),
        int(len(rot)),
        None if parallax is None else float(np.linalg.norm(parallax, axis=1).mean()),
    )
