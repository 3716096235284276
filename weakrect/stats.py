"""`weakrect stats`: rotational versus translational flow, before and after rectification.

Definitions (Bian et al., TPAMI 2021, Fig. 3). For a pair with relative pose (R, t) (``X1 = R X0 + t``)
and intrinsics K, and a pixel x0 of the first frame with depth d:

* full flow:          ``proj(K (R d inv(K) x0 + t)) - x0``
* rotational flow:    ``H x0 - x0`` with ``H = K R inv(K)`` (independent of depth)
* translational flow: full minus rotational (as vectors)

Per pair, the magnitudes (pixels) are averaged over randomly sampled first-frame pixels with valid
depth (seeded; ``num_samples=0`` takes every valid pixel). Dataset figures are means over pairs; the
histogram counts per-pair mean magnitudes, as the paper's figure does.

Three sources, detected automatically:

``raw_gt``
    raw sequences with ground-truth depth and poses (7-Scenes layout, TUM RGB-D, KITTI odometry
    poses file); pairs are adjacent key frames, one every ``every`` frames (the paper's "Original").
``dataset_gt``
    a weakrect dataset plus ``gt_root``: each stored pair's ground truth expressed in the rectified
    cameras, ``R' = R1 R_gt R0^T``, ``t' = R1 t_gt``, flows in the stored images with the stored K
    (the paper's "Rectified").
``matches``
    a weakrect dataset or raw sequences without ground truth: inlier correspondences and the
    estimated rotation (rotational ``H x0 - x0``, translational ``x1 - H x0``); for a dataset the
    rotation is re-estimated from the stored images, showing how much rotation is really left.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import click
import cv2
import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from . import shards, sources
from .errors import DatasetError, InputError
from .geometry import PoseConfig, estimate_pose, rotation_angle_deg, rotation_flow_split
from .matching import MatchingConfig, extract_features, match_pair

SOURCES = ("raw_gt", "dataset_gt", "matches")
DEFAULT_DEPTH_SCALE = {"7scenes": 1000.0, "tum": 5000.0, "kitti": 256.0}  # stored units per metre
TUM_MAX_DT = 0.02  # seconds, as TUM's associate.py


# ---------------------------------------------------------------------------------------------
# Flow definitions


def gt_flows(K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotational and translational flow vectors (N, 2) of pixels ``points`` (N, 2) with z-depth ``depth`` (N,).

    Points that end up behind the second camera are dropped (both outputs keep the same rows).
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
    return rot - p, full - rot


def sample_valid_pixels(valid: np.ndarray, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) integer pixel coordinates (x, y) of valid pixels: ``num_samples`` drawn without replacement, or all when 0."""
    ys, xs = np.nonzero(valid)
    if num_samples and len(xs) > num_samples:
        idx = np.sort(rng.choice(len(xs), size=num_samples, replace=False))
        xs, ys = xs[idx], ys[idx]
    return np.column_stack([xs, ys]).astype(np.float64)


# ---------------------------------------------------------------------------------------------
# Pose and depth formats


def read_tum_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """TUM RGB-D ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` -> (timestamps (N,), camera-to-world (N, 4, 4))."""
    rows = _numeric_rows(path, 8)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # scipy: scalar-last (x, y, z, w)
        T[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), T


def read_tum_list(path: str | os.PathLike) -> tuple[np.ndarray, list[str]]:
    """TUM ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` -> (timestamps, names)."""
    stamps, names = [], []
    for line in _lines(path):
        parts = line.split()
        if len(parts) < 2:
            raise InputError(f"{path}: expected 'timestamp filename', got {line!r}")
        try:
            stamps.append(float(parts[0]))
        except ValueError as exc:
            raise InputError(f"{path}: bad timestamp in {line!r}") from exc
        names.append(parts[1])
    return np.array(stamps, np.float64), names


