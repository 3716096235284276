"""Validity filter: why a candidate pair is not kept. Each rejection is counted under its reason."""

from __future__ import annotations

from dataclasses import dataclass

from .config import require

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
REASONS = (CORRUPT_FRAME, TOO_FEW_MATCHES, ESTIMATION_FAILED, TOO_FEW_INLIERS, LOW_INLIER_RATIO,
           DEGENERATE, LOW_PARALLAX, CROP_TOO_SMALL, ASPECT_DISTORTED)


@dataclass(frozen=True)
class FilterConfig:
    """Thresholds of the validity filter (see the README for why each default is what it is)."""

    min_matches: int = 100  # GMS-verified matches
    min_inliers: int = 60  # essential-matrix inliers
    min_inlier_ratio: float = 0.5  # inliers / GMS matches
    min_parallax_px: float = 2.0  # median translational flow of the inliers once rotation is removed
    max_ambiguity_deg: float = 1.0  # rotation gap to an equally supported planar rival pose
    rival_cost_ratio: float = 2.0  # a homography pose within this factor of the pose's MSAC cost is a rival
    min_crop_fraction: float = 0.5  # overlap crop area / source frame area
    max_aspect_distortion: float = 0.25  # max(sx, sy) / min(sx, sy) - 1 of the crop's resize

    def validate(self) -> None:
        require(self.min_matches >= 5, "min_matches must be >= 5")
        require(self.min_inliers >= 5, "min_inliers must be >= 5")
        require(0 <= self.min_inlier_ratio <= 1, "min_inlier_ratio must be in [0, 1]")
        require(self.max_ambiguity_deg >= 0, "max_ambiguity_deg must be >= 0")
        require(self.rival_cost_ratio >= 1, "rival_cost_ratio must be >= 1")
        require(self.min_parallax_px >= 0, "min_parallax_px must be >= 0")
        require(0 < self.min_crop_fraction <= 1, "min_crop_fraction must be in (0, 1]")
        require(self.max_aspect_distortion >= 0, "max_aspect_distortion must be >= 0")


def pose_rejection(num_matches: int, num_inliers: int, ambiguity_deg: float, parallax_px: float, config: FilterConfig) -> str | None:
    """The reason a pair's pose is not good enough, or None."""
    if num_inliers < config.min_inliers:
        return TOO_FEW_INLIERS
    if num_inliers < config.min_inlier_ratio * num_matches:
        return LOW_INLIER_RATIO
    if ambiguity_deg > config.max_ambiguity_deg:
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
