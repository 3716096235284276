"""Camera intrinsics: the per-sequence file (CONVENTIONS.md), the ``--intrinsics`` and
``--distortion`` options, KITTI's ``calib.txt``, and the check every K passes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

INTRINSICS_NAMES = ("cam.txt", "camera-intrinsics.txt")


def find_intrinsics_file(seq_path: Path, kind: str) -> Path | None:
    """The sequence's intrinsics file per CONVENTIONS.md, or None."""
    folder = seq_path if kind == "frames" else seq_path.parent
    candidates = []
    if kind == "video":
        candidates.append(seq_path.with_name(seq_path.stem + ".cam.txt"))
    candidates += [folder / n for n in INTRINSICS_NAMES]
    return next((c for c in candidates if c.is_file()), None)


def conflicting_intrinsics_files(seq_path: Path, kind: str) -> list[Path]:
    """The sequence folder's intrinsics files (``cam.txt`` and ``camera-intrinsics.txt``) when both
    exist and give different matrices (empty otherwise): :func:`find_intrinsics_file` would take the
    first silently, and two calibrations in one folder are a mistake to be told about."""
    folder = seq_path if kind == "frames" else seq_path.parent
    files = [folder / n for n in INTRINSICS_NAMES if (folder / n).is_file()]
    if len(files) < 2:
        return []
    first, *others = (load_intrinsics_file(f) for f in files)
    return files if any(not np.allclose(first, K, rtol=1e-9, atol=1e-9) for K in others) else []


def kitti_calib_for(seq_path: Path) -> tuple[Path, str] | None:
    """A KITTI odometry camera folder's calibration: for frames in ``image_N/`` beside a
    ``calib.txt``, that file and its projection line ``PN`` (whose left 3x3 is the camera's K);
    None for any other folder."""
    name = seq_path.name
    calib = seq_path.parent / "calib.txt"
    if len(name) == 7 and name.startswith("image_") and name[-1] in "0123" and calib.is_file():
        return calib, f"P{name[-1]}"
    return None


def load_intrinsics_file(path: Path) -> np.ndarray:
    """A 3x3 K from a whitespace-separated text file, or the top-left 3x3 of a 4x4 whose last row and
    column are (0, 0, 0, 1) (ScanNet's ``intrinsic/intrinsic_color.txt``); InputError naming the file
    otherwise."""
    try:
        values = np.array([float(v) for v in Path(path).read_text(encoding="utf-8-sig").split()], dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(f"intrinsics file {path}: cannot read numbers ({exc})") from exc
    if values.size == 16:
        M = values.reshape(4, 4)
        if not (np.allclose(M[3], [0, 0, 0, 1]) and np.allclose(M[:3, 3], 0)):
            raise InputError(f"intrinsics file {path}: a 4x4 matrix whose last row and column are not (0, 0, 0, 1)")
        return check_intrinsics(M[:3, :3], str(path))
    if values.size != 9:
        raise InputError(
            f"intrinsics file {path}: expected a 3x3 matrix (9 numbers) or ScanNet's 4x4 (16), found {values.size}"
        )
    return check_intrinsics(values.reshape(3, 3), str(path))


def check_intrinsics(K: np.ndarray, origin: str) -> np.ndarray:
    """Validate a pinhole K: finite, positive focal lengths, last row (0, 0, 1)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"intrinsics from {origin}: not a finite 3x3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"intrinsics from {origin}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


# A principal point this far from the frames' centre (a share of the width or height) is suspect;
# one that far off which lies within FITS_OTHER_SIZE of another size's centre is that size's K.
OFF_CENTRE = 0.10
FITS_OTHER_SIZE = 0.03
_OTHER_SCALES = (0.25, 1 / 3, 0.5, 2 / 3, 1.5, 2.0, 3.0, 4.0)


def off_centre(K: np.ndarray, size: tuple[int, int]) -> float:
    """How far K's principal point lies from the centre of frames of ``size`` (width, height), as the
    larger share of the width or height (0 at the centre, 0.5 at an edge)."""
    w, h = size
    return max(abs(K[0, 2] - (w - 1) / 2) / w, abs(K[1, 2] - (h - 1) / 2) / h)


def principal_point_outside(K: np.ndarray, size: tuple[int, int]) -> str | None:
    """What is wrong with K for frames of ``size`` (width, height) when it is a K for another image
    size, which would give every pair the wrong geometry: its principal point lies outside the frames
    (a phone's full-resolution calibration for downsized frames, say), or far from their centre
    (more than ``OFF_CENTRE``) and at the centre of the frames turned by 90 deg (a calibration of a
    phone's upright frames for a video decoded as the sensor wrote it) or of a scaled size (a
    calibration at half the size, say). None otherwise (:func:`off_centre` tells how far off)."""
    w, h = size
    if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
        return f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) outside the {w}x{h} frames"
    if off_centre(K, size) <= OFF_CENTRE:
        return None
    others = [((h, w), "the frames turned by 90 deg")] + [
        ((round(w * s), round(h * s)), f"{s:.3g} times their size") for s in _OTHER_SCALES
    ]
    for (ow, oh), what in others:
        if off_centre(K, (ow, oh)) <= FITS_OTHER_SIZE:
            return (
                f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) {100 * off_centre(K, size):.0f} % from the centre "
                f"of the {w}x{h} frames, at the centre of {ow}x{oh} ones ({what})"
            )
    return None


SCALE_K_HINT = (
    "scale K to the frames' size (fx, cx by the width ratio, fy, cy by the height ratio); a video is "
    "decoded as its camera wrote it, not turned by its rotation metadata, so its K is that of those frames"
)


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


def read_kitti_calib(path: str | Path, camera: str = "P2") -> np.ndarray:
    """K (3x3) from a KITTI odometry ``calib.txt`` projection matrix line (``P2: ...``)."""
    try:
        lines = Path(path).read_text(encoding="utf-8-sig").splitlines()
    except (OSError, ValueError) as exc:  # ValueError: not text (UnicodeDecodeError)
        raise InputError(f"cannot read {path}: {exc}") from exc
    for line in lines:
        key, _, rest = line.partition(":")
        if key.strip() == camera:
            try:
                P = np.array([float(v) for v in rest.split()], np.float64).reshape(3, 4)
            except ValueError as exc:
                raise InputError(f"{path}: {camera} is not 12 numbers") from exc
            return check_intrinsics(P[:, :3].copy(), str(path))
    raise InputError(f"{path}: no {camera} line")