def associate(stamps: np.ndarray, reference: np.ndarray, max_dt: float = TUM_MAX_DT) -> np.ndarray:
    """Index into ``reference`` of the nearest timestamp for each of ``stamps``; -1 when further than ``max_dt``."""
    stamps, reference = np.asarray(stamps, np.float64), np.asarray(reference, np.float64)
    if len(reference) == 0:
        return np.full(len(stamps), -1)
    order = np.argsort(reference)
    ref = reference[order]
    pos = np.clip(np.searchsorted(ref, stamps), 1, max(len(ref) - 1, 1))
    left = np.clip(pos - 1, 0, len(ref) - 1)
    right = np.clip(pos, 0, len(ref) - 1)
    pick = np.where(np.abs(ref[left] - stamps) <= np.abs(ref[right] - stamps), left, right)
    out = order[pick]
    out[np.abs(reference[out] - stamps) > max_dt] = -1
    return out


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """KITTI odometry poses file: one row-major 3x4 camera-to-world matrix (12 numbers) per line -> (N, 4, 4)."""
    rows = _numeric_rows(path, 12, exact=True)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def read_kitti_calib(path: str | os.PathLike, camera: str = "P2") -> np.ndarray:
    """K (3x3) from a KITTI odometry ``calib.txt`` projection matrix line (``P2: ...``)."""
    for line in _lines(path):
        key, _, rest = line.partition(":")
        if key.strip() == camera:
            P = np.array([float(v) for v in rest.split()], np.float64).reshape(3, 4)
            return P[:, :3].copy()
    raise InputError(f"{path}: no {camera} line")


def _lines(path: str | os.PathLike) -> list[str]:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc}") from exc
    return [s.strip() for s in text.splitlines() if s.strip() and not s.lstrip().startswith("#")]


def _numeric_rows(path: str | os.PathLike, n: int, exact: bool = False) -> np.ndarray:
    rows = []
    for line in _lines(path):
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError as exc:
            raise InputError(f"{path}: non-numeric line {line!r}") from exc
        if len(values) < n or (exact and len(values) != n):
            raise InputError(f"{path}: expected {n} numbers per line, got {len(values)} in {line!r}")
        rows.append(values[:n])
    return np.array(rows, np.float64).reshape(-1, n)


def read_depth(path: Path, scale: float) -> np.ndarray:
    """A uint16 depth PNG as metres (float64); 0 and 65535 become NaN (invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"cannot read depth map {path}")
    if raw.ndim == 3:
        raw = raw[..., 0]
    depth = raw.astype(np.float64) / float(scale)
    depth[(raw == 0) | (raw == 65535)] = np.nan
    return depth


@dataclass
class GTSequence:
    """A raw sequence with ground truth: frame names (relative to ``path``), their poses and depth maps."""

    name: str
    path: Path
    layout: str  # "7scenes" | "tum" | "kitti"
    K: np.ndarray
    frames: list[str]
    poses: list[np.ndarray]  # camera-to-world, one per frame
    depth_files: list[Path]
    depth_scale: float
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def index(self, frame: str) -> int:
        """Index of a frame by its name relative to the sequence folder (or its file name)."""
        if not self._index:
            for i, f in enumerate(self.frames):
                self._index.setdefault(f, i)
                self._index.setdefault(Path(f).name, i)
        if frame in self._index:
            return self._index[frame]
        if Path(frame).name in self._index:
            return self._index[Path(frame).name]
        raise DatasetError(f"frame {frame} is not in the ground truth of {self.path}")

    def depth(self, i: int) -> np.ndarray:
        return read_depth(self.depth_files[i], self.depth_scale)

    def relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of frame i to frame j: ``inv(T_wj) @ T_wi``."""
        T = np.linalg.inv(self.poses[j]) @ self.poses[i]
        return T[:3, :3], T[:3, 3]


def detect_layout(folder: Path) -> str | None:
    """Which ground-truth layout a folder holds: "tum", "kitti", "7scenes", or None."""
    if (folder / "groundtruth.txt").is_file() and (folder / "rgb.txt").is_file() and (folder / "depth.txt").is_file():
        return "tum"
    if (folder / "poses.txt").is_file():
        return "kitti"
    try:
        if any(p.name.endswith(".pose.txt") for p in folder.iterdir()):
            return "7scenes"
    except OSError:
        return None
    return None


def _intrinsics(folder: Path, intrinsics: np.ndarray | None) -> np.ndarray:
    if intrinsics is not None:
        return intrinsics
    cam = sources.find_intrinsics_file(folder, "frames")
    if cam is not None:
        return sources.load_intrinsics_file(cam)
    if (folder / "calib.txt").is_file():
        return sources.check_intrinsics(read_kitti_calib(folder / "calib.txt"), str(folder / "calib.txt"))
    raise InputError(f"{folder}: no intrinsics (cam.txt / camera-intrinsics.txt / calib.txt); pass --intrinsics")


