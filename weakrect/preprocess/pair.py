"""One candidate pair through the stages: matches, two-view pose and its measurements (``two_view``),
the pose the pair is rectified with (its own, or the sequence graph's: ``graph_pose``), and the warp
into a stored record (``warp``). The worker runs these for every pair; ``weakrect.rectify_pair``
runs the same functions on two images in memory."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import geometry
from ..dataset import shards
from . import filters, matching, rectify
from .config import PreprocessConfig
from .pose import PoseEstimate, estimate_pose, rival_pose


@dataclass
class TwoView:
    """What a pair's own matches say: its GMS matches and, when estimation succeeds, its pose.

    ``points0``/``points1``: (N, 2) float64 undistorted pixels of the matches (source frames, OpenCV
    convention); ``R``, ``t``: ``X1 = R @ X0 + t`` with t a unit vector (None when estimation
    failed); ``reason``: why the pairwise filter rejects the pair (None when it keeps it);
    ``rivals``: (M, 3, 3) the rotations of the poses that explain the matches about as well: a second
    RANSAC's far-off pose (``pose.rival_pose``) and the planar poses of the inliers' homography
    (``geometry.planar_rivals``), of which ``ambiguity_deg`` is the largest gap to R.
    """

    num_matches: int
    points0: np.ndarray
    points1: np.ndarray
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    num_inliers: int = 0
    ambiguity_deg: float = 0.0
    parallax_px: float = 0.0
    coverage: float = 0.0  # share of the frame the inliers' convex hull covers
    reason: str | None = None
    rivals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))

    @property
    def has_pose(self) -> bool:
        return self.R is not None


@dataclass
class PairPose:
    """The pose a kept pair is rectified with, where it came from, and its support."""

    R: np.ndarray
    t: np.ndarray
    num_inliers: int
    parallax_px: float
    source: str  # "pairwise" or "graph"


def two_view(
    f0: matching.Features,
    f1: matching.Features,
    K: np.ndarray,
    distortion: np.ndarray | None,
    image_size: tuple[int, int],
    config: PreprocessConfig,
    seed: int,
    matcher: str = "float32",
    timings: Counter | None = None,
) -> TwoView:
    """Ratio-test and GMS matches, five-point pose, parallax, planar ambiguity and the pairwise verdict."""
    timings = Counter() if timings is None else timings
    t0 = time.perf_counter()
    m = matching.ratio_test_matches(f0, f1, config.matching.ratio, matcher)
    t1 = time.perf_counter()
    timings["match"] += t1 - t0
    if config.matching.gms:
        m = matching.gms_filter(f0, f1, m, config.matching)
    timings["gms"] += time.perf_counter() - t1
    empty = np.zeros((0, 2))
    if len(m) < config.filter.min_matches:
        return TwoView(len(m), empty, empty, reason=filters.TOO_FEW_MATCHES)

    t0 = time.perf_counter()
    p0 = rectify.undistort_points(f0.points[m[:, 0]], K, distortion)
    p1 = rectify.undistort_points(f1.points[m[:, 1]], K, distortion)
    view = TwoView(len(m), p0, p1)
    pose = estimate_pose(p0, p1, K, image_size, config.pose, seed=seed)
    if pose is None:
        timings["pose"] += time.perf_counter() - t0
        view.reason = filters.ESTIMATION_FAILED
        return view
    pose, second = _second_opinion(p0, p1, K, image_size, config, seed, pose)
    inl = pose.inlier_mask
    view.R, view.t, view.num_inliers = pose.R, pose.t, pose.num_inliers
    view.parallax_px = (
        float(np.median(geometry.rotation_removed_parallax_px(p0[inl], p1[inl], K, pose.R))) if inl.any() else 0.0
    )
    view.coverage = geometry.hull_coverage(p0[inl], image_size)
    planar = geometry.planar_rivals(
        p0[inl], p1[inl], K, pose.R, pose.t, config.pose.max_error_px, config.filter.rival_cost_ratio
    )
    view.rivals = planar if second is None else np.concatenate([second[None], planar])
    view.ambiguity_deg = geometry.planar_ambiguity_deg(pose.R, view.rivals)
    timings["pose"] += time.perf_counter() - t0
    view.reason = filters.pose_rejection(
        view.num_matches, view.num_inliers, view.ambiguity_deg, view.parallax_px, config.filter, view.coverage
    )
    return view


def _second_opinion(p0, p1, K, image_size, config: PreprocessConfig, seed: int, pose: PoseEstimate):
    """The better supported of ``pose`` and the second RANSAC's far-off pose (``pose.rival_pose``),
    and the other one's rotation when it is a rival: within ``filter.rival_cost_ratio`` of the better
    one's MSAC cost on every match (None when there is no such pose)."""
    if not config.pose.second_opinion:
        return pose, None
    other = rival_pose(p0, p1, K, image_size, config.pose, seed, pose, config.filter.max_ambiguity_deg)
    if other is None:
        return pose, None
    threshold = config.pose.max_error_px
    cost, other_cost = (
        geometry.msac_cost(geometry.sampson_error_px(p0, p1, K, q.R, q.t), threshold) for q in (pose, other)
    )
    if other_cost < cost:
        pose, other, cost, other_cost = other, pose, other_cost, cost
    return pose, (other.R if other_cost <= config.filter.rival_cost_ratio * cost else None)


