"""`weakrect stats`: rotational versus translational flow, before and after rectification.

Definitions (Bian et al., TPAMI 2021, Fig. 3). For a pair with relative pose (R, t) (``X1 = R X0 + t``)
and intrinsics K, and a pixel x0 of the first frame with depth d:

* full flow:          ``proj(K (R d inv(K) x0 + t)) - x0``
* rotational flow:    ``H x0 - x0`` with ``H = K R inv(K)`` (independent of depth)
* translational flow: full minus rotational (as vectors)
* depth parallax:     the part of the translational flow that no single depth explains: the
  translational flow minus that of the same pixels all at one depth, the depth that leaves the least
  squared residual (``constant_depth_residual``). A constant depth map explains the rest of the flow
  as well as the true one does, so this is the flow that tells a depth map from a constant one: the
  depth network's signal, beside the rotational flow it must first account for.

Per pair, the magnitudes are averaged over randomly sampled first-frame pixels with valid depth
(seeded; ``num_samples=0`` takes every valid pixel). Dataset figures are means over pairs; the
histogram counts per-pair mean magnitudes, as the paper's figure does.

Unit (``FLOW_UNIT``, recorded in ``stats.json``): source pixels, the pixels of the source frames at the
source camera's focal length, whatever the source. Raw sources are measured in their frames. A
dataset's pairs are measured in the stored images and divided, per axis, by the stored-to-source
focal-length ratio (``K[0,0] / K_source[0,0]``, ``K[1,1] / K_source[1,1]``): the flow the rectified pair
would have at the source's resolution. So raw 640x480 frames and the 320x256 pairs made from them
(``--compare``) are on one scale.

Three sources, detected automatically:

``raw_gt``
    raw sequences with ground-truth depth and poses (7-Scenes layout, TUM RGB-D, KITTI odometry
    poses file); pairs are adjacent key frames, one every ``every`` frames (the paper's "Original"),
    chosen on the frame index of the sequence's frame folder as ``preprocess --every`` chooses them;
    a pair whose frames lack a pose, or whose first frame lacks depth, is skipped and counted.
``dataset_gt``
    a weakrect dataset plus ``gt_root``: each stored pair's ground truth expressed in the rectified
    cameras, ``R' = R1 R_gt R0^T``, ``t' = R1 t_gt``, flows in the stored images with the stored K
    (the paper's "Rectified"); a pair whose frames lack ground truth is skipped and counted. Source
    pixels with valid depth are undistorted with the dataset's
    ``--distortion`` (its manifest) before ``H0``, which is defined on undistorted pixels, takes them
    into the stored image.
``matches``
    a weakrect dataset or raw sequences without ground truth: inlier correspondences and the
    estimated rotation (rotational ``H x0 - x0``, translational ``x1 - H x0``); for a dataset the
    rotation is re-estimated from the stored images with the matching and pose settings the dataset
    was made with (its manifest), showing how much rotation is really left.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..config import merge
from ..dataset import shards
from ..dataset.manifest import MANIFEST, load_manifest, not_a_dataset, unfinished_output
from ..dataset.reader import walk_pairs
from ..errors import ConfigError, DatasetError, InputError
from ..geometry import rotation_flow_split
from ..io import video
from ..io.frames import read_frame
from ..io.groundtruth import GTSequence, detect_layout, find_gt_sequences, frame_folders, load_gt_sequence
from ..io.sequences import Sequence, discover_sequences, sequence_name, walk_folders, walk_sequences
from ..preprocess.matching import MatchingConfig, extract_features, match_pair
from ..preprocess.pose import PoseConfig, estimate_pose
from ..preprocess.rectify import undistort_points
from ..preprocess.sampling import key_frame_indices, pair_seed
from .pairs import MIN_POSE_INLIERS, SKIP_REASONS, PairStats, SkippedPair, pair_stats
from .summary import histogram, summarise

SOURCES = ("raw_gt", "dataset_gt", "matches")
FLOW_UNIT = "source_px"
FLOW_UNIT_NOTE = (
    "flow magnitudes in source-frame pixels: a dataset's pairs are measured in the stored images and "
    "divided per axis by the stored/source focal-length ratio, so raw frames and stored pairs compare"
)


# ---------------------------------------------------------------------------------------------
# Flow definitions


def gt_flows(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotational and translational flow vectors (N, 2) of pixels ``points`` (N, 2) with z-depth ``depth`` (N,),
    and the boolean mask (N,) of the points they keep.

    Points that end up behind the second camera are dropped (both flows keep the same rows).
    """
    K = np.asarray(K, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3, 1)
    x = np.vstack([np.asarray(points, np.float64).T, np.ones(len(points))])  # (3, N)
    rays = np.linalg.inv(K) @ x
    X1 = R @ (np.asarray(depth, np.float64)[None, :] * rays) + t
    hx = (K @ R) @ rays
    ok = (X1[2] > 1e-9) & (hx[2] > 1e-9)
    full = K @ X1[:, ok]
    full = (full[:2] / full[2:]).T
    rot = (hx[:2, ok] / hx[2:, ok]).T
    p = x[:2, ok].T
    return rot - p, full - rot, ok