def load_gt_sequence(folder: Path, name: str, depth_scale: float | None = None, intrinsics: np.ndarray | None = None) -> GTSequence:
    """Read the ground truth of one raw sequence folder; InputError when it has none or it is incomplete."""
    layout = detect_layout(folder)
    if layout is None:
        raise InputError(f"{folder}: no ground truth (7-Scenes *.pose.txt, TUM groundtruth.txt, KITTI poses.txt)")
    K = _intrinsics(folder, intrinsics)
    scale = float(depth_scale or DEFAULT_DEPTH_SCALE[layout])
    frames, poses, depths = [], [], []
    if layout == "7scenes":
        for f in sources._frame_names(folder):
            stem = f.rsplit(".color", 1)[0] if ".color" in f else Path(f).stem
            pose, depth = folder / f"{stem}.pose.txt", folder / f"{stem}.depth.png"
            if not (pose.is_file() and depth.is_file()):
                continue
            T = _numeric_rows(pose, 4)
            if T.shape != (4, 4):
                raise InputError(f"{pose}: expected a 4x4 camera-to-world matrix")
            if not np.all(np.isfinite(T)):
                continue  # 7-Scenes marks lost tracking with inf/nan
            frames.append(f), poses.append(T), depths.append(depth)
    elif layout == "tum":
        rgb_t, rgb_n = read_tum_list(folder / "rgb.txt")
        dep_t, dep_n = read_tum_list(folder / "depth.txt")
        gt_t, gt_T = read_tum_trajectory(folder / "groundtruth.txt")
        di, gi = associate(rgb_t, dep_t), associate(rgb_t, gt_t)
        for k in np.argsort(rgb_t, kind="stable"):
            if di[k] >= 0 and gi[k] >= 0:
                frames.append(rgb_n[k]), poses.append(gt_T[gi[k]]), depths.append(folder / dep_n[di[k]])
    else:  # kitti: frames sorted, one pose line per frame
        image_dir = next((folder / d for d in ("image_2", "image_0") if (folder / d).is_dir()), folder)
        names = sources._frame_names(image_dir)
        T = read_kitti_poses(folder / "poses.txt")
        if len(T) != len(names):
            raise InputError(f"{folder / 'poses.txt'}: {len(T)} poses for {len(names)} frames")
        for f, Ti in zip(names, T):
            stem = Path(f).stem
            cands = [folder / "depth" / f"{stem}.png", image_dir / f"{stem}.depth.png"]
            depth = next((c for c in cands if c.is_file()), None)
            if depth is None:
                continue
            rel = f if image_dir == folder else f"{image_dir.name}/{f}"
            frames.append(rel), poses.append(Ti), depths.append(depth)
    if len(frames) < 2:
        raise InputError(f"{folder}: fewer than two frames with both pose and depth ({layout} layout)")
    return GTSequence(name=name, path=folder, layout=layout, K=K, frames=frames, poses=poses, depth_files=depths, depth_scale=scale)


def find_gt_sequences(root: Path, depth_scale: float | None = None, intrinsics: np.ndarray | None = None) -> list[GTSequence]:
    """Every ground-truth sequence below ``root`` (named as CONVENTIONS.md names sequences)."""
    found = []
    for dirpath, dirnames, _ in os.walk(root, followlinks=True):
        dirnames[:] = sorted((d for d in dirnames if not d.startswith(".")), key=sources.natural_key)
        here = Path(dirpath)
        if detect_layout(here) is not None:
            name = root.name if here == root else here.relative_to(root).as_posix()
            found.append(load_gt_sequence(here, name, depth_scale, intrinsics))
            dirnames[:] = []  # a sequence's own subfolders (rgb/, depth/) are not sequences
    return found


# ---------------------------------------------------------------------------------------------
# Per-pair measurements


@dataclass
class PairStats:
    sequence: str
    frame0: str
    frame1: str
    rotation_deg: float
    translation_m: float | None
    rot_flow_px: float
    trans_flow_px: float
    num_points: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _pair_stats(seq: str, f0: str, f1: str, R, t, rot: np.ndarray, trans: np.ndarray, metric_t: bool) -> PairStats | None:
    if len(rot) == 0:
        return None
    return PairStats(seq, f0, f1, rotation_angle_deg(R), float(np.linalg.norm(t)) if metric_t else None,
                     float(np.linalg.norm(rot, axis=1).mean()), float(np.linalg.norm(trans, axis=1).mean()), int(len(rot)))


