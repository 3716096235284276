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
    _query: np.ndarray | None = field(default=None, repr=False)
    _reference: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def sq_norms(self) -> np.ndarray:
        if self._sq_norms is None:
            self._sq_norms = np.einsum("ij,ij->i", self.descriptors, self.descriptors)
        return self._sq_norms

    @property
    def query_matrix(self) -> np.ndarray:
        """``[2 d, -1]`` (N, 129) float32: this frame's rows of the ratio test's score product."""
        if self._query is None:
            self._query = np.empty((len(self), self.descriptors.shape[1] + 1), dtype=np.float32)
            np.multiply(self.descriptors, 2.0, out=self._query[:, :-1])
            self._query[:, -1] = -1.0
        return self._query

    @property
    def reference_matrix(self) -> np.ndarray:
        """``[d^T; |d|^2]`` (129, N) float32: this frame's columns of the score product."""
        if self._reference is None:
            self._reference = np.empty((self.descriptors.shape[1] + 1, len(self)), dtype=np.float32)
            self._reference[:-1] = self.descriptors.T
            self._reference[-1] = self.sq_norms
        return self._reference

    @property
    def keypoints(self) -> list:
        """cv2.KeyPoint objects, built once (GMS needs them)."""
        if self._keypoints is None:
            self._keypoints = [
                cv2.KeyPoint(x, y, s, a, r)
                for (x, y), s, a, r in zip(self.points.tolist(), self.sizes.tolist(), self.angles.tolist(), self.responses.tolist())
            ]
        return self._keypoints


def save_features(path, features: Features) -> None:
    """Write features to an .npz atomically (descriptors as uint8 when they are whole bytes, as SIFT's are)."""
    import os
    from pathlib import Path

    path = Path(path)
    d = features.descriptors
    exact = d.size == 0 or (d.min() >= 0 and d.max() <= 255 and np.array_equal(d, np.round(d)))
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, points=features.points, descriptors=d.astype(np.uint8) if exact else d, sizes=features.sizes,
                 angles=features.angles, responses=features.responses, image_size=np.array(features.image_size))
    os.replace(tmp, path)


def load_features(path) -> Features:
    """Read features written by save_features (identical to the extracted ones)."""
    with np.load(path) as z:
        w, h = (int(v) for v in z["image_size"])
        return Features(points=z["points"], descriptors=z["descriptors"].astype(np.float32), sizes=z["sizes"],
                        angles=z["angles"], responses=z["responses"], image_size=(w, h))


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


_BLOCK_ROWS = 256  # rows of the score matrix computed at a time: a block stays in cache


def ratio_test_matches(f0: Features, f1: Features, ratio: float) -> np.ndarray:
    """Indices (M, 2) of matches passing the 2-NN ratio test, nearest neighbours by matrix products.

    Squared distances are ``|a|^2 - (2 a.b - |b|^2)``, so per row the two nearest are the two
    largest scores ``2 a.b - |b|^2``; one product of ``[2a, -1]`` with ``[b; |b|^2]`` gives them,
    a block of rows at a time into one reused buffer that stays in cache. A match is kept when
    its nearest distance is below ``ratio`` times the second nearest (Lowe's test on distances).
    SIFT descriptors are whole numbers below 256, so every product and partial sum is an integer
    below 2^24, exact in float32: the result does not depend on the BLAS or the block size.
    """
    n = len(f0)
    if n == 0 or len(f1) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rows_aug, cols_aug = f0.query_matrix, f1.reference_matrix
    buf = np.empty((min(_BLOCK_ROWS, n), len(f1)), dtype=np.float32)
    nearest = np.empty(n, dtype=np.int64)
    best = np.empty(n, dtype=np.float64)
    second = np.empty(n, dtype=np.float64)
    for s in range(0, n, _BLOCK_ROWS):
        e = min(s + _BLOCK_ROWS, n)
        scores = buf[: e - s]
        np.matmul(rows_aug[s:e], cols_aug, out=scores)
        rows = np.arange(e - s)
        j = np.argmax(scores, axis=1)
        nearest[s:e] = j
        best[s:e] = scores[rows, j]
        scores[rows, j] = -np.inf
        second[s:e] = scores[rows, np.argmax(scores, axis=1)]
    best = f0.sq_norms - best  # squared distances
    second = f0.sq_norms - second
    keep = np.maximum(best, 0.0) < (ratio * ratio) * np.maximum(second, 0.0)
    return np.column_stack([np.flatnonzero(keep), nearest[keep]]).astype(np.int64)


def gms_filter(f0: Features, f1: Features, matches: np.ndarray, config: MatchingConfig) -> np.ndarray:
    """Keep the matches (M, 2) that GMS supports. Image sizes go to OpenCV as (width, height)."""
    if len(matches) == 0:
        return matches
    dmatches = [cv2.DMatch(i, j, 0.0) for i, j in matches.tolist()]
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
