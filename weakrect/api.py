"""weakrect's Python API: the pipeline's own stages and readers, callable one at a time.

``estimate_relative_pose`` is the pose stage of ``weakrect preprocess`` (``weakrect.preprocess.pose``)
on your correspondences; ``open_dataset`` reads a dataset that ``weakrect preprocess`` wrote
(``weakrect.dataset.api``, no torch); ``PairDataset`` is the trainer's torch Dataset
(``weakrect.train.data``). Everything but this module's own functions is imported on first use, so
``import weakrect.api`` stays light.

Conventions (CONVENTIONS.md): pixels are OpenCV's (the centre of the top-left pixel is (0, 0)); a
relative pose maps camera-0 coordinates to camera-1 coordinates, ``X1 = R @ X0 + t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InputError

if TYPE_CHECKING:  # for type checkers; at run time the module's __getattr__ imports them
    from .dataset.api import WeakrectDataset, open_dataset
    from .preprocess.pose import PoseConfig
    from .train.data import PairDataset

__all__ = ["PairDataset", "RelativePose", "WeakrectDataset", "estimate_relative_pose", "open_dataset"]


@dataclass(frozen=True)
class RelativePose:
    """A two-view relative pose and its inliers.

    ``R``: (3, 3) float64 rotation and ``t``: (3,) float64 unit translation (the scale of an
    essential matrix is unknown) with ``X1 = R @ X0 + t``, camera-0 to camera-1, as
    ``cv2.recoverPose(E, p0, p1, K)`` returns them. ``inlier_mask``: (N,) bool over the input
    correspondences, those whose Sampson error against the final pose is within
    ``max_error_px``; ``num_inliers`` its count.
    """

    R: np.ndarray
    t: np.ndarray
    inlier_mask: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))


def _points(value: Any, name: str) -> np.ndarray:
    points = np.asarray(value, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise InputError(f"{name} must be an (N, 2) array of pixel coordinates, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError(f"{name} holds NaN or infinite coordinates")
    return points


def estimate_relative_pose(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int] | None = None,
    *,
    distortion: np.ndarray | None = None,
    config: PoseConfig | None = None,
    seed: int = 0,
    **settings: Any,
) -> RelativePose | None:
    """Relative pose of two views of one camera from pixel correspondences, as ``weakrect
    preprocess`` estimates each pair's: five-point LO-RANSAC (pycolmap) on the Sampson error, then
    Levenberg-Marquardt refinement on the inliers and again on the tight matches.

    Args:
        points0, points1: (N, 2) matching pixel coordinates (x, y) in images 0 and 1, any float
            dtype, OpenCV convention (the centre of the top-left pixel is (0, 0)). Undistorted
            unless ``distortion`` is given.
        K: (3, 3) pinhole intrinsics in pixels, shared by both images (``[[fx, s, cx], [0, fy,
            cy], [0, 0, 1]]``).
        image_size: (width, height) in pixels. It only describes the camera to COLMAP and does
            not change the estimate; default ``(2 cx + 1, 2 cy + 1)``.
        distortion: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]) of the points;
            they are undistorted first, as the pipeline does. ``inlier_mask`` still indexes
            the input points.
        config: a ``weakrect.preprocess.pose.PoseConfig`` (default: the pipeline's defaults).
        seed: mixed with ``config.seed`` into the RANSAC seed; a call is deterministic.
        **settings: PoseConfig fields overriding ``config``, e.g. ``max_error_px=0.5``,
            ``refine=False``, ``ransac_max_points=0`` (RANSAC on every match). Fields about a
            whole sequence (``rotations``: graph averaging) do nothing for one pair.

    Returns:
        A :class:`RelativePose` (``X1 = R @ X0 + t``, ``t`` of unit length), or None when no pose
        is found: fewer than 5 correspondences, or RANSAC finds no pose with 5 inliers (all
        points on one plane through both centres, pure rotation with noise, ...).

    Raises:
        InputError: points not (N, 2) and finite, of different lengths, or a K that is not a
            finite pinhole matrix. ConfigError: an unknown setting or an invalid value.

    Not handled: two different cameras (one K for both), and the rotation-only case, where ``t``
    is meaningless (``weakrect preprocess`` rejects such pairs by their parallax).
    """
    from .config import merge, to_dict
    from .io.intrinsics import check_intrinsics
    from .preprocess.pose import PoseConfig, estimate_pose
    from .preprocess.rectify import undistort_points

    p0, p1 = _points(points0, "points0"), _points(points1, "points1")
    if len(p0) != len(p1):
        raise InputError(f"points0 and points1 must match one to one, got {len(p0)} and {len(p1)} points")
    K = check_intrinsics(K, "K")
    if image_size is None:
        image_size = (max(1, round(2 * K[0, 2] + 1)), max(1, round(2 * K[1, 2] + 1)))
    elif len(image_size) != 2 or min(image_size) < 1:
        raise InputError(f"image_size must be (width, height) in pixels, got {image_size!r}")
    if distortion is not None:
        coeffs = np.asarray(distortion, dtype=np.float64).reshape(-1)
        if coeffs.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(coeffs)):
            raise InputError("distortion must be 4, 5, 8, 12 or 14 finite OpenCV coefficients")
        p0, p1 = undistort_points(p0, K, coeffs), undistort_points(p1, K, coeffs)
    cfg = merge(PoseConfig, to_dict(config) if config is not None else None, **settings)
    found = estimate_pose(p0, p1, K, (int(image_size[0]), int(image_size[1])), cfg, seed=int(seed))
    if found is None:
        return None
    return RelativePose(R=found.R, t=found.t, inlier_mask=np.asarray(found.inlier_mask, dtype=bool))


def __getattr__(name: str) -> Any:
    # The readers are imported on first use: h5py for open_dataset, torch for PairDataset.
    if name in ("open_dataset", "WeakrectDataset"):
        from .dataset import api as dataset_api

        return getattr(dataset_api, name)
    if name == "PairDataset":
        from .train.data import PairDataset

        return PairDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
