"""Rectification stage: half-rotation warps, overlap crop and resize in a single resampling.

Each frame i is rotated by its rectifying rotation R_i (X' = R_i X, see weakrect.geometry.rectifying_rotations)
and re-projected with the source focal lengths onto a padded canvas, ``K_canvas @ R_i @ inv(K)``.
The largest axis-aligned rectangle valid in both warped frames is cut from the canvas and scaled to
the output size; crop and scale form the affine ``A``, so the stored intrinsics are
``K_out = A @ K_canvas`` and the full source-pixel to stored-pixel map is ``H_i = K_out @ R_i @ inv(K)``.
Lens distortion (OpenCV's k1, k2, p1, p2[, k3]) is removed inside the same remap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from ..config import check, setting

_INTERP = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}


@dataclass(frozen=True)
class RectifyConfig:
    """Rectification, crop and resize settings."""

    SECTION: ClassVar[str] = "rectify"

    rectify: bool = setting(
        True,
        "Warp each pair by its half rotations; --no-rectify stores the same pairs unrotated (R0 = R1 = I), "
        "cropped and resized alike: the raw baseline for training comparisons.",
    )
    width: int = setting(320, "Stored image width, px.")
    height: int = setting(256, "Stored image height, px.")
    canvas_margin: float = setting(0.25, "Warp canvas padding per side, as a fraction of the source size.")
    interpolation: str = setting("linear", "Warp interpolation.", choices=_INTERP)
    antialias: bool = setting(True, "Gaussian prefilter when the warp shrinks the image.")

    def validate(self) -> None:
        check(self, "width", self.width >= 16, "must be >= 16")
        check(self, "height", self.height >= 16, "must be >= 16")
        check(self, "canvas_margin", 0 <= self.canvas_margin <= 2, "must be in [0, 2]")


def homography(K_new: np.ndarray, R_i: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel homography (3, 3) of a pure camera rotation X' = R_i X: ``K_new @ R_i @ inv(K)``."""
    return K_new @ R_i @ np.linalg.inv(K)