def _rng(seed: int, k: int) -> np.random.Generator:
    return np.random.default_rng([seed, k])


def raw_gt_pairs(seqs: list[GTSequence], every: int, num_samples: int, seed: int) -> Iterator[PairStats]:
    """The paper's "Original": adjacent key frames (one every ``every`` frames) with ground-truth pose and depth."""
    k = 0
    for s in seqs:
        keys = list(range(0, len(s.frames), every))
        for i, j in zip(keys[:-1], keys[1:]):
            R, t = s.relative(i, j)
            depth = s.depth(i)
            valid = np.isfinite(depth) & (depth > 0)
            pts = sample_valid_pixels(valid, num_samples, _rng(seed, k))
            d = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
            rot, trans = gt_flows(s.K, R, t, pts, d)
            k += 1
            ps = _pair_stats(s.name, s.frames[i], s.frames[j], R, t, rot, trans, True)
            if ps:
                yield ps


def _resolve_gt(cache: dict, gt_root: Path, name: str, depth_scale, intrinsics) -> GTSequence:
    if name in cache:
        return cache[name]
    # the sequence itself, or (TUM: frames in rgb/) the folder above it; RAW_ROOT itself when it bears the name
    cands = list(dict.fromkeys([gt_root / name, (gt_root / name).parent, gt_root / Path(name).name]))
    if gt_root.name == Path(name).name:
        cands.append(gt_root)
    for c in cands:
        if c.is_dir() and detect_layout(c) is not None:
            cache[name] = load_gt_sequence(c, name, depth_scale, intrinsics)
            return cache[name]
    # a dataset made from one sequence, measured against a root above it: the one folder ending in its name
    below = [Path(d) for d, _, _ in os.walk(gt_root, followlinks=True)
             if Path(d).as_posix().endswith("/" + name) and detect_layout(Path(d)) is not None]
    if len(below) == 1:
        cache[name] = load_gt_sequence(below[0], name, depth_scale, intrinsics)
        return cache[name]
    raise InputError(f"--gt-root {gt_root}: no ground truth for sequence {name!r} (looked in {', '.join(str(c) for c in cands)})")


def _dataset_refs(dataset: Path, max_pairs: int) -> Iterator[tuple[int, dict[str, Any]]]:
    open_path, h5 = None, None
    try:
        for k, (path, group) in enumerate(shards.iter_pair_refs(dataset)):
            if max_pairs and k >= max_pairs:
                break
            if path != open_path:
                if h5 is not None:
                    h5.close()
                try:
                    h5 = h5py.File(path, "r")
                except OSError as exc:
                    raise DatasetError(f"shard {path} is unreadable: {exc}") from exc
                open_path = path
            yield k, shards.read_pair(h5, group)
    finally:
        if h5 is not None:
            h5.close()


