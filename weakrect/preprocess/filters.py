"""Validity filter: why a candidate pair is not kept. Each rejection is counted under its reason."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from ..config import check, setting

# Reasons, in the order the pipeline tests them.
CORRUPT_FRAME = "corrupt_frame"
TOO_FEW_MATCHES = "too_few_matches"
ESTIMATION_FAILED = "estimation_failed"
TOO_FEW_INLIERS = "too_few_inliers"
LOW_INLIER_RATIO = "low_inlier_ratio"
DEGENERATE = "degenerate"
LOW_PARALLAX = "low_parallax"
CROP_TOO_SMALL = "crop_too_small"
ASPECT_DISTORTED = "aspect_distorted"
# --rotations graph: the pair's own matches contradict the rotation the sequence graph gives it
GRAPH_INCONSISTENT = "graph_inconsistent"
REASONS = (
    CORRUPT_FRAME,
    TOO_FEW_MATCHES,
    ESTIMATION_FAILED,
    TOO_FEW_INLIERS,
    LOW_INLIER_RATIO,
    DEGENERATE,
    GRAPH_INCONSISTENT,
    LOW_PARALLAX,
    CROP_TOO_SMALL,
    ASPECT_DISTORTED,
)


@dataclass(frozen=True)
class FilterConfig:
    """Thresholds of the validity filter (the README says why each default is what it is)."""

    SECTION: ClassVar[str] = "filter"

    min_matches: int = setting(100, "Reject pairs with fewer GMS matches.")
    min_inliers: int = setting(60, "Reject pairs with fewer essential-matrix inliers.")
    min_inlier_ratio: float = setting(0.5, "Reject pairs with inliers / matches below this.")
    min_parallax_px: float = setting(2.0, "Reject pairs whose median flow without rotation is below this, px.")
    min_inlier_coverage: float = setting(
        0.15,
        "Reject pairs whose inliers' convex hull covers less of the frame than this share: matches in a "
        "small patch of the view let the rotation trade off against the translation (counted as ambiguous).",
    )
    max_ambiguity_deg: float = setting(
        1.0, "Reject pairs whose rotation an equally supported planar rival contradicts by more than this, deg."
    )
    rival_cost_ratio: float = setting(2.0, "A planar rival pose within this factor of the pose's MSAC cost counts.")
    min_graph_support: float = setting(
        0.8,
        "--rotations graph: reject pairs whose matches support the graph rotation with fewer than this "
        "fraction of the inliers of their own pose.",
    )
    min_crop_fraction: float = setting(0.5, "Reject pairs whose overlap crop keeps less of the frame area.")
    max_aspect_distortion: float = setting(
        0.25,
        "Reject pairs whose crop must be stretched more than this to fit the stored size "
        "(max(sx, sy) / min(sx, sy) - 1).",
    )

    def validate(self) -> None:
        check(self, "min_matches", self.min_matches >= 5, "must be >= 5")
        check(self, "min_inliers", self.min_inliers >= 5, "must be >= 5")
        check(self, "min_inlier_ratio", 0 <= self.min_inlier_ratio <= 1, "must be in [0, 1]")
        check(self, "max_ambiguity_deg", self.max_ambiguity_deg >= 0, "must be >= 0")
        check(self, "min_inlier_coverage", 0 <= self.min_inlier_coverage < 1, "must be in [0, 1)")
        check(self, "rival_cost_ratio", self.rival_cost_ratio >= 1, "must be >= 1")
        check(self, "min_graph_support", 0 <= self.min_graph_support <= 1, "must be in [0, 1]")
        check(self, "min_parallax_px", self.min_parallax_px >= 0, "must be >= 0")
        check(self, "min_crop_fraction", 0 < self.min_crop_fraction <= 1, "must be in (0, 1]")
        check(self, "max_aspect_distortion", self.max_aspect_distortion >= 0, "must be >= 0")


def pose_rejection(
    num_matches: int,
    num_inliers: int,
    ambiguity_deg: float,
    parallax_px: float,
    config: FilterConfig,
    coverage: float | None = None,
) -> str | None:
    """The reason a pair's pose is not good enough, or None. ``coverage``: the share of the frame the
    inliers' convex hull covers (None: not checked, as for a rotation the sequence graph gives)."""
    if num_inliers < config.min_inliers:
        return TOO_FEW_INLIERS
    if num_inliers < config.min_inlier_ratio * num_matches:
        return LOW_INLIER_RATIO
    if ambiguity_deg > config.max_ambiguity_deg:
        return DEGENERATE
    if coverage is not None and coverage < config.min_inlier_coverage:
        return DEGENERATE
    if parallax_px < config.min_parallax_px:
        return LOW_PARALLAX
    return None


def crop_rejection(crop_fraction: float, aspect_distortion: float, config: FilterConfig) -> str | None:
    """The reason a pair's overlap crop is not good enough, or None."""
    if crop_fraction < config.min_crop_fraction:
        return CROP_TOO_SMALL
    if aspect_distortion > config.max_aspect_distortion:
        return ASPECT_DISTORTED
    return None