def constant_depth_residual(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray, trans: np.ndarray, candidates: int = 64
) -> np.ndarray:
    """The part of the translational flows ``trans`` (N, 2) of pixels ``points`` (N, 2) that no single
    depth explains (pixels of the images with intrinsics ``K``; pose ``X1 = R X0 + t``, ``t`` in any
    unit): ``trans`` minus the translational flow the same pixels would have all at one depth, the depth
    that leaves the least squared residual. Returns the residual vectors (N, 2); zero for a scene at
    one depth or a pair without translation.

    The depth is searched as an inverse depth ``rho`` (in 1 / the unit of ``t``; 0 is infinitely far):
    over ``candidates`` quantiles of the points' own first-order inverse depths (and beyond their
    largest), then refined by a bounded scalar search around the best; the flows themselves are exact.
    """
    from scipy.optimize import minimize_scalar  # stats runs in the main process only

    K, R = np.asarray(K, np.float64), np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    trans = np.asarray(trans, np.float64).reshape(-1, 2)
    if len(trans) == 0:
        return trans
    x = np.linalg.inv(K) @ np.vstack([np.asarray(points, np.float64).T, np.ones(len(trans))])
    hx = K @ R @ x  # the rotated rays in homogeneous pixels: the point at rho = 0
    kt = K @ t
    rotated = hx[:2] / hx[2]

    def flow(rho: float) -> np.ndarray:  # (2, N): translational flow with every point at 1 / rho
        q = hx + rho * kt[:, None]
        return q[:2] / np.maximum(q[2], 1e-12) - rotated

    def cost(rho: float) -> float:
        return float(((flow(rho) - trans.T) ** 2).sum())

    # each point's own inverse depth to first order (the flow's derivative in rho at rho = 0)
    a = (kt[:2, None] * hx[2] - hx[:2] * kt[2]) / hx[2] ** 2
    rho = (a * trans.T).sum(0) / np.maximum((a * a).sum(0), 1e-300)
    rho = rho[np.isfinite(rho) & (rho > 0)]
    # q[2] must stay positive over the search: no depth puts a point behind the second camera
    limit = np.inf if kt[2] >= 0 else float(np.min(hx[2] / -kt[2]))
    # first order is off where the flow is not small against the image: the grid reaches beyond
    spread = np.quantile(rho, np.linspace(0, 1, candidates)) if len(rho) else np.array([])
    grid = np.unique(np.concatenate([[0.0], spread, spread[-1:] * 1.5, spread[-1:] * 3.0]))
    grid = grid[grid < limit]
    costs = [cost(r) for r in grid]
    best = int(np.argmin(costs))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    if hi > lo:
        found = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12 * max(hi, 1e-12)})
        if found.fun < costs[best]:
            return trans - flow(float(found.x)).T
    return trans - flow(float(grid[best])).T