def dataset_gt_pairs(dataset: Path, gt_root: Path, num_samples: int, seed: int, max_pairs: int = 0,
                     depth_scale: float | None = None, intrinsics: np.ndarray | None = None) -> Iterator[PairStats]:
    """The paper's "Rectified": each stored pair's ground truth in the rectified cameras and stored images."""
    cache: dict[str, GTSequence] = {}
    for k, p in _dataset_refs(dataset, max_pairs):
        if "H0" not in p:
            raise DatasetError(f"{dataset}: pair {p['sequence']} {p['frame0']}-{p['frame1']} has no H0 (source -> stored homography)")
        s = _resolve_gt(cache, gt_root, p["sequence"], depth_scale, intrinsics)
        i, j = s.index(p["frame0"]), s.index(p["frame1"])
        R_gt, t_gt = s.relative(i, j)
        R0, R1, K, H0 = p["R0"], p["R1"], p["K"], p["H0"]
        Ks = p.get("K_source", s.K)
        R, t = R1 @ R_gt @ R0.T, R1 @ t_gt
        h, w = p["image0"].shape[:2]
        depth = s.depth(i)
        valid = np.isfinite(depth) & (depth > 0)
        src = sample_valid_pixels(valid, 0, _rng(seed, k))
        q = H0 @ np.vstack([src.T, np.ones(len(src))])
        q = (q[:2] / q[2:]).T
        inside = (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
        src, q = src[inside], q[inside]
        if num_samples and len(src) > num_samples:
            idx = np.sort(_rng(seed, k).choice(len(src), size=num_samples, replace=False))
            src, q = src[idx], q[idx]
        d = depth[src[:, 1].astype(int), src[:, 0].astype(int)]
        X0 = d[None, :] * (np.linalg.inv(Ks) @ np.vstack([src.T, np.ones(len(src))]))
        z = (R0 @ X0)[2]  # depth in the rectified camera 0
        rot, trans = gt_flows(K, R, t, q, z)
        ps = _pair_stats(p["sequence"], p["frame0"], p["frame1"], R, t, rot, trans, True)
        if ps:
            yield ps


def _match_one(img0: np.ndarray, img1: np.ndarray, K: np.ndarray, seq: str, f0: str, f1: str, seed: int,
               mcfg: MatchingConfig, pcfg: PoseConfig) -> PairStats | None:
    g0, g1 = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (img0, img1))
    a, b = extract_features(g0, mcfg), extract_features(g1, mcfg)
    m = match_pair(a, b, mcfg)
    if len(m) < 8:
        return None
    p0, p1 = a.points[m[:, 0]].astype(np.float64), b.points[m[:, 1]].astype(np.float64)
    pose = estimate_pose(p0, p1, K, (g0.shape[1], g0.shape[0]), pcfg, seed=seed)
    if pose is None or pose.num_inliers == 0:
        return None
    inl = pose.inlier_mask
    rot, trans = rotation_flow_split(p0[inl], p1[inl], K, pose.R)
    return _pair_stats(seq, f0, f1, pose.R, pose.t, rot, trans, False)


def dataset_match_pairs(dataset: Path, seed: int, max_pairs: int = 0) -> Iterator[PairStats]:
    """A dataset without ground truth: the rotation left, re-estimated from the stored images."""
    mcfg, pcfg = MatchingConfig(), PoseConfig()
    for k, p in _dataset_refs(dataset, max_pairs):
        ps = _match_one(p["image0"], p["image1"], p["K"], p["sequence"], p["frame0"], p["frame1"], seed + k, mcfg, pcfg)
        if ps:
            yield ps


def raw_match_pairs(root: Path, every: int, seed: int, max_pairs: int = 0, intrinsics: np.ndarray | None = None) -> Iterator[PairStats]:
    """Raw sequences without ground truth: adjacent key frames, matched."""
    mcfg, pcfg = MatchingConfig(), PoseConfig()
    k = 0
    for s in sources.discover_sequences(root, intrinsics):
        if s.kind != "frames":
            raise InputError(f"{s.path}: `weakrect stats` reads frame folders, not videos (preprocess the video first)")
        keys = s.frames[::every]
        for f0, f1 in zip(keys[:-1], keys[1:]):
            if max_pairs and k >= max_pairs:
                return
            im0, im1 = sources.read_frame(s.path / f0), sources.read_frame(s.path / f1)
            k += 1
            if im0 is None or im1 is None:
                continue
            ps = _match_one(im0, im1, s.K, s.name, f0, f1, seed + k, mcfg, pcfg)
            if ps:
                yield ps


# ---------------------------------------------------------------------------------------------
# Summary, figure, table


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarise(pairs: list[PairStats]) -> dict[str, Any]:
    return {
        "num_pairs": len(pairs),
        "rotation_deg_mean": _mean([p.rotation_deg for p in pairs]),
        "translation_m_mean": _mean([p.translation_m for p in pairs]),
        "rot_flow_px_mean": _mean([p.rot_flow_px for p in pairs]),
        "trans_flow_px_mean": _mean([p.trans_flow_px for p in pairs]),
    }


def histogram(pairs: list[PairStats], bins: int, max_flow: float | None) -> dict[str, Any]:
    rot = np.array([p.rot_flow_px for p in pairs], np.float64)
    trans = np.array([p.trans_flow_px for p in pairs], np.float64)
    top = max_flow or max(float(np.max(np.concatenate([rot, trans]))) * 1.05 if len(rot) else 1.0, 1e-6)
    edges = np.linspace(0.0, top, bins + 1)
    # values beyond the last edge go into the last bin, so counts always sum to num_pairs
    clip = lambda v: np.minimum(v, edges[-1])  # noqa: E731
    return {"bin_edges_px": edges.tolist(), "rot_flow": np.histogram(clip(rot), edges)[0].tolist(),
            "trans_flow": np.histogram(clip(trans), edges)[0].tolist()}


