"""Input sequences: discovery, frame selection, intrinsics, frame and video decoding.

A sequence is a folder of frames (jpg/png, natural sort order) or one video file (mp4/avi/mov/
mkv/m4v). A root may hold many sequences, nested; a sequence's name is its path relative to the
root with ``/`` separators, or its own name when the input is itself one sequence
(CONVENTIONS.md). Depth maps, pose files and other non-colour files are never frames.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

FRAME_EXTS = {".jpg", ".jpeg", ".png"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".m4v"}
INTRINSICS_NAMES = ("cam.txt", "camera-intrinsics.txt")
# Non-colour images that sit beside frames in common RGB-D layouts (7-Scenes, TUM, ScanNet, ...).
_NON_COLOUR = re.compile(r"(^|[._-])(depth|disp|disparity|mask|normal|normals|seg|label|labels|conf|confidence|ir)([._-]|\d|$)", re.I)
_NON_COLOUR_DIRS = re.compile(r"^(depth|depths|depth_.*|disp|disparity|mask|masks|normal|normals|seg|label|labels|ir|confidence)$", re.I)


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def is_frame_file(path: Path) -> bool:
    """Whether a file is a colour frame: an image that is not a depth map, mask or similar."""
    return path.suffix.lower() in FRAME_EXTS and not _NON_COLOUR.search(path.stem)


def is_video_file(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_EXTS


@dataclass
class Sequence:
    """One input sequence, validated: where it is, its frames, and its camera."""

    name: str
    path: Path  # frame folder or video file
    kind: str  # "frames" | "video"
    K: np.ndarray  # 3x3 pinhole of the source frames, px
    intrinsics_source: str
    frames: list[str] = field(default_factory=list)  # frame file names (folders only)
    distortion: np.ndarray | None = None


def find_intrinsics_file(seq_path: Path, kind: str) -> Path | None:
    """The sequence's intrinsics file per CONVENTIONS.md, or None."""
    folder = seq_path if kind == "frames" else seq_path.parent
    candidates = []
    if kind == "video":
        candidates.append(seq_path.with_name(seq_path.stem + ".cam.txt"))
    candidates += [folder / n for n in INTRINSICS_NAMES]
    return next((c for c in candidates if c.is_file()), None)


