"""Differentiable pinhole geometry for training: pose vectors, inverse warps, intrinsics scaling.

Conventions (CONVENTIONS.md): pixels are OpenCV's (the centre of the top-left pixel is (0, 0)), so
sampling uses ``align_corners=True``; a pose maps target-camera to source-camera coordinates,
``X_src = R @ X_tgt + t``. Shapes: images (B, C, H, W), depths (B, 1, H, W), K (B, 3, 3) in pixels.

Everything here runs in fp32, also inside a bf16 autocast region (``full_precision``): bf16 keeps 8
significant bits, so a pixel coordinate near u = 100 would be rounded to 0.5 px and the entries of a
small rotation (cos 0.03 = 0.99955) to 1, and the photometric loss would see warps off by up to half
a pixel, which is as large as the depth signal of a pair at 128 x 96.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
import torch.nn.functional as F

MIN_Z = 1e-3  # points closer than this to a camera plane are treated as behind it
BORDER_PX = 1e-3  # round-off slack when deciding that a projection lies inside the image
LOW_PRECISION = (torch.bfloat16, torch.float16)

F_ = TypeVar("F_", bound=Callable[..., Any])


def _fp32(value: Any) -> Any:
    if isinstance(value, torch.Tensor) and value.dtype in LOW_PRECISION:
        return value.float()
    return value


def full_precision(fn: F_) -> F_:
    """Run ``fn`` with autocast off and its bf16/fp16 tensor arguments cast to fp32."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        device = tensors[0].device.type if tensors else "cpu"
        with torch.autocast(device_type=device, enabled=False):
            return fn(*(_fp32(a) for a in args), **{k: _fp32(v) for k, v in kwargs.items()})

    return wrapper  # type: ignore[return-value]


@full_precision
def euler2mat(angles: torch.Tensor) -> torch.Tensor:
    """(B, 3) Euler angles (rx, ry, rz), radians -> (B, 3, 3) rotations ``Rx @ Ry @ Rz`` (SC-Depth's)."""
    x, y, z = angles.unbind(-1)
    zeros, ones = torch.zeros_like(x), torch.ones_like(x)
    cx, sx, cy, sy, cz, sz = x.cos(), x.sin(), y.cos(), y.sin(), z.cos(), z.sin()
    rx = torch.stack([ones, zeros, zeros, zeros, cx, -sx, zeros, sx, cx], -1).view(-1, 3, 3)
    ry = torch.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], -1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, zeros, sz, cz, zeros, zeros, zeros, ones], -1).view(-1, 3, 3)
    return rx @ ry @ rz


@full_precision
def pose_vec2mat(vec: torch.Tensor) -> torch.Tensor:
    """(B, 6) pose ``(tx, ty, tz, rx, ry, rz)`` -> (B, 3, 4) ``[R | t]``."""
    return torch.cat([euler2mat(vec[:, 3:]), vec[:, :3].unsqueeze(-1)], dim=2)


@full_precision
def scale_intrinsics(K: Any, sx: float, sy: float) -> Any:
    """K of an image resized by (sx, sy), OpenCV pixel centres: ``c' = (c + 0.5) * s - 0.5``.

    Works on a numpy (3, 3) array or a torch (..., 3, 3) tensor.
    """
    S = [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]]
    if isinstance(K, torch.Tensor):
        return K.new_tensor(S) @ K
    return np.asarray(S) @ np.asarray(K, dtype=np.float64)


def _pixels(h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """(3, H*W) homogeneous pixel coordinates (u, v, 1), row-major."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=like.dtype, device=like.device),
        torch.arange(w, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def _to_grid(points: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, 3, H*W) pixel-homogeneous points -> grid (B, H, W, 2) in [-1, 1], z and validity (B, 1, H, W).

    z is clamped to ``MIN_Z`` (as the references' ``cam2pixel`` does): a point on or behind the
    camera plane gets a small positive depth, so depth ratios stay finite (it is invalid anyway)."""
    b = points.shape[0]
    z = points[:, 2]
    zc = z.clamp(min=MIN_Z)
    u, v = points[:, 0] / zc, points[:, 1] / zc
    e = BORDER_PX
    valid = (z > MIN_Z) & (u >= -e) & (u <= w - 1 + e) & (v >= -e) & (v <= h - 1 + e)
    grid = torch.stack([2.0 * u / max(w - 1, 1) - 1.0, 2.0 * v / max(h - 1, 1) - 1.0], -1)
    return grid.view(b, h, w, 2), zc.view(b, 1, h, w), valid.view(b, 1, h, w).to(points.dtype)


def sample(img: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling at a grid from ``_to_grid``; zero outside the image."""
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


@dataclass
class Warp:
    """The result of warping a source view into the target view (all (B, C, H, W) in the target frame).

    ``image``: the source image at the target's pixels; ``valid``: 1 where the target point projects
    in front of the source camera and inside its image; ``computed_depth``: the target points' depth
    in the source camera (from the target depth and the pose), at least ``MIN_Z``; ``projected_depth``: the source depth
    map interpolated at the projections (None when no source depth was given).
    """

    image: torch.Tensor
    valid: torch.Tensor
    computed_depth: torch.Tensor
    projected_depth: torch.Tensor | None


@full_precision
def inverse_warp(
    src_img: torch.Tensor,
    tgt_depth: torch.Tensor,
    pose: torch.Tensor,
    K: torch.Tensor,
    src_depth: torch.Tensor | None = None,
) -> Warp:
    """Warp ``src_img`` into the target camera by the target depth and the pose ``[R | t]`` (B, 3, 4)
    mapping target to source coordinates. Occlusions are not handled (the geometry mask is for them)."""
    b, _, h, w = src_img.shape
    rays = torch.linalg.inv(K) @ _pixels(h, w, tgt_depth)  # (B, 3, H*W)
    points = rays * tgt_depth.reshape(b, 1, -1)
    src = K @ (pose[:, :, :3] @ points + pose[:, :, 3:])
    grid, z, valid = _to_grid(src, h, w)
    projected = sample(src_depth, grid) if src_depth is not None else None
    return Warp(sample(src_img, grid), valid, z, projected)


@full_precision
def rotation_warp(img: torch.Tensor, R: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-render ``img`` (camera 1) as seen by camera 1 rotated so that ``X1 = R @ X_new``, by the
    homography ``K @ R @ inv(K)``; with R the rotation of camera 0 in camera 1, the result differs from
    camera 0 by a translation only. Returns the image, zero where it is not valid (as sc_depth_pl's
    ``inverse_rotation_warp`` gives it to the networks), and its validity (B, 1, H, W)."""
    b, _, h, w = img.shape
    src = K @ R @ torch.linalg.inv(K) @ _pixels(h, w, img)
    grid, _, valid = _to_grid(src, h, w)
    return sample(img, grid) * valid, valid
