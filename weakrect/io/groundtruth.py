"""Ground truth of raw sequences: camera poses and depth maps in the 7-Scenes, TUM RGB-D and KITTI
odometry layouts, and the colour/depth frame pairs that evaluation reads.

Poses are camera-to-world 4x4; the relative pose of frame i to frame j is ``inv(T_wj) @ T_wi``
(CONVENTIONS.md, ``weakrect.geometry.relative_pose``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatasetError, InputError
from ..geometry import relative_pose
from .depth import StackedDepth, read_depth, stacked_depth_count
from .frames import frame_names
from .intrinsics import find_intrinsics_file, kitti_calib_for, load_intrinsics_file, read_kitti_calib
from .sequences import sequence_name, walk_folders

DEFAULT_DEPTH_SCALE = {"7scenes": 1000.0, "tum": 5000.0, "kitti": 256.0}  # stored units per metre
TUM_MAX_DT = 0.02  # seconds, as TUM's associate.py


def frame_stem(name: str) -> str:
    """The stem shared by a frame's colour, depth and pose files: ``frame-000010`` of
    ``frame-000010.color.jpg`` (7-Scenes), or the file's stem."""
    return name.rsplit(".color", 1)[0] if ".color" in name else Path(name).stem


def colour_depth_frames(folder: str | os.PathLike) -> list[tuple[str, Path | StackedDepth]]:
    """:func:`colour_frames_and_depth`'s frames with depth alone."""
    return colour_frames_and_depth(folder)[0]


def colour_frames_and_depth(
    folder: str | os.PathLike,
) -> tuple[list[tuple[str, Path | StackedDepth]], list[str]]:
    """``(colour frame, depth map)`` of every frame with depth: the 7-Scenes layout (``*.color.jpg``
    beside ``*.depth.png``); ``color/`` (or a KITTI sequence's ``image_2/``, else ``image_0/``) and
    ``depth/`` folders matched by stem (depth ``.png``, or ``.npy`` in metres); or SC-SfMLearner's
    NYUv2 test, ``color/`` beside one ``depth.npy`` of (frames, height, width) metres in the colour
    frames' sorted order. Colour frames are named relative to ``folder``, in natural order; the second
    list names the layout's colour frames that have no depth map.

    InputError when a stacked ``depth.npy`` holds another number of maps than ``color/`` has frames,
    or when the frames' names sort differently in natural and in plain order (which of the two the
    stack follows cannot be told)."""
    folder = Path(folder)
    colour = next((d for d in ("color", *KITTI_IMAGE_DIRS) if (folder / d).is_dir()), None)
    if colour is not None and (folder / "depth").is_dir():
        depths = {p.stem: p for p in (folder / "depth").iterdir() if p.suffix.lower() in (".png", ".npy")}
        names = frame_names(folder / colour)
        return (
            [(f"{colour}/{f}", depths[Path(f).stem]) for f in names if Path(f).stem in depths],
            [f"{colour}/{f}" for f in names if Path(f).stem not in depths],
        )
    if (folder / "color").is_dir() and (folder / "depth.npy").is_file():
        stack, names = folder / "depth.npy", frame_names(folder / "color")
        count = stacked_depth_count(stack)
        if count != len(names):
            raise InputError(f"{stack} holds {count} depth maps, but {folder / 'color'} has {len(names)} frames")
        if names != sorted(names):
            raise InputError(
                f"the frames of {folder / 'color'} sort differently by number and by name (e.g. {names[0]}), so "
                f"which frame each map of {stack} belongs to is ambiguous; name them with zero-padded numbers"
            )
        return [(f"color/{f}", StackedDepth(stack, i)) for i, f in enumerate(names)], []
    out, without = [], []
    for f in frame_names(folder):
        depth = folder / f"{frame_stem(f)}.depth.png"
        if depth.is_file():
            out.append((f, depth))
        elif colour is None and (folder / f).is_file():
            without.append(f)
    return out, without


def frame_pose(folder: str | os.PathLike, frame: str) -> np.ndarray:
    """The 4x4 camera-to-world pose of a 7-Scenes-layout frame (``<stem>.pose.txt`` beside it)."""
    path = Path(folder) / f"{frame_stem(frame)}.pose.txt"
    T = _numeric_rows(path, 4)
    if T.shape != (4, 4):
        raise InputError(f"{path}: expected a 4x4 camera-to-world matrix")
    return T