def sample_valid_pixels(valid: np.ndarray, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) integer pixel coordinates (x, y) of valid pixels: ``num_samples`` drawn without replacement,
    or all of them when 0."""
    ys, xs = np.nonzero(valid)
    if num_samples and len(xs) > num_samples:
        idx = np.sort(rng.choice(len(xs), size=num_samples, replace=False))
        xs, ys = xs[idx], ys[idx]
    return np.column_stack([xs, ys]).astype(np.float64)


def to_source_px(flow: np.ndarray, K: np.ndarray, K_source: np.ndarray) -> np.ndarray:
    """Flow vectors (N, 2) in pixels of images with intrinsics ``K`` (stored) in source pixels: each axis
    divided by its focal-length ratio to ``K_source``."""
    scale = np.array([K[0, 0] / K_source[0, 0], K[1, 1] / K_source[1, 1]], np.float64)
    return np.asarray(flow, np.float64) / scale


# ---------------------------------------------------------------------------------------------
# Per-pair measurements


def _rng(seed: int, pair: int) -> np.random.Generator:
    """A pair's own generator: ``pair`` is its place in its own sequence (a raw sequence's pairs) or
    :func:`pair_seed` of its names (a dataset's), never a count over the whole input, so a pair is
    measured the same whatever other sequences the input holds, and the same frames in two layouts
    (7-Scenes, TUM, KITTI) the same."""
    return np.random.default_rng([seed, pair])


def raw_gt_pairs(seqs: list[GTSequence], every: int, num_samples: int, seed: int) -> Iterator[PairStats | SkippedPair]:
    """The paper's "Original": adjacent key frames, one every ``every`` frames of the sequence's frame
    folder (the key frames of ``preprocess --every``, chosen on the frame index whatever ground truth the
    frames have), measured with their ground-truth pose and depth; a pair whose frame lacks them is
    yielded as a :class:`SkippedPair`."""
    for s in seqs:
        keys = key_frame_indices(len(s.frames), every)
        for n, (i, j) in enumerate(zip(keys[:-1], keys[1:])):
            reason = s.missing(i, j)
            if reason is not None:
                yield SkippedPair(s.name, s.frames[i], s.frames[j], reason)
                continue
            R, t = s.relative(i, j)
            depth = s.depth(i)
            valid = np.isfinite(depth) & (depth > 0)
            pts = sample_valid_pixels(valid, num_samples, _rng(seed, n))
            d = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
            rot, trans, kept = gt_flows(s.K, R, t, pts, d)
            parallax = constant_depth_residual(s.K, R, t, pts[kept], trans)
            ps = pair_stats(s.name, s.frames[i], s.frames[j], R, t, rot, trans, True, parallax)
            yield ps or SkippedPair(s.name, s.frames[i], s.frames[j], "no_valid_depth")


def _gt_folder_of(folder: Path) -> tuple[Path, Path] | None:
    """``(ground-truth folder, frame folder)`` when ``folder`` is the frame folder of ground truth: it holds
    the ground truth itself (7-Scenes), or the folder above it does and has it as a frame folder (TUM
    ``rgb/``, KITTI ``image_N/``, 7-Scenes ``color/``)."""
    if not folder.is_dir():
        return None
    layout = detect_layout(folder)
    if layout is not None and folder in frame_folders(folder, layout):
        return folder, folder
    layout = detect_layout(folder.parent)
    if layout is not None and folder in frame_folders(folder.parent, layout):
        return folder.parent, folder
    return None


def _resolve_gt(cache: dict, gt_root: Path, name: str, depth_scale, intrinsics) -> GTSequence:
    """The ground truth of a dataset's sequence ``name`` below ``gt_root``: its frame folder is
    ``gt_root/name``, ``gt_root`` itself when it bears the name, or the one folder below ``gt_root`` whose
    path ends in the name (a dataset made from one sequence, measured against a root above it). Loaded
    without requiring intrinsics: a dataset's pairs carry their source K."""
    if name in cache:
        return cache[name]
    leaf = Path(name).name
    cands = list(dict.fromkeys([gt_root / name, gt_root / leaf] + ([gt_root] if gt_root.name == leaf else [])))
    found = next((hit for c in cands if (hit := _gt_folder_of(c)) is not None), None)
    if found is None:
        below = list(
            dict.fromkeys(
                hit
                for folder, _ in walk_folders(gt_root)
                if folder.as_posix().endswith("/" + name) and (hit := _gt_folder_of(folder)) is not None
            )
        )
        if len(below) > 1:
            raise InputError(
                f"--gt-root {gt_root}: the ground truth of sequence {name!r} is ambiguous: "
                f"{', '.join(str(f) for _, f in below)}; pass the one it was made from as --gt-root"
            )
        found = below[0] if below else None
    if found is None:
        raise InputError(
            f"--gt-root {gt_root}: no ground truth for sequence {name!r} (looked in {', '.join(str(c) for c in cands)} "
            f"and below {gt_root})"
        )
    folder, frame_dir = found
    cache[name] = load_gt_sequence(folder, name, depth_scale, intrinsics, frame_dir, require_intrinsics=False)
    return cache[name]


def dataset_settings(dataset: Path) -> tuple[MatchingConfig, PoseConfig, np.ndarray | None]:
    """The matching and pose settings and the lens distortion (None: none) a dataset was made with, from
    its manifest; DatasetError when the manifest is missing or its settings do not load."""
    manifest = load_manifest(dataset)
    config = manifest.get("config") or {}
    try:
        mcfg = merge(MatchingConfig, config.get("matching"))
        pcfg = merge(PoseConfig, config.get("pose"))
    except ConfigError as exc:
        raise DatasetError(f"{dataset / MANIFEST}: its settings do not load in this weakrect: {exc}") from exc
    dist = (manifest.get("options") or {}).get("distortion")
    dist = None if dist is None else np.asarray(dist, np.float64)
    return mcfg, pcfg, dist if dist is not None and np.any(dist) else None


def _dataset_refs(dataset: Path, max_pairs: int) -> Iterator[tuple[int, dict[str, Any]]]:
    for k, (h5, _, group) in enumerate(walk_pairs(dataset)):
        if max_pairs and k >= max_pairs:
            break
        yield k, shards.read_pair(h5, group)


def dataset_gt_pairs(
    dataset: Path,
    gt_root: Path,
    num_samples: int,
    seed: int,
    max_pairs: int = 0,
    depth_scale: float | None = None,
    intrinsics: np.ndarray | None = None,
) -> Iterator[PairStats | SkippedPair]:
    """The paper's "Rectified": each stored pair's ground truth in the rectified cameras and stored images,
    in source pixels (``to_source_px``); a pair whose frame lacks ground truth (a pose, the first frame's
    depth) is yielded as a :class:`SkippedPair`."""
    cache: dict[str, GTSequence] = {}
    dist = dataset_settings(dataset)[2]
    for _, p in _dataset_refs(dataset, max_pairs):
        if "H0" not in p:
            raise DatasetError(
                f"{dataset}: pair {p['sequence']} {p['frame0']}-{p['frame1']} has no H0 (source -> stored homography)"
            )
        s = _resolve_gt(cache, gt_root, p["sequence"], depth_scale, intrinsics)
        i, j = s.find(p["frame0"]), s.find(p["frame1"])
        reason = "not_in_ground_truth" if i is None or j is None else s.missing(i, j)
        if reason is not None:
            yield SkippedPair(p["sequence"], p["frame0"], p["frame1"], reason)
            continue
        R_gt, t_gt = s.relative(i, j)
        R0, R1, K, H0 = p["R0"], p["R1"], p["K"], p["H0"]
        Ks = p.get("K_source", s.K)
        if Ks is None:
            raise InputError(
                f"{dataset}: pair {p['sequence']} {p['frame0']}-{p['frame1']} stores no K_source (an older dataset) "
                f"and {s.frame_dir} has no intrinsics file; pass --intrinsics"
            )
        R, t = R1 @ R_gt @ R0.T, R1 @ t_gt
        h, w = p["image0"].shape[:2]
        depth = s.depth(i)
        valid = np.isfinite(depth) & (depth > 0)
        own = pair_seed(p["sequence"], p["frame0"], p["frame1"])
        src = sample_valid_pixels(valid, 0, _rng(seed, own))  # pixels of the (distorted) source frame
        und = undistort_points(src, Ks, dist)  # H0 is defined on undistorted source pixels
        q = H0 @ np.vstack([und.T, np.ones(len(und))])
        q = (q[:2] / q[2:]).T
        inside = (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
        src, und, q = src[inside], und[inside], q[inside]
        if num_samples and len(src) > num_samples:
            idx = np.sort(_rng(seed, own).choice(len(src), size=num_samples, replace=False))
            src, und, q = src[idx], und[idx], q[idx]
        d = depth[src[:, 1].astype(int), src[:, 0].astype(int)]
        X0 = d[None, :] * (np.linalg.inv(Ks) @ np.vstack([und.T, np.ones(len(und))]))
        z = (R0 @ X0)[2]  # depth in the rectified camera 0
        rot, trans, kept = gt_flows(K, R, t, q, z)
        parallax = constant_depth_residual(K, R, t, q[kept], trans)
        rot, trans, parallax = (to_source_px(f, K, Ks) for f in (rot, trans, parallax))
        ps = pair_stats(p["sequence"], p["frame0"], p["frame1"], R, t, rot, trans, True, parallax)
        yield ps or SkippedPair(p["sequence"], p["frame0"], p["frame1"], "no_valid_depth")


def _match_one(
    img0: np.ndarray,
    img1: np.ndarray,
    K: np.ndarray,
    seq: str,
    f0: str,
    f1: str,
    seed: int,
    mcfg: MatchingConfig,
    pcfg: PoseConfig,
    K_source: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
) -> PairStats | None:
    """Matched inliers' flows of one pair, in the images' pixels, or in source pixels when the images
    are stored ones made from frames with intrinsics ``K_source``; ``distortion`` (OpenCV's k1, k2, p1,
    p2[, k3]) is removed from the matched points first, as ``preprocess --distortion`` removes it.
    None when there is no pose, or one on fewer than ``MIN_POSE_INLIERS`` inliers."""
    g0, g1 = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (img0, img1))
    a, b = extract_features(g0, mcfg), extract_features(g1, mcfg)
    m = match_pair(a, b, mcfg)
    if len(m) < 8:
        return None
    p0, p1 = a.points[m[:, 0]].astype(np.float64), b.points[m[:, 1]].astype(np.float64)
    if distortion is not None:
        p0, p1 = undistort_points(p0, K, distortion), undistort_points(p1, K, distortion)
    pose = estimate_pose(p0, p1, K, (g0.shape[1], g0.shape[0]), pcfg, seed=seed)
    if pose is None or pose.num_inliers < MIN_POSE_INLIERS:
        return None
    inl = pose.inlier_mask
    rot, trans = rotation_flow_split(p0[inl], p1[inl], K, pose.R)
    parallax = constant_depth_residual(K, pose.R, pose.t, p0[inl], trans)
    if K_source is not None:
        rot, trans, parallax = (to_source_px(f, K, K_source) for f in (rot, trans, parallax))
    return pair_stats(seq, f0, f1, pose.R, pose.t, rot, trans, False, parallax)


def dataset_match_pairs(dataset: Path, seed: int, max_pairs: int = 0) -> Iterator[PairStats | SkippedPair]:
    """A dataset without ground truth: the rotation left, re-estimated from the stored images with the
    dataset's own matching and pose settings; flows in source pixels."""
    mcfg, pcfg, _ = dataset_settings(dataset)  # the stored images are undistorted already
    for _, p in _dataset_refs(dataset, max_pairs):
        if "K_source" not in p:
            raise DatasetError(
                f"{dataset}: pair {p['sequence']} {p['frame0']}-{p['frame1']} has no K_source "
                f"(needed to express its flows in source pixels)"
            )
        ps = _match_one(
            p["image0"],
            p["image1"],
            p["K"],
            p["sequence"],
            p["frame0"],
            p["frame1"],
            pair_seed(p["sequence"], p["frame0"], p["frame1"], seed),
            mcfg,
            pcfg,
            p["K_source"],
        )
        yield ps or SkippedPair(p["sequence"], p["frame0"], p["frame1"], "unmatched")


def raw_match_pairs(
    root: Path,
    every: int,
    seed: int,
    max_pairs: int = 0,
    intrinsics: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
) -> Iterator[PairStats | SkippedPair]:
    """Raw sequences without ground truth (frame folders or videos): adjacent key frames, matched
    (their points undistorted by ``distortion``, as ``preprocess --distortion`` does)."""
    mcfg, pcfg = MatchingConfig(), PoseConfig()
    k = 0
    for s in discover_sequences(root, intrinsics, distortion):
        previous, n = None, 0
        for name, image in _key_frames(s, every):
            if previous is not None:
                if max_pairs and k >= max_pairs:
                    return
                k, n = k + 1, n + 1
                if previous[1] is None or image is None:
                    yield SkippedPair(s.name, previous[0], name, "unreadable")
                else:
                    # the RANSAC seed of the sequence's n-th pair, whatever sequences came before it
                    args = (s.K, s.name, previous[0], name, seed + n, mcfg, pcfg, None, s.distortion)
                    ps = _match_one(previous[1], image, *args)
                    yield ps or SkippedPair(s.name, previous[0], name, "unmatched")
            previous = (name, image)


def _key_frames(s: Sequence, every: int) -> Iterator[tuple[str, np.ndarray | None]]:
    """``(name, rgb)`` of every ``every``-th frame of a sequence, in order, one decoded at a time: a
    folder's frames by name (None where unreadable), a video's streamed (named by index, as
    ``preprocess`` names them)."""
    if s.kind == "frames":
        for name in s.frames[::every]:
            yield name, read_frame(s.path / name)
    else:
        for index, frame in video.iter_video_frames(s.path, every):
            yield video.video_frame_name(index), frame


def _refuse_mixed_sources(root: Path, gts: list[GTSequence]) -> None:
    """InputError when some sequences below ``root`` have ground truth and others do not: one run
    measures one source (the ground truth's flows or the matches'), and would drop the others."""
    # as walked from root, links not resolved: a sequence's rgb/ may be a link to frames kept elsewhere
    with_gt = [g.path for g in gts]
    others = [path for path, _ in walk_sequences(root) if not any(path == g or g in path.parents for g in with_gt)]
    if others:
        listed = ", ".join(sequence_name(p, root) for p in others)
        raise InputError(
            f"{root}: {len(gts)} sequence(s) have ground truth and {len(others)} do not ({listed}); stats "
            "measures one source at a time (the ground truth's flows or the matches'): run it on each group apart"
        )


def compute_stats(
    source_path: str | os.PathLike,
    gt_root: str | os.PathLike | None = None,
    every: int = 10,
    num_samples: int = 2000,
    seed: int = 0,
    depth_scale: float | None = None,
    bins: int = 30,
    max_flow: float | None = None,
    max_pairs: int = 0,
    intrinsics: np.ndarray | None = None,
    progress: Callable[[PairStats], None] | None = None,
    distortion: np.ndarray | None = None,
) -> dict[str, Any]:
    """Detect the source kind, measure every pair, and return the ``stats.json`` content.
    ``distortion``: raw sequences' lens distortion, removed from their matches (a dataset's pairs are
    undistorted already; its manifest's is applied where it is needed)."""
    src = Path(source_path)
    if every < 1:
        raise InputError("--every must be >= 1")
    if num_samples < 0 or bins < 1 or max_pairs < 0:
        raise InputError("--num-samples and --max-pairs must be >= 0, --bins >= 1")
    if (depth_scale is not None and not depth_scale > 0) or (max_flow is not None and not max_flow > 0):
        raise InputError("--depth-scale and --max-flow must be > 0")
    if not src.exists():
        raise InputError(f"source {src} does not exist")
    is_dataset = (src / MANIFEST).is_file()
    if not is_dataset and unfinished_output(src):
        raise InputError(not_a_dataset(src))
    if gt_root is not None and not is_dataset:
        raise InputError(f"--gt-root applies to a weakrect dataset; {src} has no {MANIFEST}")
    if gt_root is not None and not Path(gt_root).is_dir():
        raise InputError(f"--gt-root {gt_root} is not a folder")
    if is_dataset and gt_root is not None:
        kind, input_kind = "dataset_gt", "dataset"
        it = dataset_gt_pairs(src, Path(gt_root), num_samples, seed, max_pairs, depth_scale, intrinsics)
    elif is_dataset:
        kind, input_kind = "matches", "dataset"
        it = dataset_match_pairs(src, seed, max_pairs)
    else:
        input_kind = "raw"
        gts = find_gt_sequences(src, depth_scale, intrinsics) if src.is_dir() else []
        if gts:
            _refuse_mixed_sources(src, gts)
            kind = "raw_gt"
            it = raw_gt_pairs(gts, every, num_samples, seed)
        else:
            kind = "matches"
            it = raw_match_pairs(src, every, seed, max_pairs, intrinsics, distortion)
    if distortion is not None and not (input_kind == "raw" and kind == "matches"):
        raise InputError(
            "--distortion applies to raw sequences measured on their matches; a dataset's pairs are "
            "undistorted with its own (its manifest's), and ground truth needs none"
        )
    pairs: list[PairStats] = []
    skipped: list[SkippedPair] = []
    for ps in it:
        if max_pairs and len(pairs) >= max_pairs:
            break
        if isinstance(ps, SkippedPair):
            skipped.append(ps)
            continue
        pairs.append(ps)
        if progress:
            progress(ps)
    if not pairs:
        raise InputError(f"{src}: no pair could be measured" + (f"; {skip_note(skipped)}" if skipped else ""))
    per_seq: dict[str, Any] = {}
    for name in dict.fromkeys(p.sequence for p in pairs):
        per_seq[name] = summarise([p for p in pairs if p.sequence == name])
    out = {
        "source": kind,
        "input": input_kind,
        "path": str(src),
        "gt_root": str(gt_root) if gt_root else None,
        "flow_unit": FLOW_UNIT,
        "flow_unit_note": FLOW_UNIT_NOTE,
        **summarise(pairs),
        "histogram": histogram(pairs, bins, max_flow),
        "sequences": per_seq,
        "settings": {
            "every": every,
            "num_samples": num_samples,
            "seed": seed,
            "depth_scale": depth_scale,
            "bins": bins,
            "max_flow": max_flow,
            "max_pairs": max_pairs,
        },
        "pairs": [p.as_dict() for p in pairs],
        # pairs the source yields that could not be measured: how many, why (pairs.SKIP_REASONS), which
        "num_skipped": len(skipped),
        "skipped": dict(Counter(p.reason for p in skipped)),
        "skipped_pairs": [p.as_dict() for p in skipped],
    }
    return out


def skip_note(skipped: list[SkippedPair] | list[dict[str, Any]]) -> str:
    """One line saying how many pairs were skipped and why (``SkippedPair``s or their stats.json dicts)."""
    reasons = Counter(p.reason if isinstance(p, SkippedPair) else p["reason"] for p in skipped)
    why = "; ".join(f"{n} {r}, {SKIP_REASONS.get(r, r)}" for r, n in reasons.most_common())
    return f"skipped {len(skipped)} pair(s) that could not be measured: {why}"
