"""Matching stage: OpenCV SIFT once per key frame, 2-NN ratio test, GMS.

Keypoints are pixel coordinates in the (distorted) source frame, OpenCV convention.
"""

from __future__ import annotations

import ctypes
import importlib.util
import platform
from dataclasses import dataclass, field
from pathlib import Path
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
        check(self, "contrast_threshold", self.contrast_threshold > 0, "must be > 0")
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


def whole_bytes(descriptors: np.ndarray) -> bool:
    """Whether descriptors are whole numbers in [0, 255] (OpenCV SIFT's; empty counts): what lets the
    cache store them as uint8 and the accelerated engines compute exactly."""
    d = descriptors
    return d.size == 0 or bool(d.min() >= 0 and d.max() <= 255 and np.array_equal(d, np.rint(d)))


def save_features(path, features: Features) -> None:
    """Write features to an .npz atomically (descriptors as uint8 when they are whole bytes, as SIFT's are).

    Two workers may write the same frame's features at once (the same content): each writes its own
    temporary file."""
    d = features.descriptors
    exact = whole_bytes(d)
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


ENGINES = ("float32", "bf16", "int8")


def ratio_test_matches(f0: Features, f1: Features, ratio: float, engine: str = "float32") -> np.ndarray:
    """Indices (M, 2) of matches passing the 2-NN ratio test, nearest neighbours by matrix products.

    Squared distances are ``|a|^2 - (2 a.b - |b|^2)``, so per row the two nearest are the two
    largest scores ``2 a.b - |b|^2``, found a block of rows at a time into one reused buffer that
    stays in cache. A match is kept when its nearest distance is below ``ratio`` times the second
    nearest (Lowe's test on distances). SIFT descriptors are whole numbers below 256, so every
    product and partial sum is an integer below 2^24: every engine, ``float32`` (a BLAS product),
    ``bf16`` (MKL's bf16 product, see :class:`_MKLBF16`) and ``int8`` (oneDNN's integer product
    through torch), gives exactly the same matches. An accelerated engine that cannot run here is a
    MatcherUnavailableError, never a silent float32.
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown ratio-test engine {engine!r}; one of {', '.join(ENGINES)}")
    if len(f0) == 0 or len(f1) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    nearest_two = _nearest_two_float32 if engine == "float32" else require_engine(engine).nearest_two
    nearest, best, second = nearest_two(f0, f1)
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


def _blocked_top_two(n: int, block: int, scores) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest index, best and second-best score per row of an n-row score matrix that
    ``scores(s, e)`` computes ``block`` rows at a time (returning rows s:e, a view of the caller's
    reused buffer)."""
    nearest, best, second = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n)
    for s in range(0, n, block):
        e = min(s + block, n)
        _top_two(scores(s, e), nearest[s:e], best[s:e], second[s:e])
    return nearest, best, second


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
    buf = np.empty((min(_BLOCK_ROWS, len(f0)), len(f1)), dtype=np.float32)
    nearest, best, second = _blocked_top_two(len(f0), _BLOCK_ROWS, lambda s, e: np.matmul(q[s:e], r, out=buf[: e - s]))
    return nearest, f0.sq_norms - best, f0.sq_norms - second


def _full_range_features(rows: int, seed: int) -> Features:
    """Random whole-byte descriptors with the extremes (all 255, all 0) for the engines' self-tests."""
    a = np.random.default_rng(seed).integers(0, 256, (rows, 128)).astype(np.float32)
    a[0], a[1] = 255, 0
    zeros = np.zeros(rows, np.float32)
    return Features(np.zeros((rows, 2), np.float32), a, zeros, zeros, zeros, (1, 1))


def _exact_scores(f0: Features, f1: Features) -> np.ndarray:
    """``2 a.b - |b|^2`` in int64 arithmetic (what every engine must reproduce)."""
    a, b = f0.descriptors.astype(np.int64), f1.descriptors.astype(np.int64)
    return 2 * a @ b.T - (b**2).sum(1)[None, :]


