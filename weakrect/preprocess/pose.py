"""Pose stage: a pair's relative pose from its matches (five-point LO-RANSAC, pycolmap's or OpenCV's
USAC, then Levenberg-Marquardt refinement on the Sampson error)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from ..config import check, setting
from ..geometry import msac_cost, pose_from_essential, refine_pose, rotation_angle_deg, sampson_error_px
from . import colmap_adapter


@dataclass(frozen=True)
class PoseConfig:
    """Relative-pose stage settings."""

    SECTION: ClassVar[str] = "pose"

    rotations: str = setting(
        "graph",
        "Each pair's rotation from the sequence's robustly averaged orientations (graph: planar-ambiguous "
        "pairs recovered, the graph picking between each pair's pose and its planar rivals) or from its own "
        "two-view estimate alone (pairwise); docs/preprocess.md has both measured.",
        choices=("pairwise", "graph"),
    )
    # COLMAP's 5 deg suits wide-baseline SfM; the two-view rotations here are good to a few
    # hundredths of a degree and their planar rivals 0.5-4 deg off, which 5 deg would average in
    graph_sigma_deg: float = setting(
        0.5, "--rotations graph: scale of the robust (Geman-McClure) weights of the averaging, deg."
    )
    graph_anchor_deg: float = setting(
        0.1,
        "--rotations graph: trusted pairs whose planar rivals all lie within this of their rotation anchor "
        "the orientations; every other pair picks its pose or a rival by the graph, deg.",
    )

    # pycolmap's again since OpenCV's USAC, the default for a day, put a frame of the 7scenes preset's
    # graph 10 deg off (7 kept pairs 9.6-10.5 deg off, against pycolmap's worst 1.75; docs/preprocess.md)
    ransac: str = setting(
        "colmap",
        "Five-point RANSAC: pycolmap's LO-RANSAC (colmap) or OpenCV's USAC with inner local optimisation "
        "(opencv), both within the trial bounds below and refined alike; docs/preprocess.md has both measured.",
        choices=("colmap", "opencv"),
    )
    max_error_px: float = setting(1.0, "RANSAC inlier threshold on the Sampson error, px.")
    # pycolmap's default of 1000 minimum trials costs time without gaining accuracy here; 50 let a
    # planar rival through on one of four synthetic seeds (0.7 deg off)
    min_num_trials: int = setting(100, "Minimum RANSAC trials.")
    max_num_trials: int = setting(10000, "Maximum RANSAC trials.")
    confidence: float = setting(0.9999, "RANSAC confidence.")
    refine: bool = setting(True, "Levenberg-Marquardt refinement on the inliers, then on the tight matches.")
    ransac_max_points: int = setting(500, "RANSAC on a seeded subset of this many matches (0 = all).")
    refine_max_points: int = setting(
        1000,
        "First refinement on a seeded subset of this many inliers (0 = all); the final one uses every tight match.",
    )
    seed: int = setting(0, "RANSAC seed (reruns give identical output).")
    second_opinion: bool = setting(
        True,
        "A second RANSAC from another seed; a pose it finds about as well supported but more than "
        "filter.max_ambiguity_deg away is a rival (the pair ambiguous: rejected, or settled by the graph).",
    )

    def validate(self) -> None:
        check(self, "max_error_px", self.max_error_px > 0, "must be > 0")
        check(self, "graph_sigma_deg", self.graph_sigma_deg > 0, "must be > 0")
        check(self, "graph_anchor_deg", self.graph_anchor_deg >= 0, "must be >= 0")
        check(
            self,
            "min_num_trials",
            1 <= self.min_num_trials <= self.max_num_trials,
            f"must be in [1, max_num_trials = {self.max_num_trials}]",
        )
        check(self, "confidence", 0 < self.confidence < 1, "must be in (0, 1)")
        check(
            self, "ransac_max_points", self.ransac_max_points == 0 or self.ransac_max_points >= 20, "must be 0 or >= 20"
        )
        check(
            self, "refine_max_points", self.refine_max_points == 0 or self.refine_max_points >= 20, "must be 0 or >= 20"
        )


@dataclass
class PoseEstimate:
    R: np.ndarray
    t: np.ndarray
    inlier_mask: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_mask.sum())


def estimate_pose(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    config: PoseConfig,
    seed: int = 0,
) -> PoseEstimate | None:
    """Relative pose of a pair from undistorted pixel correspondences (N, 2); None when it fails.

    ``seed`` is mixed with ``config.seed`` so each pair gets its own reproducible RANSAC stream.
    LO-RANSAC runs on at most ``ransac_max_points`` matches; the pose is then refined on the
    inliers (at most ``refine_max_points`` of them), and again on all the matches within three
    robust standard deviations of the inliers' residuals. Inliers are recounted against the final
    pose with the RANSAC threshold.
    """
    if len(points0) < 5:
        return None
    stream = _stream(config, seed)
    result = _ransac(points0, points1, K, image_size, config, stream)
    if result is None:
        return None
    return _refined(points0, points1, K, config, stream, result.R, result.t)


# the second RANSAC of rival_pose draws its own sample and stream
_SECOND_OPINION = 0x2545F491


def rival_pose(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    config: PoseConfig,
    seed: int,
    pose: PoseEstimate,
    min_gap_deg: float,
) -> PoseEstimate | None:
    """A second opinion on ``pose``: LO-RANSAC again from another seed (another sample of the matches,
    other minimal sets). Where the matches fix the pose it lands on the same one; where they leave it
    loose, as a small, narrow view does between a turn and a sideways step, it can land a few degrees
    away with about the same support, and the pair's rotation is then not to be trusted. Returns
    that other pose, refined, when its rotation lies more than ``min_gap_deg`` from ``pose``'s, else
    None. Costs one RANSAC; the refinement runs only for a pose that far away."""
    stream = _stream(config, seed ^ _SECOND_OPINION)
    # on half as many matches: a second opinion needs the basin the matches lead to, not the finest
    # pose in it (the refinement, on every match, gives that), and costs half the time
    result = _ransac(points0, points1, K, image_size, config, stream, (config.ransac_max_points or len(points0)) // 2)
    if result is None or rotation_angle_deg(result.R @ pose.R.T) <= 0.5 * min_gap_deg:
        return None
    other = _refined(points0, points1, K, config, stream, result.R, result.t)
    return other if rotation_angle_deg(other.R @ pose.R.T) > min_gap_deg else None


def _stream(config: PoseConfig, seed: int) -> int:
    return (config.seed * 1_000_003 + seed) % (2**31 - 1)


def _ransac(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    config: PoseConfig,
    stream: int,
    max_points: int | None = None,
) -> colmap_adapter.RelativePose | None:
    max_points = config.ransac_max_points if max_points is None else max(20, max_points)
    sample = np.arange(len(points0))
    if max_points and len(points0) > max_points:
        # Hypotheses are found and scored on a seeded subset; the refinements use every match.
        sample = np.sort(np.random.default_rng(stream).choice(len(points0), max_points, replace=False))
    if config.ransac == "opencv":
        return _usac(points0[sample], points1[sample], K, config, stream)
    return colmap_adapter.estimate_relative_pose(
        points0[sample],
        points1[sample],
        K,
        image_size,
        max_error_px=config.max_error_px,
        min_num_trials=config.min_num_trials,
        max_num_trials=config.max_num_trials,
        confidence=config.confidence,
        seed=stream,
    )


def _refined(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    config: PoseConfig,
    stream: int,
    R: np.ndarray,
    t: np.ndarray,
) -> PoseEstimate:
    """``(R, t)`` refined (``estimate_pose``), with its inliers recounted."""
    err = sampson_error_px(points0, points1, K, R, t)
    if config.refine:
        # First on the RANSAC inliers, then on the matches within 3 sigma of the inliers' own noise
        # level: the fixed RANSAC threshold admits coarse-scale keypoints whose error is several
        # times the typical one.
        for pass_ in range(2):
            inliers = err <= config.max_error_px
            mask = inliers
            if pass_ == 0 and config.refine_max_points and inliers.sum() > config.refine_max_points:
                # a subset gives the second pass a good enough pose to pick the tight matches from
                chosen = np.random.default_rng(stream).choice(
                    np.flatnonzero(inliers), config.refine_max_points, replace=False
                )
                mask = np.zeros(len(err), dtype=bool)
                mask[chosen] = True
            if pass_ == 1:
                sigma = 1.4826 * float(np.median(err[inliers]))
                mask = err <= min(config.max_error_px, 3.0 * sigma)
            if mask.sum() < 20:
                break
            refined = refine_pose(R, t, points0[mask], points1[mask], K)
            if refined is not None:
                R, t = refined
                err = sampson_error_px(points0, points1, K, R, t)
    return PoseEstimate(R=R, t=t, inlier_mask=err <= config.max_error_px)


def _usac(
    points0: np.ndarray, points1: np.ndarray, K: np.ndarray, config: PoseConfig, stream: int
) -> colmap_adapter.RelativePose | None:
    """OpenCV's USAC five-point RANSAC (uniform sampling, MSAC score, inner local optimisation),
    seeded by ``stream``, with pycolmap's trial bounds: exactly ``min_num_trials`` hypotheses, then,
    when the inlier ratio found asks for more at ``confidence``, a second run with up to
    ``max_num_trials`` (USAC itself has no minimum: on a well-matched pair it stops after a dozen
    hypotheses, and a loose pair's other basin then wins on some seeds). The decomposition is picked
    by :func:`geometry.pose_from_essential`; several essential matrices by their MSAC cost."""
    p0 = np.ascontiguousarray(points0, np.float64)
    p1 = np.ascontiguousarray(points1, np.float64)
    found = _usac_run(p0, p1, K, config, stream, 1.0, config.min_num_trials)
    if found is not None:
        ratio = found[1].inlier_mask.mean()
        miss = 1.0 - ratio**5  # a minimal sample with an outlier
        needed = np.log1p(-config.confidence) / np.log(miss) if 0.0 < miss < 1.0 else 0.0
        if needed <= config.min_num_trials:
            return found[1]
    more = _usac_run(p0, p1, K, config, stream ^ 0x5DEECE6, config.confidence, config.max_num_trials)
    runs = [run for run in (found, more) if run is not None]
    return min(runs, key=lambda run: run[0])[1] if runs else None


def _usac_run(
    p0: np.ndarray, p1: np.ndarray, K: np.ndarray, config: PoseConfig, stream: int, confidence: float, trials: int
) -> tuple[float, colmap_adapter.RelativePose] | None:
    """One USAC run: the MSAC cost of its pose on every point given, and the pose."""
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MSAC
    params.loMethod = cv2.LOCAL_OPTIM_INNER_LO
    params.loIterations = 10
    params.loSampleSize = 14
    params.maxIterations = int(trials)
    params.confidence = float(confidence)  # 1.0: run all of ``trials``
    params.threshold = float(config.max_error_px)
    params.randomGeneratorState = int(stream) & 0x7FFFFFFF
    params.isParallel = False
    no_distortion = np.zeros(5)
    try:
        E, mask = cv2.findEssentialMat(p0, p1, K, K, no_distortion, no_distortion, params=params)
    except cv2.error:
        return None
    if E is None or mask is None or E.shape[0] < 3 or E.shape[0] % 3:
        return None
    inliers = mask.reshape(-1) > 0
    if inliers.sum() < 5:
        return None
    best = None
    for row in range(0, E.shape[0], 3):
        R, t, _ = pose_from_essential(E[row : row + 3], p0[inliers], p1[inliers], K)
        errors = sampson_error_px(p0, p1, K, R, t)
        cost = msac_cost(errors, config.max_error_px)
        if best is None or cost < best[0]:
            best = (cost, R, t, errors <= config.max_error_px)
    cost, R, t, mask = best
    return cost, colmap_adapter.RelativePose(R=R, t=t, inlier_mask=mask)