def canvas_intrinsics(K: np.ndarray, image_size: tuple[int, int], margin: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics and (width, height) of a canvas padding the source by ``margin`` per side."""
    w, h = image_size
    mx, my = int(round(margin * w)), int(round(margin * h))
    Kc = np.array(K, dtype=np.float64, copy=True)
    Kc[0, 2] += mx
    Kc[1, 2] += my
    return Kc, (w + 2 * mx, h + 2 * my)


def _boundary_points(image_size: tuple[int, int], per_side: int = 64) -> np.ndarray:
    w, h = image_size
    s = np.linspace(0.0, 1.0, per_side, endpoint=False)
    xs, ys = s * (w - 1), s * (h - 1)
    return np.concatenate(
        [
            np.column_stack([xs, np.zeros_like(xs)]),
            np.column_stack([np.full_like(ys, w - 1), ys]),
            np.column_stack([(w - 1) - xs, np.full_like(xs, h - 1)]),
            np.column_stack([np.zeros_like(ys), (h - 1) - ys]),
        ]
    )


def undistort_points(points: np.ndarray, K: np.ndarray, distortion: np.ndarray | None) -> np.ndarray:
    """Undistorted pixel coordinates (N, 2) of distorted ones, same K (identity without distortion)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if distortion is None or not np.any(distortion):
        return points
    return cv2.undistortPoints(points.reshape(-1, 1, 2), K, np.asarray(distortion, np.float64), P=K).reshape(-1, 2)


def valid_mask(
    K: np.ndarray,
    distortion: np.ndarray | None,
    R_i: np.ndarray,
    K_canvas: np.ndarray,
    image_size: tuple[int, int],
    canvas_size: tuple[int, int],
) -> np.ndarray:
    """Canvas pixels (bool, H x W) that the warped source frame covers, shrunk by one pixel."""
    boundary = undistort_points(_boundary_points(image_size), K, distortion)
    H = homography(K_canvas, R_i, K)
    proj = np.column_stack([boundary, np.ones(len(boundary))]) @ H.T
    polygon = proj[:, :2] / proj[:, 2:3]
    mask = np.zeros((canvas_size[1], canvas_size[0]), np.uint8)
    cv2.fillPoly(mask, [np.round(polygon * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
    return mask.astype(bool)


def largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Largest axis-aligned rectangle (x0, y0, w, h) of pixels all inside ``mask``.

    Exact for masks whose every column is one interval (true for the overlap of two warped frames,
    which is convex without lens distortion and nearly so with it); columns with gaps are narrowed
    to their longest run first, which keeps the result valid.
    """
    h = mask.shape[0]
    any_col = mask.any(axis=0)
    lo = np.where(any_col, np.argmax(mask, axis=0), h).astype(np.int32)
    hi = np.where(any_col, h - 1 - np.argmax(mask[::-1], axis=0), -1).astype(np.int32)
    gappy = np.flatnonzero(any_col & (mask.sum(axis=0) != hi - lo + 1))
    for x in gappy:  # keep the longest run of a column with gaps
        ys = np.flatnonzero(mask[:, x])
        breaks = np.flatnonzero(np.diff(ys) > 1)
        starts = np.concatenate([[0], breaks + 1])
        ends = np.concatenate([breaks, [len(ys) - 1]])
        k = int(np.argmax(ends - starts))
        lo[x], hi[x] = ys[starts[k]], ys[ends[k]]
    cols = np.flatnonzero(hi >= lo)
    if len(cols) == 0:
        return None
    a, n = int(cols[0]), int(cols[-1]) + 1 - int(cols[0])
    lo, hi = lo[a : a + n], hi[a : a + n]
    # Sparse tables: the max of lo and min of hi over any window in O(1).
    lo_levels, hi_levels = [lo], [hi]
    while 2 ** len(lo_levels) <= n:
        half = 2 ** (len(lo_levels) - 1)
        lo_levels.append(np.maximum(lo_levels[-1][:-half], lo_levels[-1][half:]))
        hi_levels.append(np.minimum(hi_levels[-1][:-half], hi_levels[-1][half:]))

    def best_for_widths(widths: np.ndarray):
        """Best (area, x0, width, y0, height) over every left column, for each width (d+1 = widths)."""
        best = (0, 0, 0, 0, 0)
        for width in widths.tolist():
            level = width.bit_length() - 1
            span = 2**level
            top = np.maximum(lo_levels[level][: n - width + 1], lo_levels[level][width - span :])
            bottom = np.minimum(hi_levels[level][: n - width + 1], hi_levels[level][width - span :])
            heights = bottom - top + 1
            x0 = int(np.argmax(heights))
            area = int(heights[x0]) * width
            if area > best[0] or (area == best[0] and area > 0 and (x0, width) < (best[1], best[2])):
                best = (area, x0, width, int(top[x0]), int(heights[x0]))
        return best

    # A feasible area from a coarse set of widths bounds the width of the optimum from below
    # (width >= area / tallest column), so only those widths are searched exhaustively.
    coarse = best_for_widths(np.unique(np.linspace(1, n, min(n, 24)).astype(int)))
    tallest = int((hi - lo + 1).max())
    min_width = max(1, -(-coarse[0] // tallest))  # ceil
    area, x0, width, y0, height = best_for_widths(np.arange(min_width, n + 1))
    if area <= 0:
        return None
    return a + x0, y0, width, height


def crop_resize_matrix(rect: tuple[int, int, int, int], out_size: tuple[int, int]) -> np.ndarray:
    """Affine A (3, 3) from canvas pixels to output pixels for a crop rect (x0, y0, w, h).

    Pixel centres follow OpenCV: output pixel u covers canvas ``[x0 - 0.5 + u * w / W, ...]``,
    so ``u = (x - x0 + 0.5) * W / w - 0.5``.
    """
    x0, y0, cw, ch = rect
    W, H = out_size
    sx, sy = W / cw, H / ch
    return np.array(
        [
            [sx, 0.0, (0.5 - x0) * sx - 0.5],
            [0.0, sy, (0.5 - y0) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def warp_image(
    image: np.ndarray,
    K: np.ndarray,
    distortion: np.ndarray | None,
    R_i: np.ndarray,
    K_out: np.ndarray,
    out_size: tuple[int, int],
    config: RectifyConfig,
) -> np.ndarray:
    """Resample ``image`` into the rotated camera (X' = R_i X) with intrinsics K_out, one remap.

    When the warp shrinks the image, a Gaussian prefilter matched to the scale avoids aliasing.
    """
    dist = None if distortion is None else np.asarray(distortion, np.float64)
    map_x, map_y = cv2.initUndistortRectifyMap(K, dist, R_i, K_out, out_size, cv2.CV_32FC1)
    source = image
    scale = min(K_out[0, 0] / K[0, 0], K_out[1, 1] / K[1, 1])
    if config.antialias and scale < 1.0:
        sigma = 0.6 * np.sqrt(1.0 / scale**2 - 1.0)
        source = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma)
    return cv2.remap(source, map_x, map_y, _INTERP[config.interpolation], borderMode=cv2.BORDER_REPLICATE)


@dataclass
class Rectified:
    """A rectified, cropped and resized pair, with the maps that made it."""

    image0: np.ndarray
    image1: np.ndarray
    K: np.ndarray  # intrinsics of both stored images
    H0: np.ndarray  # undistorted source pixel of frame 0 -> stored pixel
    H1: np.ndarray
    crop: tuple[int, int, int, int]  # on the canvas of K_canvas
    crop_fraction: float
    aspect_distortion: float


@dataclass
class CropPlan:
    rect: tuple[int, int, int, int] | None
    K_out: np.ndarray | None
    crop_fraction: float
    aspect_distortion: float


def aspect_distortion(size: tuple[int, int], out_size: tuple[int, int]) -> float:
    """How much resizing a (width, height) rectangle to ``out_size`` stretches it: ``max(sx, sy) /
    min(sx, sy) - 1`` (what ``--max-aspect-distortion`` bounds)."""
    sx, sy = out_size[0] / size[0], out_size[1] / size[1]
    return max(sx, sy) / min(sx, sy) - 1.0


def width_at_aspect(size: tuple[int, int], height: int, step: int) -> int:
    """The width, a multiple of ``step`` (at least one step), that gives ``height`` the aspect of a
    (width, height) ``size``."""
    w, h = size
    return max(step, int(round(height * w / h / step)) * step)


def plan_crop(
    K: np.ndarray,
    distortion: np.ndarray | None,
    R0: np.ndarray,
    R1: np.ndarray,
    image_size: tuple[int, int],
    config: RectifyConfig,
) -> CropPlan:
    """The overlap rectangle of both warped frames and the stored intrinsics it implies."""
    K_canvas, canvas_size = canvas_intrinsics(K, image_size, config.canvas_margin)
    mask = valid_mask(K, distortion, R0, K_canvas, image_size, canvas_size)
    mask &= valid_mask(K, distortion, R1, K_canvas, image_size, canvas_size)
    rect = largest_rectangle(mask)
    if rect is None:
        return CropPlan(None, None, 0.0, float("inf"))
    _, _, cw, ch = rect
    out_size = (config.width, config.height)
    return CropPlan(
        rect=rect,
        K_out=crop_resize_matrix(rect, out_size) @ K_canvas,
        crop_fraction=cw * ch / float(image_size[0] * image_size[1]),
        aspect_distortion=aspect_distortion((cw, ch), out_size),
    )


def rectify_pair(
    image0: np.ndarray,
    image1: np.ndarray,
    K: np.ndarray,
    distortion: np.ndarray | None,
    R0: np.ndarray,
    R1: np.ndarray,
    plan: CropPlan,
    config: RectifyConfig,
) -> Rectified:
    """Warp both frames by their rectifying rotations into the planned crop, at the output size."""
    out_size = (config.width, config.height)
    assert plan.rect is not None and plan.K_out is not None
    return Rectified(
        image0=warp_image(image0, K, distortion, R0, plan.K_out, out_size, config),
        image1=warp_image(image1, K, distortion, R1, plan.K_out, out_size, config),
        K=plan.K_out,
        H0=homography(plan.K_out, R0, K),
        H1=homography(plan.K_out, R1, K),
        crop=plan.rect,
        crop_fraction=plan.crop_fraction,
        aspect_distortion=plan.aspect_distortion,
    )