class _MKLBF16:
    """The score product as MKL's bf16 x bf16 -> float32 GEMM (``cblas_gemm_bf16bf16f32``: AMX or
    AVX-512 BF16 where the CPU has them), from the MKL that torch's CPU library carries, loaded with
    ctypes: torch itself is never imported (0.2-0.3 s of CPU against its 1.3-1.5 s).

    bf16 holds every whole number below 512 exactly, so the query ``2a`` and the reference ``b`` go
    in unrounded; ``|b|^2 < 2^23`` does not fit one bf16, so it goes in as its three bytes (reference
    rows 128-130) against query columns ``-2^16, -2^8, -1``. Every product and partial sum is a whole
    number below 2^24, exact in the float32 accumulator: the scores are those of the float32 engine,
    bit for bit (checked by ``self_test`` in every process before use). A frame whose descriptors are
    not whole bytes (not OpenCV SIFT's) takes the float32 product.
    """

    BLOCK = 64  # rows a product: the float32 score block stays in L2 for the top-two passes
    K = 144  # 128 descriptor bytes, |b|^2 as three bytes, zeros to a multiple of 16
    _ROW_MAJOR, _NO_TRANS = 101, 111  # CBLAS_LAYOUT, CBLAS_TRANSPOSE

    def __init__(self, gemm) -> None:
        self.gemm = gemm

    @classmethod
    def load(cls) -> _MKLBF16:
        """Bind the GEMM of torch's libtorch_cpu (OSError or AttributeError where there is none)."""
        spec = importlib.util.find_spec("torch")  # locates the package without importing it
        if spec is None or not spec.origin:
            raise OSError("torch is not installed")
        library = ctypes.CDLL(str(Path(spec.origin).parent / "lib" / "libtorch_cpu.so"))
        gemm = library.cblas_gemm_bf16bf16f32  # AttributeError: a torch built without MKL
        gemm.restype = None
        gemm.argtypes = [ctypes.c_int] * 6 + [
            ctypes.c_float,
            ctypes.c_void_p,
            ctypes.c_int,
            ctypes.c_void_p,
            ctypes.c_int,
            ctypes.c_float,
            ctypes.c_void_p,
            ctypes.c_int,
        ]
        return cls(gemm)

    @staticmethod
    def _whole_bytes(f: Features) -> bool:
        """Whether the descriptors are 128 whole numbers in [0, 255] (OpenCV SIFT's), which exactness needs."""
        if "whole_bytes" not in f._prepared:
            d = f.descriptors
            f._prepared["whole_bytes"] = d.ndim == 2 and d.shape[1] == 128 and whole_bytes(d)
        return f._prepared["whole_bytes"]

    @staticmethod
    def _bf16(x: np.ndarray) -> np.ndarray:
        """float32 -> bf16 bits (uint16) by truncation; exact for the values used here (whole numbers
        below 512, and -2^16, -2^8, -1), each of which has at most 8 significant bits."""
        return (np.ascontiguousarray(x, dtype=np.float32).view(np.uint32) >> 16).astype(np.uint16)

    def _query(self, f: Features) -> np.ndarray | None:
        if "bf16_query" not in f._prepared:
            q = None
            if self._whole_bytes(f):
                q = np.zeros((len(f), self.K), dtype=np.float32)
                np.multiply(f.descriptors, 2.0, out=q[:, :128])
                q[:, 128:131] = (-65536.0, -256.0, -1.0)
                q = self._bf16(q)
            f._prepared["bf16_query"] = q
        return f._prepared["bf16_query"]

    def _reference(self, f: Features) -> np.ndarray | None:
        if "bf16_reference" not in f._prepared:
            r = None
            if self._whole_bytes(f):
                r = np.zeros((self.K, len(f)), dtype=np.float32)
                r[:128] = f.descriptors.T
                norms = f.sq_norms.astype(np.int64)  # whole numbers below 128 * 255^2 < 2^23
                r[128], r[129], r[130] = norms >> 16, (norms >> 8) & 255, norms & 255
                r = self._bf16(r)
            f._prepared["bf16_reference"] = r
        return f._prepared["bf16_reference"]

    def _scores(self, q: np.ndarray, r: np.ndarray, s: int, e: int, out: np.ndarray) -> np.ndarray:
        """Scores of query rows s:e against every reference column, into out[: e - s]."""
        m = r.shape[1]
        self.gemm(
            self._ROW_MAJOR,
            self._NO_TRANS,
            self._NO_TRANS,
            e - s,
            m,
            self.K,
            1.0,
            q.ctypes.data + s * q.strides[0],
            self.K,
            r.ctypes.data,
            m,
            0.0,
            out.ctypes.data,
            m,
        )
        return out[: e - s]

    def nearest_two(self, f0: Features, f1: Features):
        q, r = self._query(f0), self._reference(f1)
        if q is None or r is None:
            return _nearest_two_float32(f0, f1)
        buf = np.empty((min(self.BLOCK, len(f0)), len(f1)), dtype=np.float32)
        nearest, best, second = _blocked_top_two(len(f0), self.BLOCK, lambda s, e: self._scores(q, r, s, e, buf))
        return nearest, f0.sq_norms - best, f0.sq_norms - second

    def self_test(self) -> bool:
        """Bit-exact against int64 arithmetic on full-range descriptors, over ragged blocks."""
        f0, f1 = _full_range_features(2 * self.BLOCK + 7, 0), _full_range_features(100, 1)
        q, r = self._query(f0), self._reference(f1)
        out = np.empty((len(f0), len(f1)), dtype=np.float32)
        for s in range(0, len(f0), self.BLOCK):
            self._scores(q, r, s, min(s + self.BLOCK, len(f0)), out[s:])  # rows s:e, in place
        return bool(np.array_equal(out.astype(np.int64), _exact_scores(f0, f1)))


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

    @classmethod
    def load(cls) -> _OneDNNInt8:
        import torch

        return cls(torch)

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
        nearest, best, second = _blocked_top_two(
            n, _BLOCK_ROWS, lambda s, e: self.scores(q, reference, s, out)[: e - s]
        )
        best += offset[:n]
        second += offset[:n]
        return nearest, f0.sq_norms - best, f0.sq_norms - second

    def self_test(self) -> bool:
        """Exact against int64 on full-range descriptors (catches int16 saturation of non-VNNI kernels)."""
        f0, f1 = _full_range_features(_BLOCK_ROWS, 0), _full_range_features(100, 1)
        q, _ = self._query(f0)
        got = self.scores(q, self._reference(f1), 0, self.torch.empty((_BLOCK_ROWS, 128)))[:, : len(f1)]
        # the product leaves out the per-row constant 256 sum(a) (see the class)
        expected = _exact_scores(f0, f1) - 256 * f0.descriptors.astype(np.int64).sum(1)[:, None]
        return bool(np.array_equal(got.astype(np.int64), expected)) and np.array_equal(got, expected.astype(np.float32))


