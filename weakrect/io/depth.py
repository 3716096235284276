"""Depth maps: one reader for every layout weakrect reads (7-Scenes, TUM, KITTI, NYU, ``.npy``, and
SC-SfMLearner's NYUv2 test, one ``depth.npy`` stacking every frame's)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class StackedDepth:
    """Frame ``index`` of a ``.npy`` that stacks the depth maps of a frame folder, (N, H, W) in metres
    (SC-SfMLearner's ``nyu_test/depth.npy``, in the sorted order of ``nyu_test/color/``)."""

    path: Path
    index: int


def stacked_depth_count(path: Path) -> int:
    """How many depth maps a stacked ``.npy`` holds (its header only); InputError unless it is (N, H, W)."""
    try:
        shape = np.load(path, mmap_mode="r").shape
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read depth maps {path}: {exc}") from exc
    if len(shape) != 3:
        raise InputError(f"{path} is not a stack of depth maps: shape {shape}, expected (frames, height, width)")
    return shape[0]


def read_depth(path: str | Path | StackedDepth, scale: float) -> np.ndarray:
    """A depth map as metres, float64 (H, W); invalid pixels are NaN.

    A PNG holds integer units, ``scale`` of them per metre (1000 for 7-Scenes, 5000 for TUM and NYU,
    256 for KITTI); 0 and 65535 (7-Scenes' "no reading") are invalid. A ``.npy`` holds metres, as does
    a :class:`StackedDepth` (one frame of an (N, H, W) ``.npy``); there 0, negative and non-finite
    depths are invalid.
    """
    if isinstance(path, StackedDepth):
        try:
            depth = np.array(np.load(path.path, mmap_mode="r")[path.index], dtype=np.float64)
        except (OSError, ValueError, IndexError) as exc:
            raise InputError(f"cannot read depth map {path.index} of {path.path}: {exc}") from exc
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path).astype(np.float64)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read depth map {path}: {exc}") from exc
        if depth.ndim != 2:
            raise InputError(f"depth map {path} is not one channel (shape {depth.shape})")
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"cannot read depth map {path}")
    if raw.ndim == 3:
        if not all(np.array_equal(raw[..., 0], raw[..., c]) for c in range(1, raw.shape[2])):
            raise InputError(
                f"depth map {path} has {raw.shape[2]} different channels: a depth PNG holds one (16-bit), "
                f"this looks like a colour image or a colour-mapped visualisation"
            )
        raw = raw[..., 0]
    if raw.dtype != np.uint16:
        raise InputError(
            f"depth map {path} is {raw.dtype.name}: depth PNGs hold 16-bit units ({scale:g} per metre here); "
            f"an 8-bit one is a visualisation, not depth"
        )
    depth = raw.astype(np.float64) / float(scale)
    depth[(raw == 0) | (raw == 65535)] = np.nan
    return depth
