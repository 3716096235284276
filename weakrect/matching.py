"""Matching stage: OpenCV SIFT once per key frame, 2-NN ratio test, GMS.

Keypoints are pixel coordinates in the (distorted) source frame, OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .config import require


@dataclass(frozen=True)
class MatchingConfig:
    """Matching stage settings."""

    max_keypoints: int = 4096  # strongest SIFT keypoints kept per frame (0 = all)
    contrast_threshold: float = 0.04  # OpenCV's SIFT default
    ratio: float = 0.8  # Lowe's 2-NN ratio test on descriptor distances
    gms: bool = True
    gms_threshold: float = 6.0  # GMS thresholdFactor (OpenCV's default); higher keeps fewer matches
    gms_with_rotation: bool = False
    gms_with_scale: bool = False

    def validate(self) -> None:
        require(self.max_keypoints >= 0, "max_keypoints must be >= 0")
        require(0 < self.ratio <= 1, "ratio must be in (0, 1]")
        require(self.gms_threshold > 0, "gms_threshold must be > 0")


@dataclass
class Features:
    """SIFT features of one frame: points (N, 2) float32 px, descriptors (N, 128) float32."""

    points: np.ndarray
    descriptors: np.ndarray
    sizes: np.ndarray
    angles: np.ndarray
    responses: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    _sq_norms: np.ndarray | None = field(default=None, repr=False)
    _keypoints: list | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def sq_norms(self) -> np.ndarray:
        if self._sq_norms is None:
            self._sq_norms = np.einsum("ij,ij->i", self.descriptors, self.descriptors)
        return self._sq_norms

    @property
    def keypoints(self) -> list:
        """cv2.KeyPoint objects, built once (GMS needs them)."""
        if self._keypoints is None:
            self._keypoints = [
                cv2.KeyPoint(float(x), float(y), float(s), float(a), float(r))
                for (x, y), s, a, r in zip(self.points, self.sizes, self.angles, self.responses)
            ]
        return self._keypoints


_SIFT_CACHE: dict[tuple, "cv2.SIFT"] = {}


def extract_features(gray: np.ndarray, config: MatchingConfig) -> Features:
    """SIFT on a uint8 grayscale image (H, W)."""
    key = (config.max_keypoints, config.contrast_threshold)
    sift = _SIFT_CACHE.get(key)
    if sift is None:
        sift = _SIFT_CACHE[key] = cv2.SIFT_create(nfeatures=config.max_keypoints, contrastThreshold=config.contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(gray, None)
    h, w = gray.shape[:2]
    if descriptors is None or not keypoints:
        empty = np.zeros((0,), np.float32)
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), empty, empty, empty, (w, h))
    return Features(
        points=np.array([k.pt for k in keypoints], dtype=np.float32),
        descriptors=np.ascontiguousarray(descriptors, dtype=np.float32),
        sizes=np.array([k.size for k in keypoints], dtype=np.float32),
        angles=np.array([k.angle for k in keypoints], dtype=np.float32),
        responses=np.array([k.response for k in keypoints], dtype=np.float32),
        image_size=(w, h),
    )


def ratio_test_matches(f0: Features, f1: Features, ratio: float) -> np.ndarray:
    """Indices (M, 2) of matches passing the 2-NN ratio test, nearest neighbours by one matrix product.

    Squared distances ``|a|^2 + |b|^2 - 2 a.b`` for all pairs at once; a match is kept when its
    nearest distance is below ``ratio`` times the second nearest (Lowe's test on distances).
    """
    if len(f0) == 0 or len(f1) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    d2 = f0.sq_norms[:, None] + f1.sq_norms[None, :] - 2.0 * (f0.descriptors @ f1.descriptors.T)
    np.maximum(d2, 0.0, out=d2)
    two = np.argpartition(d2, 1, axis=1)[:, :2]
    rows = np.arange(len(f0))
    da, db = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
    nearest = np.where(da <= db, two[:, 0], two[:, 1])
    best, second = np.minimum(da, db), np.maximum(da, db)
    keep = best < (ratio * ratio) * second
    return np.column_stack([rows[keep], nearest[keep]]).astype(np.int64)


def gms_filter(f0: Features, f1: Features, matches: np.ndarray, config: MatchingConfig) -> np.ndarray:
    """Keep the matches (M, 2) that GMS supports. Image sizes go to OpenCV as (width, height)."""
    if len(matches) == 0:
        return matches
    dmatches = [cv2.DMatch(int(i), int(j), 0.0) for i, j in matches]
    kept = cv2.xfeatures2d.matchGMS(
        f0.image_size, f1.image_size, f0.keypoints, f1.keypoints, dmatches,
        withRotation=config.gms_with_rotation, withScale=config.gms_with_scale,
        thresholdFactor=config.gms_threshold,
    )
    if not kept:
        return np.zeros((0, 2), dtype=np.int64)
    return np.array([(m.queryIdx, m.trainIdx) for m in kept], dtype=np.int64)


def match_pair(f0: Features, f1: Features, config: MatchingConfig) -> np.ndarray:
    """Ratio-test matches, then GMS when enabled: indices (M, 2) into f0 and f1."""
    matches = ratio_test_matches(f0, f1, config.ratio)
    if config.gms:
        matches = gms_filter(f0, f1, matches, config)
    return matches
