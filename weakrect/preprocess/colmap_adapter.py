"""Every pycolmap call of weakrect lives here: its API has changed between releases.

Tested against pycolmap 4.x (``estimate_relative_pose`` with camera + image points, returning a
dict with ``cam2_from_cam1``, ``num_inliers``, ``inlier_mask``; ``refine_relative_pose``).
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass

import numpy as np

# pycolmap's import installs glog's failure handler for SIGTERM, which prints a native stack dump and
# kills the process; SIGTERM keeps the handler Python had (the CLI's: stop cleanly, as on Ctrl-C).
_main_thread = threading.current_thread() is threading.main_thread()
_sigterm = signal.getsignal(signal.SIGTERM) if _main_thread else None
import pycolmap  # noqa: E402

if _sigterm is not None:
    signal.signal(signal.SIGTERM, _sigterm)


@dataclass
class RelativePose:
    """Camera-0 to camera-1 pose (``X1 = R @ X0 + t``, t a unit vector) and its RANSAC inliers."""

    R: np.ndarray
    t: np.ndarray
    inlier_mask: np.ndarray


def _camera(K: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    return pycolmap.Camera(
        model="PINHOLE",
        width=int(width),
        height=int(height),
        params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
    )


def estimate_relative_pose(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    max_error_px: float,
    min_num_trials: int,
    max_num_trials: int,
    confidence: float,
    seed: int,
) -> RelativePose | None:
    """Five-point LO-RANSAC essential matrix with the cheirality check (no final refinement).

    points0, points1: (N, 2) float64 undistorted pixel coordinates (OpenCV convention) of the same
    pinhole camera ``K``; image_size is (width, height). Returns None when estimation fails.
    """
    width, height = image_size
    camera = _camera(K, width, height)
    options = pycolmap.RANSACOptions()
    options.max_error = float(max_error_px)
    options.min_num_trials = int(min_num_trials)
    options.max_num_trials = int(max_num_trials)
    options.confidence = float(confidence)
    options.random_seed = int(seed)
    p0 = np.ascontiguousarray(points0, dtype=np.float64)
    p1 = np.ascontiguousarray(points1, dtype=np.float64)
    try:
        result = pycolmap.estimate_relative_pose(camera, p0, camera, p1, options)
    except (RuntimeError, ValueError):
        return None
    if not result or int(result["num_inliers"]) < 5:
        return None
    pose = result["cam2_from_cam1"]
    mask = np.asarray(result["inlier_mask"], dtype=bool).reshape(-1)
    return _to_relative_pose(pose, mask)


def refine_relative_pose(
    R: np.ndarray,
    t: np.ndarray,
    points0: np.ndarray,
    points1: np.ndarray,
    inlier_mask: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
) -> RelativePose | None:
    """Non-linear refinement (tangent Sampson error) of a pose (R, t) over the masked correspondences.

    The pipeline refines with geometry.refine_pose; this is COLMAP's own, which the tests hold it to.
    """
    camera = _camera(K, *image_size)
    start = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)), np.asarray(t, np.float64).reshape(3))
    mask = np.asarray(inlier_mask, dtype=bool).reshape(-1)
    pose = _refine(
        start, camera, np.ascontiguousarray(points0, np.float64), np.ascontiguousarray(points1, np.float64), mask
    )
    return None if pose is None else _to_relative_pose(pose, mask)


def _refine(pose, camera, p0, p1, mask):
    try:
        refined = pycolmap.refine_relative_pose(pose, camera, p0, camera, p1, mask)
    except (RuntimeError, ValueError):
        return None
    return refined["cam2_from_cam1"] if refined else None


def _to_relative_pose(pose, mask: np.ndarray) -> RelativePose | None:
    R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
    t = np.asarray(pose.translation, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(t)
    if not np.all(np.isfinite(R)) or not np.isfinite(norm) or norm == 0:
        return None
    return RelativePose(R=R, t=t / norm, inlier_mask=mask)


def average_rotations(
    num_frames: int,
    edges: np.ndarray,
    rotations: np.ndarray,
    weights: np.ndarray | None = None,
    sigma_deg: float = 5.0,
    seed: int = 0,
) -> np.ndarray:
    """GLOMAP's robust rotation averaging (L1 initialisation, then IRLS with Geman-McClure weights
    of scale ``sigma_deg``, COLMAP's default 5).

    edges: (E, 2) int frame indices (i, j), i != j, of one connected graph over ``num_frames``
    frames; rotations: (E, 3, 3) relative rotations ``R_ij`` (``X_j = R_ij @ X_i + t``); weights:
    (E,) positive evidence (COLMAP's inlier-match-count reweighting). Returns (num_frames, 3, 3)
    world-to-camera orientations ``R_i`` (``R_ij ~ R_j @ R_i.T``, gauge: arbitrary), NaN for a
    frame the averaging left unregistered. Raises RuntimeError when pycolmap lacks the solver.
    """
    if not hasattr(pycolmap, "run_rotation_averaging"):
        raise RuntimeError(f"pycolmap {pycolmap.__version__} has no run_rotation_averaging (needs pycolmap >= 4.2)")
    pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), 1)  # no INFO lines per run
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=2, height=2, params=[1.0, 1.0, 1.0])
    camera.camera_id = 1
    reconstruction.add_camera_with_trivial_rig(camera)
    for i in range(num_frames):
        reconstruction.add_image_with_trivial_frame(pycolmap.Image(name=str(i), camera_id=1, image_id=i + 1))
    graph = pycolmap.PoseGraph()
    zero = np.zeros(3)
    uniform = weights is None
    weights = np.ones(len(edges)) if uniform else np.asarray(weights)
    for (i, j), R, w in zip(np.asarray(edges), rotations, weights):
        if i > j:  # the graph keys an edge by (smaller id, larger id)
            i, j, R = j, i, np.asarray(R).T
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)), zero))
        edge.num_matches = max(1, int(round(float(w))))
        graph.add_edge(int(i) + 1, int(j) + 1, edge)
    options = pycolmap.RotationEstimatorOptions()
    options.random_seed = int(seed)
    options.irls_loss_parameter_sigma = float(sigma_deg)
    if not uniform:
        options.reweighting = pycolmap.RotationAveragingReweighting.INLIER_MATCH_COUNT
    out = np.full((num_frames, 3, 3), np.nan)
    if not pycolmap.run_rotation_averaging(options, graph, reconstruction, []):
        return out
    for i in range(num_frames):
        frame = reconstruction.frame(reconstruction.image(i + 1).frame_id)
        if frame.has_pose():
            out[i] = np.asarray(frame.rig_from_world.rotation.matrix(), dtype=np.float64)
    return out
