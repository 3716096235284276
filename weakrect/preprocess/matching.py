"""Matching stage: OpenCV SIFT once per key frame, 2-NN ratio test, GMS.

Keypoints are pixel coordinates in the (distorted) source frame, OpenCV convention.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from ..config import check, setting
from ..errors import MatcherUnavailableError
from ..io import atomic


@dataclass(frozen=True)
class MatchingConfig:
    """Matching stage settings."""

    SECTION: ClassVar[str] = "matching"

    max_keypoints: int = setting(4096, "Strongest SIFT keypoints kept per frame (0 = all).")
    contrast_threshold: float = setting(0.04, "SIFT contrast threshold (OpenCV's default).")
    ratio: float = setting(0.8, "Lowe's 2-NN ratio test threshold on descriptor distances.")
    gms: bool = setting(True, "GMS match filtering.")
    gms_threshold: float = setting(6.0, "GMS threshold factor (OpenCV's default); higher keeps fewer matches.")
    gms_with_rotation: bool = setting(False, "GMS also tests rotated grids (for in-plane rotation).")
    gms_with_scale: bool = setting(False, "GMS also tests scaled grids (for zoom).")

    def validate(self) -> None:
        check(self, "max_keypoints", self.max_keypoints >= 0, "must be >= 0")
        check(self, "ratio", 0 < self.ratio <= 1, "must be in (0, 1]")
        check(self, "gms_threshold", self.gms_threshold > 0, "must be > 0")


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
    _prepared: dict = field(default_factory=dict, repr=False)  # per-frame operands of the score products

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
                cv2.KeyPoint(x, y, s, a, r)
                for (x, y), s, a, r in zip(
                    self.points.tolist(), self.sizes.tolist(), self.angles.tolist(), self.responses.tolist()
                )
            ]
        return self._keypoints


def save_features(path, features: Features) -> None:
    """Write features to an .npz atomically (descriptors as uint8 when they are whole bytes, as SIFT's are).

    Two workers may write the same frame's features at once (the same content): each writes its own
    temporary file."""
    d = features.descriptors
    exact = d.size == 0 or (d.min() >= 0 and d.max() <= 255 and np.array_equal(d, np.round(d)))
    with atomic.atomic_path(path, unique=True, durable=False) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            points=features.points,
            descriptors=d.astype(np.uint8) if exact else d,
            sizes=features.sizes,
            angles=features.angles,
            responses=features.responses,
            image_size=np.array(features.image_size),
        )


def load_features(path) -> Features:
    """Read features written by save_features (identical to the extracted ones)."""
    with np.load(path) as z:
        w, h = (int(v) for v in z["image_size"])
        return Features(
            points=z["points"],
            descriptors=z["descriptors"].astype(np.float32),
            sizes=z["sizes"],
            angles=z["angles"],
            responses=z["responses"],
            image_size=(w, h),
        )


_SIFT_CACHE: dict[tuple, cv2.SIFT] = {}


def extract_features(gray: np.ndarray, config: MatchingConfig) -> Features:
    """SIFT on a uint8 grayscale image (H, W)."""
    key = (config.max_keypoints, config.contrast_threshold)
    sift = _SIFT_CACHE.get(key)
    if sift is None:
        sift = _SIFT_CACHE[key] = cv2.SIFT_create(
            nfeatures=config.max_keypoints, contrastThreshold=config.contrast_threshold
        )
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


ENGINES = ("float32", "int8")


def ratio_test_matches(f0: Features, f1: Features, ratio: float, engine: str = "float32") -> np.ndarray:
    """Indices (M, 2) of matches passing the 2-NN ratio test, nearest neighbours by matrix products.

    Squared distances are ``|a|^2 - (2 a.b - |b|^2)``, so per row the two nearest are the two
    largest scores ``2 a.b - |b|^2``, found a block of rows at a time into one reused buffer that
    stays in cache. A match is kept when its nearest distance is below ``ratio`` times the second
    nearest (Lowe's test on distances). SIFT descriptors are whole numbers below 256, so every
    product and partial sum is an integer below 2^24: both engines, ``float32`` (a BLAS product)
    and ``int8`` (oneDNN's integer product through torch), give exactly the same matches. ``int8``
    where that engine cannot run is a MatcherUnavailableError, never a silent float32.
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown ratio-test engine {engine!r}; one of {', '.join(ENGINES)}")
    if len(f0) == 0 or len(f1) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    int8 = require_int8_engine() if engine == "int8" else None
    nearest, best, second = (int8.nearest_two if int8 else _nearest_two_float32)(f0, f1)
    keep = np.maximum(best, 0.0) < (ratio * ratio) * np.maximum(second, 0.0)
    return np.column_stack([np.flatnonzero(keep), nearest[keep]]).astype(np.int64)


def _top_two(scores: np.ndarray, nearest: np.ndarray, best: np.ndarray, second: np.ndarray) -> None:
    """Per row of a score block: index and value of the largest, and the second largest value."""
    rows = np.arange(len(scores))
    j = np.argmax(scores, axis=1)
    nearest[:] = j
    best[:] = scores[rows, j]
    scores[rows, j] = -np.inf
    second[:] = scores[rows, np.argmax(scores, axis=1)]


def _nearest_two_float32(f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest index and the two smallest squared distances per row, one float32 product of
    ``[2a, -1]`` with ``[b; |b|^2]`` per block."""
    if "f32_query" not in f0._prepared:
        q = np.empty((len(f0), f0.descriptors.shape[1] + 1), dtype=np.float32)
        np.multiply(f0.descriptors, 2.0, out=q[:, :-1])
        q[:, -1] = -1.0
        f0._prepared["f32_query"] = q
    if "f32_reference" not in f1._prepared:
        r = np.empty((f1.descriptors.shape[1] + 1, len(f1)), dtype=np.float32)
        r[:-1] = f1.descriptors.T
        r[-1] = f1.sq_norms
        f1._prepared["f32_reference"] = r
    q, r = f0._prepared["f32_query"], f1._prepared["f32_reference"]
    n = len(f0)
    buf = np.empty((min(_BLOCK_ROWS, n), len(f1)), dtype=np.float32)
    nearest, best, second = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n)
    for s in range(0, n, _BLOCK_ROWS):
        e = min(s + _BLOCK_ROWS, n)
        scores = buf[: e - s]
        np.matmul(q[s:e], r, out=scores)
        _top_two(scores, nearest[s:e], best[s:e], second[s:e])
    return nearest, f0.sq_norms - best, f0.sq_norms - second


class _OneDNNInt8:
    """The score product as oneDNN's u8 x s8 -> int32 matmul (AMX or VNNI), through torch.

    With ``w = b - 128`` (int8) the product gives ``2 a.w - |b|^2`` into a buffer prefilled with
    ``-|b|^2`` (the in-place "sum" post-op), which is the score less ``256 sum(a)``, a per-row
    constant that does not change the order. Integer arithmetic, exact; used only after
    ``self_test`` has compared it with int64 arithmetic on extreme values in this process.
    """

    PAD = 64  # reference columns are padded to a multiple of this, query rows to a block, so
    # oneDNN sees few distinct shapes (each new shape builds a kernel)

    def __init__(self, torch) -> None:
        self.torch = torch
        self.ops = torch.ops.onednn

    def _reference(self, f: Features):
        if "int8_reference" not in f._prepared:
            n = len(f)
            padded = -(-n // self.PAD) * self.PAD
            w = np.zeros((padded, f.descriptors.shape[1]), dtype=np.int8)
            w[:n] = f.descriptors - 128.0
            bias = np.full(padded, -np.inf, dtype=np.float32)
            bias[:n] = -f.sq_norms
            packed = self.ops.qlinear_prepack(self.torch.from_numpy(w), [_BLOCK_ROWS, w.shape[1]])
            ones = self.torch.ones(padded)
            zeros = self.torch.zeros(padded, dtype=self.torch.int64)
            f._prepared["int8_reference"] = (packed, bias, ones, zeros)
        return f._prepared["int8_reference"]

    def _query(self, f: Features):
        if "int8_query" not in f._prepared:
            n = len(f)
            q = np.zeros((-(-n // _BLOCK_ROWS) * _BLOCK_ROWS, f.descriptors.shape[1]), dtype=np.uint8)
            q[:n] = f.descriptors
            offset = 256.0 * f.descriptors.sum(axis=1, dtype=np.float64)
            f._prepared["int8_query"] = (self.torch.from_numpy(q), offset)
        return f._prepared["int8_query"]

    def scores(self, q, reference, s: int, out) -> np.ndarray:
        packed, bias, ones, zeros = reference
        out_np = out.numpy()
        out_np[:] = bias
        self.ops.qlinear_pointwise.binary(
            q[s : s + _BLOCK_ROWS],
            2.0,
            0,
            packed,
            ones,
            zeros,
            out,
            None,
            1.0,
            0,
            self.torch.float32,
            1.0,
            0,
            "sum",
            1.0,
            "none",
            [],
            "",
        )
        return out_np

    def nearest_two(self, f0: Features, f1: Features):
        q, offset = self._query(f0)
        reference = self._reference(f1)
        n = len(f0)
        out = self.torch.empty((_BLOCK_ROWS, len(reference[1])), dtype=self.torch.float32)
        nearest, best, second = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n)
        for s in range(0, n, _BLOCK_ROWS):
            e = min(s + _BLOCK_ROWS, n)
            scores = self.scores(q, reference, s, out)[: e - s]
            _top_two(scores, nearest[s:e], best[s:e], second[s:e])
        best += offset[:n]
        second += offset[:n]
        return nearest, f0.sq_norms - best, f0.sq_norms - second

    def self_test(self) -> bool:
        """Exact against int64 on full-range descriptors (catches int16 saturation of non-VNNI kernels)."""
        rng = np.random.default_rng(0)
        a = rng.integers(0, 256, (_BLOCK_ROWS, 128)).astype(np.float32)
        b = rng.integers(0, 256, (100, 128)).astype(np.float32)
        a[0], b[0], b[1] = 255, 255, 0
        f0 = Features(np.zeros((len(a), 2), np.float32), a, *(np.zeros(len(a), np.float32),) * 3, (1, 1))
        f1 = Features(np.zeros((len(b), 2), np.float32), b, *(np.zeros(len(b), np.float32),) * 3, (1, 1))
        q, _ = self._query(f0)
        got = self.scores(q, self._reference(f1), 0, self.torch.empty((_BLOCK_ROWS, 128)))[:, : len(b)]
        ai, bi = a.astype(np.int64), b.astype(np.int64)
        expected = 2 * ai @ (bi - 128).T - (bi**2).sum(1)[None, :]
        return bool(np.array_equal(got.astype(np.int64), expected)) and np.array_equal(got, expected.astype(np.float32))


_ENGINE: list = []  # [engine or None, why None], decided once per process


def int8_engine() -> _OneDNNInt8 | None:
    """oneDNN's exact int8 product when torch offers it and it passes its self-test, else None (see
    :func:`require_int8_engine` for a caller that asked for it)."""
    if not _ENGINE:
        engine, why = None, None
        try:
            import torch

            candidate = _OneDNNInt8(torch)
            if candidate.self_test():
                engine = candidate
            else:
                why = "torch's oneDNN int8 product failed its exactness self-test on this CPU"
        except Exception as exc:  # no torch, no oneDNN int8 kernels, or an API that moved
            why = f"torch's oneDNN int8 product is not available ({type(exc).__name__}: {exc})"
        _ENGINE[:] = [engine, why]
    return _ENGINE[0]


def require_int8_engine() -> _OneDNNInt8:
    """:func:`int8_engine`, or MatcherUnavailableError saying why it cannot run in this process."""
    engine = int8_engine()
    if engine is None:
        why = _ENGINE[1] if len(_ENGINE) > 1 and _ENGINE[1] else "the int8 engine is not available"
        raise MatcherUnavailableError(
            f"--matcher int8: {why} (on {platform.node()}); use --matcher float32 (identical output) or auto"
        )
    return engine


def gms_filter(f0: Features, f1: Features, matches: np.ndarray, config: MatchingConfig) -> np.ndarray:
    """Keep the matches (M, 2) that GMS supports. Image sizes go to OpenCV as (width, height)."""
    if len(matches) == 0:
        return matches
    dmatches = [cv2.DMatch(i, j, 0.0) for i, j in matches.tolist()]
    kept = cv2.xfeatures2d.matchGMS(
        f0.image_size,
        f1.image_size,
        f0.keypoints,
        f1.keypoints,
        dmatches,
        withRotation=config.gms_with_rotation,
        withScale=config.gms_with_scale,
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