def frame_relative_pose(folder: str | os.PathLike, frame0: str, frame1: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth (R, t) of a pair of 7-Scenes-layout frames: ``X1 = R @ X0 + t``."""
    return relative_pose(frame_pose(folder, frame0), frame_pose(folder, frame1))


def read_tum_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """TUM RGB-D ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw`` lines) as timestamps (N,) and
    camera-to-world poses (N, 4, 4)."""
    rows = _numeric_rows(path, 8)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        from scipy.spatial.transform import Rotation  # here: scipy's import is 0.2 s of every CLI start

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


def _lines(path: str | os.PathLike) -> list[str]:
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # a byte-order mark (Notepad's) is not a number
    except (OSError, ValueError) as exc:  # ValueError: not text (UnicodeDecodeError)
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


@dataclass
class GTSequence:
    """A raw sequence with ground truth, as ``preprocess`` sees it: every colour frame of its frame folder
    ``frame_dir`` (in natural order, the order key frames are taken in; named relative to ``frame_dir``,
    as a dataset's pairs name them), with each frame's pose and depth map where it has them (None where
    not: a TUM motion-capture dropout, a 7-Scenes lost-tracking pose, a frame without a depth map).
    ``path`` is the folder holding the ground truth (``frame_dir`` itself for 7-Scenes, the folder
    above ``rgb/`` or ``image_N/`` for TUM and KITTI)."""

    name: str
    path: Path
    layout: str  # "7scenes" | "tum" | "kitti"
    K: np.ndarray | None  # None only when loaded with require_intrinsics=False and none was found
    frames: list[str]
    poses: list[np.ndarray | None]  # camera-to-world, one per frame
    depth_files: list[Path | StackedDepth | None]
    depth_scale: float
    frame_dir: Path | None = None  # None: ``path``
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.frame_dir is None:
            self.frame_dir = self.path

    def find(self, frame: str) -> int | None:
        """Index of a frame by its name relative to the frame folder (or its file name); None if absent."""
        if not self._index:
            for i, f in enumerate(self.frames):
                self._index.setdefault(f, i)
                self._index.setdefault(Path(f).name, i)
        return self._index.get(frame, self._index.get(Path(frame).name))

    def index(self, frame: str) -> int:
        """Index of a frame by its name relative to the frame folder (or its file name)."""
        i = self.find(frame)
        if i is None:
            raise DatasetError(f"frame {frame} is not in the ground truth of {self.path}")
        return i

    def missing(self, i: int, j: int) -> str | None:
        """Why the pair of frames i, j cannot be measured (``NO_POSE``: a frame has no pose; ``NO_DEPTH``:
        frame i has no depth map), or None when it can."""
        if self.poses[i] is None or self.poses[j] is None:
            return NO_POSE
        if self.depth_files[i] is None:
            return NO_DEPTH
        return None

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame i in metres (H, W), NaN where invalid."""
        if self.depth_files[i] is None:
            raise DatasetError(f"frame {self.frames[i]} of {self.path} has no depth map")
        return read_depth(self.depth_files[i], self.depth_scale)

    def relative(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of frame i to frame j: ``inv(T_wj) @ T_wi``."""
        if self.poses[i] is None or self.poses[j] is None:
            raise DatasetError(f"{self.path}: frame {self.frames[i]} or {self.frames[j]} has no ground-truth pose")
        return relative_pose(self.poses[i], self.poses[j])


NO_POSE = "no_pose"  # a frame of the pair has no ground-truth pose
NO_DEPTH = "no_depth"  # the pair's first frame has no depth map
KITTI_IMAGE_DIRS = ("image_2", "image_0")  # colour left first, else grey left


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


def frame_folders(folder: Path, layout: str) -> list[Path]:
    """The folders that may hold the colour frames of a ground-truth folder, the default first: the
    folder itself or its ``color/`` (7-Scenes layout, as ``colour_depth_frames`` reads it), the folder of
    ``rgb.txt``'s frames (TUM, ``rgb/``), ``image_2/`` or ``image_0/`` (KITTI)."""
    if layout == "tum":
        parents = [Path(n).parent for n in read_tum_list(folder / "rgb.txt")[1]]
        counts = {p: parents.count(p) for p in dict.fromkeys(parents)}
        return [folder / p for p in sorted(counts, key=lambda p: -counts[p])] or [folder / "rgb"]
    if layout == "kitti":
        return [folder / d for d in KITTI_IMAGE_DIRS if (folder / d).is_dir()] or [folder]
    if (folder / "color").is_dir() and ((folder / "depth").is_dir() or (folder / "depth.npy").is_file()):
        return [folder / "color"]
    return [folder]


def _intrinsics(folder: Path, frame_dir: Path, intrinsics: np.ndarray | None, required: bool) -> np.ndarray | None:
    """K of a ground-truth sequence: ``intrinsics`` when given, else what ``preprocess`` reads for the
    frame folder (its ``cam.txt`` / ``camera-intrinsics.txt``; a KITTI ``image_N/`` folder's line ``PN``
    of the ``calib.txt`` beside it), else the ground-truth folder's own file (``cam.txt``, or ``calib.txt``'s
    P2 line for frames beside it)."""
    if intrinsics is not None:
        return intrinsics
    cam = find_intrinsics_file(frame_dir, "frames")
    if cam is not None:
        return load_intrinsics_file(cam)
    kitti = kitti_calib_for(frame_dir)
    if kitti is not None:
        return read_kitti_calib(*kitti)
    cam = find_intrinsics_file(folder, "frames")
    if cam is not None:
        return load_intrinsics_file(cam)
    if frame_dir == folder and (folder / "calib.txt").is_file():
        return read_kitti_calib(folder / "calib.txt")
    if not required:
        return None
    raise InputError(
        f"{folder}: no intrinsics (cam.txt / camera-intrinsics.txt in {frame_dir}, or a KITTI calib.txt); "
        "pass --intrinsics"
    )


def load_gt_sequence(
    folder: Path,
    name: str,
    depth_scale: float | None = None,
    intrinsics: np.ndarray | None = None,
    frame_dir: Path | None = None,
    require_intrinsics: bool = True,
) -> GTSequence:
    """Read the ground truth of one raw sequence folder; InputError when it has none or it is incomplete.

    ``frame_dir`` picks the frame folder among :func:`frame_folders` (a KITTI sequence's ``image_0/``
    beside its ``image_2/``); by default the first. With ``require_intrinsics=False`` a sequence without
    intrinsics loads with ``K`` None (a dataset's pairs carry their source K)."""
    layout = detect_layout(folder)
    if layout is None:
        raise InputError(f"{folder}: no ground truth (7-Scenes *.pose.txt, TUM groundtruth.txt, KITTI poses.txt)")
    allowed = frame_folders(folder, layout)
    if frame_dir is None:
        frame_dir = allowed[0]
    elif frame_dir not in allowed:
        raise InputError(
            f"{frame_dir}: not a frame folder of the {layout} ground truth in {folder} "
            f"({', '.join(str(p) for p in allowed)})"
        )
    K = _intrinsics(folder, frame_dir, intrinsics, require_intrinsics)
    scale = float(depth_scale or DEFAULT_DEPTH_SCALE[layout])
    frames = frame_names(frame_dir) if frame_dir.is_dir() else []
    # each frame's ground truth, keyed by its path relative to the ground-truth folder
    prefix = "" if frame_dir == folder else frame_dir.relative_to(folder).as_posix() + "/"
    poses: dict[str, np.ndarray] = {}
    depths: dict[str, Path | StackedDepth] = {}
    if layout == "7scenes":
        depths = dict(colour_depth_frames(folder))
        for f in frames:
            pose = folder / f"{frame_stem(prefix + f)}.pose.txt"
            if not pose.is_file():
                continue
            T = _numeric_rows(pose, 4)
            if T.shape != (4, 4):
                raise InputError(f"{pose}: expected a 4x4 camera-to-world matrix")
            if np.all(np.isfinite(T)):  # 7-Scenes marks lost tracking with inf/nan
                poses[prefix + f] = T
    elif layout == "tum":
        rgb_t, rgb_n = read_tum_list(folder / "rgb.txt")
        dep_t, dep_n = read_tum_list(folder / "depth.txt")
        gt_t, gt_T = read_tum_trajectory(folder / "groundtruth.txt")
        di, gi = associate(rgb_t, dep_t), associate(rgb_t, gt_t)
        for k, n in enumerate(rgb_n):
            key = Path(n).as_posix()
            if gi[k] >= 0:
                poses.setdefault(key, gt_T[gi[k]])
            if di[k] >= 0:
                depths.setdefault(key, folder / dep_n[di[k]])
    else:  # kitti: frames sorted, one pose line per frame
        T = read_kitti_poses(folder / "poses.txt")
        if len(T) != len(frames):
            raise InputError(f"{folder / 'poses.txt'}: {len(T)} poses for {len(frames)} frames")
        for f, Ti in zip(frames, T):
            poses[prefix + f] = Ti
            stem = Path(f).stem
            cands = [folder / "depth" / f"{stem}.png", frame_dir / f"{stem}.depth.png"]
            depth = next((c for c in cands if c.is_file()), None)
            if depth is not None:
                depths[prefix + f] = depth
    pose_list = [poses.get(prefix + f) for f in frames]
    depth_list = [depths.get(prefix + f) for f in frames]
    if sum(p is not None and d is not None for p, d in zip(pose_list, depth_list)) < 2:
        raise InputError(f"{folder}: fewer than two frames with both pose and depth ({layout} layout)")
    return GTSequence(
        name=name,
        path=folder,
        layout=layout,
        K=K,
        frames=frames,
        poses=pose_list,
        depth_files=depth_list,
        depth_scale=scale,
        frame_dir=frame_dir,
    )


def find_gt_sequences(
    root: Path, depth_scale: float | None = None, intrinsics: np.ndarray | None = None
) -> list[GTSequence]:
    """Every ground-truth sequence below ``root``, named as CONVENTIONS.md names the sequence of its
    frame folder (``preprocess``'s name for it: ``seq/rgb`` for TUM, ``00/image_2`` for KITTI)."""
    found = []
    for here, _ in walk_folders(root, prune=lambda folder: detect_layout(folder) is not None):
        layout = detect_layout(here)
        if layout is not None:  # a sequence's own subfolders (rgb/, depth/) are not sequences
            frame_dir = frame_folders(here, layout)[0]
            found.append(load_gt_sequence(here, sequence_name(frame_dir, root), depth_scale, intrinsics, frame_dir))
    return found
