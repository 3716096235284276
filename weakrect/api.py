"""weakrect's Python API: the pipeline's own stages and readers, callable one at a time.

``rectify_pair`` is one candidate pair through ``weakrect preprocess``'s stages (SIFT, ratio test,
GMS, pose, validity filter, half-rotation rectification, overlap crop and resize: the functions of
``weakrect.preprocess.pair`` that the workers run); ``estimate_relative_pose`` is the pose stage
of ``weakrect preprocess`` (``weakrect.preprocess.pose``) on your correspondences; ``open_dataset``
reads a dataset that ``weakrect preprocess`` wrote (``weakrect.dataset.api``, no torch);
``PairDataset`` is the trainer's torch Dataset (``weakrect.train.data``). Everything but this
module's own functions is imported on first use, so ``import weakrect.api`` stays light.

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
    from .preprocess.config import PreprocessConfig
    from .preprocess.pose import PoseConfig
    from .train.data import PairDataset

__all__ = [
    "PairDataset",
    "RectifiedPair",
    "RelativePose",
    "WeakrectDataset",
    "estimate_relative_pose",
    "open_dataset",
    "rectify_pair",
]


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


def _distortion(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    if isinstance(value, str):  # the CLI's "k1,k2,p1,p2[,k3]"
        from .io.intrinsics import parse_distortion_option

        return parse_distortion_option(value)
    try:
        coeffs = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"distortion must be OpenCV's coefficients as numbers, got {value!r}") from exc
    if coeffs.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(coeffs)):
        raise InputError("distortion must be 4, 5, 8, 12 or 14 finite OpenCV coefficients")
    return coeffs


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
    preprocess`` estimates each pair's: five-point LO-RANSAC (pycolmap's, the default, or OpenCV's USAC
    with ``ransac="opencv"``) on the Sampson error, then Levenberg-Marquardt refinement on the inliers and
    again on the tight matches.

    Args:
        points0, points1: (N, 2) matching pixel coordinates (x, y) in images 0 and 1, any float
            dtype, OpenCV convention (the centre of the top-left pixel is (0, 0)). Undistorted
            unless ``distortion`` is given.
        K: (3, 3) pinhole intrinsics in pixels, shared by both images (``[[fx, s, cx], [0, fy,
            cy], [0, 0, 1]]``).
        image_size: (width, height) in pixels. It only describes the camera to COLMAP
            (``ransac="colmap"``) and does not change the estimate; default ``(2 cx + 1, 2 cy + 1)``.
        distortion: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]) of the points, or
            the CLI's string ``"k1,k2,p1,p2[,k3]"``; they are undistorted first, as the pipeline
            does. ``inlier_mask`` still indexes the input points.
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
    coeffs = _distortion(distortion)
    if coeffs is not None:
        p0, p1 = undistort_points(p0, K, coeffs), undistort_points(p1, K, coeffs)
    cfg = merge(PoseConfig, to_dict(config) if config is not None else None, **settings)
    found = estimate_pose(p0, p1, K, (int(image_size[0]), int(image_size[1])), cfg, seed=int(seed))
    if found is None:
        return None
    return RelativePose(R=found.R, t=found.t, inlier_mask=np.asarray(found.inlier_mask, dtype=bool))


@dataclass(frozen=True)
class RectifiedPair:
    """One pair through the pipeline: the stored frames when kept, the geometry, and why not when not.

    ``image0``, ``image1``: (H, W, 3) uint8 RGB rectified, cropped and resized frames at the
    configured size (``rectify.width`` x ``rectify.height``), None when the pair is rejected.
    ``K``: (3, 3) float64 intrinsics of the stored frames (None when rejected). ``R``, ``t``: the
    pair's relative pose, ``X1 = R @ X0 + t``, t of unit length (None when no pose was found).
    ``R0``, ``R1``: the rectifying half-rotations, ``R1 @ R @ R0.T = I`` (None when rejected).
    ``H0``, ``H1``: (3, 3) maps from undistorted source pixels to stored pixels. ``reason``: the
    rejection reason (one of ``weakrect.preprocess.filters.REASONS``), None when kept.
    ``measurements``: num_matches, num_inliers, inlier_ratio, parallax_px, ambiguity_deg,
    inlier_coverage (the share of the frame the inliers' convex hull covers), rotation_deg, and for
    kept pairs crop, crop_fraction, aspect_distortion.
    """

    image0: np.ndarray | None
    image1: np.ndarray | None
    K: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    R0: np.ndarray | None
    R1: np.ndarray | None
    H0: np.ndarray | None
    H1: np.ndarray | None
    reason: str | None
    measurements: dict[str, Any]

    @property
    def kept(self) -> bool:
        return self.reason is None


def _image(value: Any, name: str) -> np.ndarray:
    image = np.asarray(value)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"{name} must be an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
    return image


def rectify_pair(
    image0: np.ndarray,
    image1: np.ndarray,
    K: np.ndarray,
    distortion: np.ndarray | None = None,
    config: PreprocessConfig | None = None,
    *,
    seed: int = 0,
    **settings: Any,
) -> RectifiedPair:
    """Weakly rectify one pair of frames exactly as ``weakrect preprocess`` does each candidate pair.

    Args:
        image0, image1: (H, W, 3) uint8 RGB frames of one camera, the same size (as decoded from
            disk: weakrect decodes frames in the sensor's orientation, ignoring EXIF rotation).
        K: (3, 3) pinhole intrinsics of the frames, in pixels.
        distortion: OpenCV distortion coefficients of the frames (or the CLI's "k1,k2,p1,p2[,k3]"), or None.
        config: a ``weakrect.preprocess.PreprocessConfig`` (default: the pipeline's defaults;
            ``PreprocessConfig.from_dict`` or ``weakrect.preprocess.resolve_config("nyu")`` build
            one). Settings about a whole sequence (sampling, ``pose.rotations = "graph"``,
            execution) do not apply to one pair: its rotation is its own two-view estimate.
        seed: RANSAC seed of the pair (the pipeline derives one per pair from its names).
        **settings: ``section.key`` style overrides as keyword arguments with ``__`` for the dot,
            e.g. ``filter__min_matches=50``, ``rectify__width=416``.

    Returns:
        A :class:`RectifiedPair`; ``reason`` None means kept. Never raises for a pair that the
        filter rejects; the reason says why.

    Raises:
        InputError: images not uint8 RGB of one size, or a bad K or distortion. ConfigError: an
            invalid setting.
    """
    import cv2

    from .config import to_dict
    from .io.intrinsics import SCALE_K_HINT, check_intrinsics, principal_point_outside
    from .preprocess import matching, pair
    from .preprocess.config import PreprocessConfig

    im0, im1 = _image(image0, "image0"), _image(image1, "image1")
    if im0.shape != im1.shape:
        raise InputError(f"image0 and image1 must be the same size, got {im0.shape} and {im1.shape}")
    K = check_intrinsics(K, "K")
    problem = principal_point_outside(K, (im0.shape[1], im0.shape[0]))
    if problem:
        raise InputError(f"K is for another image size: {problem}; {SCALE_K_HINT}")
    dist = _distortion(distortion)
    values = to_dict(config or PreprocessConfig())
    for key, value in settings.items():
        section, _, field = key.partition("__")
        if not field or section not in values:
            raise InputError(f"unknown setting {key!r}: use section__key, e.g. filter__min_matches=50")
        values[section][field] = value
    cfg = PreprocessConfig.from_dict(values)
    cfg.validate()
    size = (im0.shape[1], im0.shape[0])
    f0, f1 = (matching.extract_features(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), cfg.matching) for im in (im0, im1))
    view = pair.two_view(f0, f1, K, dist, size, cfg, seed=int(seed))
    measurements = {
        "num_matches": int(view.num_matches),
        "num_inliers": int(view.num_inliers),
        "inlier_ratio": float(view.num_inliers / view.num_matches) if view.num_matches else 0.0,
        "parallax_px": float(view.parallax_px),
        "ambiguity_deg": float(view.ambiguity_deg),
        "inlier_coverage": float(view.coverage),
    }
    if view.R is not None:
        from .geometry import rotation_angle_deg

        measurements["rotation_deg"] = rotation_angle_deg(view.R)
    pose, reason = pair.pairwise_pose(view), view.reason
    record = None
    if pose is not None:
        record, reason = pair.warp(view, pose, lambda: (im0, im1), K, dist, size, cfg, ("", "image0", "image1"))
    if record is None:
        return RectifiedPair(None, None, None, view.R, view.t, None, None, None, None, reason, measurements)
    for key in ("crop", "crop_fraction", "aspect_distortion"):
        measurements[key] = record.attrs[key]
    return RectifiedPair(
        record.image0,
        record.image1,
        record.K,
        record.R,
        record.t,
        record.R0,
        record.R1,
        record.H0,
        record.H1,
        None,
        measurements,
    )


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