_LOADERS = {
    "bf16": (_MKLBF16, "MKL's bf16 product from torch's library"),
    "int8": (_OneDNNInt8, "torch's oneDNN int8 product"),
}
_ENGINES: dict[str, tuple] = {}  # name: (engine or None, why None), decided once per process


def engine(name: str) -> _MKLBF16 | _OneDNNInt8 | None:
    """The accelerated ratio-test engine ``name`` (``bf16`` or ``int8``) when it loads here and passes
    its exactness self-test, else None (see :func:`require_engine` for a caller that asked for it)."""
    if name not in _ENGINES:
        cls, what = _LOADERS[name]
        found, why = None, None
        try:
            candidate = cls.load()
            if candidate.self_test():
                found = candidate
            else:
                why = f"{what} failed its exactness self-test on this CPU"
        except Exception as exc:  # no torch, a build without the kernels, or an API that moved
            why = f"{what} is not available ({type(exc).__name__}: {exc})"
        _ENGINES[name] = (found, why)
    return _ENGINES[name][0]


def require_engine(name: str) -> _MKLBF16 | _OneDNNInt8:
    """:func:`engine`, or MatcherUnavailableError saying why it cannot run in this process."""
    found = engine(name)
    if found is None:
        raise MatcherUnavailableError(
            f"--matcher {name}: {_ENGINES[name][1]} (on {platform.node()}); "
            "use --matcher float32 (identical output) or auto"
        )
    return found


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