def pairwise_pose(view: TwoView) -> PairPose | None:
    """The pair's own pose when the pairwise filter keeps it."""
    if view.reason is not None or view.R is None:
        return None
    return PairPose(view.R, view.t, view.num_inliers, view.parallax_px, "pairwise")


def graph_pose(
    view: TwoView,
    R_graph: np.ndarray | None,
    K: np.ndarray,
    config: PreprocessConfig,
    seed: int = 0,
) -> tuple[PairPose | None, str | None]:
    """The pair's pose with its rotation from the sequence graph, or the reason it is rejected.

    Without a graph rotation (``R_graph`` None: the graph does not join its frames) the pairwise
    verdict stands: the pair's own pose when the pairwise filter keeps it.

    The translation is re-estimated with the graph rotation fixed; a pair whose matches support it
    with fewer than ``filter.min_graph_support`` of its own pose's inliers contradicts the graph
    (``graph_inconsistent``). The inlier and parallax checks apply to that pose; the
    planar-ambiguity check does not: the graph settles the ambiguity.
    """
    if view.reason in (filters.CORRUPT_FRAME, filters.TOO_FEW_MATCHES):
        return None, view.reason
    if R_graph is None:
        # the graph does not join the two frames (one is unplaced, or they lie in different
        # components): nothing contradicts the pair, so its own verdict and pose stand
        return pairwise_pose(view), view.reason
    fit = geometry.translation_given_rotation(
        view.points0, view.points1, K, R_graph, config.pose.max_error_px, seed, t_init=view.t
    )
    if fit is None:
        return None, filters.TOO_FEW_INLIERS
    t, inliers = fit
    num_inliers = int(inliers.sum())
    if view.has_pose and num_inliers < config.filter.min_graph_support * view.num_inliers:
        return None, filters.GRAPH_INCONSISTENT
    parallax = float(
        np.median(geometry.rotation_removed_parallax_px(view.points0[inliers], view.points1[inliers], K, R_graph))
    )
    reason = filters.pose_rejection(view.num_matches, num_inliers, 0.0, parallax, config.filter)
    if reason:
        return None, reason
    return PairPose(R_graph, t, num_inliers, parallax, "graph"), None


def warp(
    view: TwoView,
    pose: PairPose,
    images,
    K: np.ndarray,
    distortion: np.ndarray | None,
    image_size: tuple[int, int],
    config: PreprocessConfig,
    names: tuple[str, str, str],
    timings: Counter | None = None,
) -> tuple[shards.PairRecord | None, str | None]:
    """Rectify, crop and resize a pair with ``pose`` into its record, or the reason it is rejected.

    ``images()`` returns the two RGB uint8 source frames (decoded only when the crop is accepted;
    None for a frame unreadable now); ``names``: (sequence, frame0, frame1).
    """
    timings = Counter() if timings is None else timings
    t0 = time.perf_counter()
    R0, R1 = geometry.rectifying_rotations(pose.R)
    plan = rectify.plan_crop(K, distortion, R0, R1, image_size, config.rectify)
    reason = (
        filters.crop_rejection(plan.crop_fraction, plan.aspect_distortion, config.filter)
        if plan.rect
        else filters.CROP_TOO_SMALL
    )
    if reason:
        timings["warp"] += time.perf_counter() - t0
        return None, reason
    if not config.rectify.rectify:
        # the "Original" baseline: the pairs the rectified run keeps (the crop filter above is the
        # rectified one), stored unrotated, cropped and resized as the rectified frames are
        R0 = R1 = np.eye(3)
        plan = rectify.plan_crop(K, distortion, R0, R1, image_size, config.rectify)
    timings["warp"] += time.perf_counter() - t0
    image0, image1 = images()
    t0 = time.perf_counter()
    if image0 is None or image1 is None:  # decoded for SIFT earlier, unreadable now
        timings["warp"] += time.perf_counter() - t0
        return None, filters.CORRUPT_FRAME
    out = rectify.rectify_pair(image0, image1, K, distortion, R0, R1, plan, config.rectify)
    timings["warp"] += time.perf_counter() - t0
    sequence, name0, name1 = names
    attrs: dict[str, Any] = {
        "num_matches": int(view.num_matches),
        "inlier_ratio": float(pose.num_inliers / view.num_matches),
        "parallax_px": pose.parallax_px,
        "ambiguity_deg": view.ambiguity_deg,
        "rotation_deg": geometry.rotation_angle_deg(pose.R),
        "rotation_source": pose.source,
        "crop": np.asarray(out.crop, dtype=np.int64),
        "crop_fraction": float(out.crop_fraction),
        "aspect_distortion": float(out.aspect_distortion),
    }
    if pose.source == "graph" and view.has_pose:
        attrs["pairwise_gap_deg"] = geometry.rotation_angle_deg(pose.R @ view.R.T)
    record = shards.PairRecord(
        image0=out.image0,
        image1=out.image1,
        K=out.K,
        R=pose.R,
        t=pose.t,
        R0=R0,
        R1=R1,
        sequence=sequence,
        frame0=name0,
        frame1=name1,
        num_inliers=pose.num_inliers,
        H0=out.H0,
        H1=out.H1,
        K_source=K,
        attrs=attrs,
    )
    return record, None