def load_intrinsics_file(path: Path) -> np.ndarray:
    """A 3x3 K from a whitespace-separated text file; InputError naming the file otherwise."""
    try:
        values = np.array([float(v) for v in Path(path).read_text().split()], dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(f"intrinsics file {path}: cannot read numbers ({exc})") from exc
    if values.size != 9:
        raise InputError(f"intrinsics file {path}: expected a 3x3 matrix (9 numbers), found {values.size}")
    return check_intrinsics(values.reshape(3, 3), str(path))


def check_intrinsics(K: np.ndarray, origin: str) -> np.ndarray:
    """Validate a pinhole K: finite, positive focal lengths, last row (0, 0, 1)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"intrinsics from {origin}: not a finite 3x3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"intrinsics from {origin}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def parse_intrinsics_option(value: str) -> np.ndarray:
    """``fx,fy,cx,cy`` or a path to a 3x3 file (the ``--intrinsics`` option)."""
    parts = value.split(",")
    if len(parts) == 4:
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError as exc:
            raise InputError(f"--intrinsics {value!r}: expected fx,fy,cx,cy or a file") from exc
        return check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), "--intrinsics")
    path = Path(value)
    if not path.is_file():
        raise InputError(f"--intrinsics {value!r}: neither fx,fy,cx,cy nor an existing file")
    return load_intrinsics_file(path)


def parse_distortion_option(value: str) -> np.ndarray:
    """``k1,k2,p1,p2[,k3]`` (OpenCV's model) for ``--distortion``."""
    try:
        coeffs = np.array([float(p) for p in value.split(",")], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"--distortion {value!r}: expected k1,k2,p1,p2[,k3]") from exc
    if coeffs.size not in (4, 5) or not np.all(np.isfinite(coeffs)):
        raise InputError(f"--distortion {value!r}: expected 4 or 5 numbers k1,k2,p1,p2[,k3]")
    return coeffs


def _frame_names(folder: Path) -> list[str]:
    try:
        entries = [p for p in folder.iterdir() if p.is_file() and is_frame_file(p)]
    except OSError as exc:
        raise InputError(f"cannot list {folder}: {exc}") from exc
    return sorted((p.name for p in entries), key=natural_key)


def _walk(root: Path) -> list[tuple[Path, str]]:
    """(path, kind) of every sequence below root, frame folders and video files, sorted."""
    found: list[tuple[Path, str]] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        dirnames[:] = sorted((d for d in dirnames if not d.startswith(".") and not _NON_COLOUR_DIRS.match(d)), key=natural_key)
        here = Path(dirpath)
        if any(is_frame_file(here / f) for f in filenames):
            found.append((here, "frames"))
        found += [(here / f, "video") for f in sorted(filenames, key=natural_key) if is_video_file(here / f)]
    return found


def discover_sequences(
    input_path: str | os.PathLike, intrinsics: np.ndarray | None = None, distortion: np.ndarray | None = None,
) -> list[Sequence]:
    """Find and validate every sequence below ``input_path`` before any work starts.

    Raises InputError when the input is missing or holds no sequence, and one InputError naming
    every sequence that has no intrinsics, with how to supply them.
    """
    root = Path(input_path)
    if not root.exists():
        raise InputError(f"input {root} does not exist")
    if root.is_file():
        if not is_video_file(root):
            raise InputError(f"input {root} is a file but not a video ({', '.join(sorted(VIDEO_EXTS))})")
        found, base = [(root, "video")], None
    else:
        found = _walk(root)
        base = root
    if not found:
        raise InputError(f"no sequences in {root}: no frame images ({', '.join(sorted(FRAME_EXTS))}) or videos found")
    sequences, missing = [], []
    for path, kind in found:
        if base is None or path == base:
            name = path.name
        else:
            name = path.relative_to(base).as_posix()
        if intrinsics is not None:
            K, origin = intrinsics, "--intrinsics"
        else:
            cam = find_intrinsics_file(path, kind)
            if cam is None:
                missing.append(path)
                continue
            K, origin = load_intrinsics_file(cam), str(cam)
        frames = _frame_names(path) if kind == "frames" else []
        sequences.append(Sequence(name=name, path=path, kind=kind, K=K, intrinsics_source=origin,
                                  frames=frames, distortion=distortion))
    if missing:
        listed = "\n  ".join(str(p) for p in missing)
        raise InputError(
            f"{len(missing)} sequence(s) have no intrinsics:\n  {listed}\n"
            f"put a 3x3 K in cam.txt or camera-intrinsics.txt in each sequence folder "
            f"(for a video: <video stem>.cam.txt beside it), or pass --intrinsics fx,fy,cx,cy or --intrinsics FILE"
        )
    return sequences


def image_size_from_header(path: Path) -> tuple[int, int] | None:
    """(width, height) read from a PNG or JPEG header without decoding; None if unreadable."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] != b"\xff\xd8":
                return None
            f.seek(2)
            while True:
                marker = f.read(2)
                if len(marker) < 2 or marker[0] != 0xFF:
                    return None
                while marker[1] == 0xFF:  # fill bytes
                    marker = marker[1:] + f.read(1)
                code = marker[1]
                if code in (0xD8, 0x01) or 0xD0 <= code <= 0xD7:
                    continue
                length_bytes = f.read(2)
                if len(length_bytes) < 2:
                    return None
                length = struct.unpack(">H", length_bytes)[0]
                if code in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                    data = f.read(5)
                    if len(data) < 5:
                        return None
                    h, w = struct.unpack(">HH", data[1:5])
                    return int(w), int(h)
                f.seek(length - 2, os.SEEK_CUR)
    except OSError:
        return None


def read_frame(path: Path) -> np.ndarray | None:
    """Decode a frame as uint8 RGB (H, W, 3); grayscale becomes RGB. None when corrupt or empty."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        return None
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def video_frame_name(index: int) -> str:
    """Frame name of a video frame: its zero-based index, six digits."""
    return f"{index:06d}"


def iter_video_frames(path: Path, every: int):
    """Stream ``(index, rgb)`` for every ``every``-th frame of a video, one frame in memory at a time.

    Frames in between are grabbed without decoding to colour. Raises InputError if the file
    cannot be opened as a video.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"video {path}: cannot be opened or decoded")
    index = 0
    try:
        while True:
            if index % every == 0:
                ok, frame = cap.read()
                if not ok:
                    break
                yield index, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
            elif not cap.grab():
                break
            index += 1
    finally:
        cap.release()