def compute_stats(source_path: str | os.PathLike, gt_root: str | os.PathLike | None = None, every: int = 10,
                  num_samples: int = 2000, seed: int = 0, depth_scale: float | None = None, bins: int = 30,
                  max_flow: float | None = None, max_pairs: int = 0, intrinsics: np.ndarray | None = None,
                  progress: Callable[[PairStats], None] | None = None) -> dict[str, Any]:
    """Detect the source kind, measure every pair, and return the ``stats.json`` content."""
    src = Path(source_path)
    if every < 1:
        raise InputError("--every must be >= 1")
    if num_samples < 0 or bins < 1 or max_pairs < 0:
        raise InputError("--num-samples and --max-pairs must be >= 0, --bins >= 1")
    if not src.exists():
        raise InputError(f"source {src} does not exist")
    is_dataset = (src / shards.MANIFEST).is_file()
    if gt_root is not None and not is_dataset:
        raise InputError(f"--gt-root applies to a weakrect dataset; {src} has no {shards.MANIFEST}")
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
            kind = "raw_gt"
            it = raw_gt_pairs(gts, every, num_samples, seed)
        else:
            kind = "matches"
            it = raw_match_pairs(src, every, seed, max_pairs, intrinsics)
    pairs: list[PairStats] = []
    for ps in it:
        if max_pairs and len(pairs) >= max_pairs:
            break
        pairs.append(ps)
        if progress:
            progress(ps)
    if not pairs:
        raise InputError(f"{src}: no pair could be measured")
    per_seq: dict[str, Any] = {}
    for name in dict.fromkeys(p.sequence for p in pairs):
        per_seq[name] = summarise([p for p in pairs if p.sequence == name])
    out = {"source": kind, "input": input_kind, "path": str(src), "gt_root": str(gt_root) if gt_root else None,
           **summarise(pairs), "histogram": histogram(pairs, bins, max_flow), "sequences": per_seq,
           "settings": {"every": every, "num_samples": num_samples, "seed": seed, "depth_scale": depth_scale,
                        "bins": bins, "max_flow": max_flow, "max_pairs": max_pairs},
           "pairs": [p.as_dict() for p in pairs]}
    return out


LABELS = {"raw_gt": "Original", "dataset_gt": "Rectified", "matches": "Matches"}
FIGSIZE, DPI = (8.0, 5.0), 100  # an 800 x 500 PNG


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)


def _title_part(s: dict[str, Any]) -> str:
    t = "" if s.get("translation_m_mean") is None else f", T={_fmt(s['translation_m_mean'], '.3f')} m"
    return f"{s.get('label') or LABELS.get(s['source'], s['source'])}: R={_fmt(s['rotation_deg_mean'])}\u00b0{t}"


def plot(stats: dict[str, Any], path: str | os.PathLike, compare: dict[str, Any] | None = None) -> Path:
    """Fig. 3 style: the two flow-magnitude distributions overlaid; mean R and T in the title."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    runs = [(stats, "-")] + ([(compare, "--")] if compare else [])
    for s, style in runs:
        h = s["histogram"]
        edges = np.asarray(h["bin_edges_px"], np.float64)
        label = s.get("label") or LABELS.get(s["source"], s["source"])
        for key, colour, what in (("rot_flow", "tab:red", "rotational"), ("trans_flow", "tab:blue", "translational")):
            counts = np.asarray(h[key], np.float64)
            mean = s["rot_flow_px_mean"] if key == "rot_flow" else s["trans_flow_px_mean"]
            ax.stairs(counts, edges, fill=style == "-", alpha=0.35 if style == "-" else 1.0, color=colour,
                      linestyle=style, linewidth=1.5, label=f"{label} {what} (mean {_fmt(mean, '.1f')} px)")
    ax.set_xlabel("mean flow magnitude per pair (px)")
    ax.set_ylabel("pairs")
    ax.set_title("   |   ".join(_title_part(s) for s, _ in runs), fontsize=10)
    ax.legend(fontsize=8)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.92, bottom=0.11)
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def table(stats: dict[str, Any], compare: dict[str, Any] | None = None) -> str:
    rows = [("", "pairs", "rot deg", "trans m", "rot flow px", "trans flow px")]

    def row(label: str, s: dict[str, Any]) -> tuple:
        return (label, str(s["num_pairs"]), _fmt(s["rotation_deg_mean"]), _fmt(s["translation_m_mean"], ".4f"),
                _fmt(s["rot_flow_px_mean"]), _fmt(s["trans_flow_px_mean"]))

    for name, s in stats["sequences"].items():
        rows.append(row(name, s))
    rows.append(row(f"total ({stats['source']})", stats))
    if compare:
        rows.append(row(f"compare ({compare['source']})", compare))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) if c == 0 else v.rjust(w) for c, (v, w) in enumerate(zip(r, widths))) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def run_stats(source_path, out_dir, compare_path=None, label: str | None = None, **kwargs) -> dict[str, Any]:
    """Compute, then write ``stats.json`` and ``stats.png`` in ``out_dir``; returns the stats."""
    compare = None
    if compare_path:
        try:
            compare = json.loads(Path(compare_path).read_text())
            compare["histogram"]["bin_edges_px"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"--compare {compare_path}: not a weakrect stats.json ({exc})") from exc
    stats = compute_stats(source_path, **kwargs)
    if label:
        stats["label"] = label
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "stats.json.partial"
    tmp.write_text(json.dumps(stats, indent=2) + "\n")
    os.replace(tmp, out / "stats.json")
    plot(stats, out / "stats.png", compare)
    return stats | {"_compare": compare}


def _stats(source, out, gt_root, every, depth_scale, num_samples, seed, bins, max_flow, max_pairs, intrinsics, compare, label):
    K = sources.parse_intrinsics_option(intrinsics) if intrinsics else None
    result = run_stats(source, out, compare_path=compare, label=label, gt_root=gt_root, every=every,
                       num_samples=num_samples, seed=seed, depth_scale=depth_scale, bins=bins,
                       max_flow=max_flow, max_pairs=max_pairs, intrinsics=K)
    cmp = result.pop("_compare")
    click.echo(table(result, cmp))
    click.echo(f"wrote {Path(out) / 'stats.json'} and {Path(out) / 'stats.png'}")


stats_command = click.command("stats", context_settings={"show_default": True})(
    click.argument("source", type=click.Path(path_type=str))(
    click.option("--out", required=True, type=click.Path(path_type=str), help="Folder for stats.json and stats.png.")(
    click.option("--gt-root", type=click.Path(path_type=str), default=None,
                 help="Raw sequences with ground truth of a weakrect dataset SOURCE: measure the rectified ground truth.")(
    click.option("--every", default=10, help="Raw sources: key frame every N frames; pairs are adjacent key frames.")(
    click.option("--depth-scale", type=float, default=None,
                 help="Depth PNG units per metre (default: 1000 for 7-Scenes, 5000 for TUM, 256 for KITTI).")(
    click.option("--num-samples", default=2000, help="Random valid-depth pixels per pair (0 = all).")(
    click.option("--seed", default=0, help="Seed of the pixel sampling.")(
    click.option("--bins", default=30, help="Histogram bins.")(
    click.option("--max-flow", type=float, default=None, help="Histogram upper edge in px (default: from the data).")(
    click.option("--max-pairs", default=0, help="Measure at most N pairs (0 = all).")(
    click.option("--intrinsics", default=None, help="fx,fy,cx,cy or a 3x3 file for raw sequences (default: each sequence's file).")(
    click.option("--compare", type=click.Path(path_type=str), default=None,
                 help="Another run's stats.json to overlay in the figure and the table.")(
    click.option("--label", default=None, help="Name of this run in the figure (default: from the source kind).")(
        _stats))))))))))))))
stats_command.help = """Rotational vs translational flow of SOURCE's pairs (the paper's Fig. 3), into OUT.

\b
SOURCE is detected:
  raw sequences with ground truth (7-Scenes, TUM RGB-D, KITTI poses.txt): adjacent key frames
  a weakrect dataset with --gt-root: the ground truth left in the rectified cameras
  a dataset or raw sequences without ground truth: matched inliers, re-estimated rotation
Writes OUT/stats.json, OUT/stats.png and prints a table."""
