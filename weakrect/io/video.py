"""Video input: streamed decoding of every ``every``-th frame, frame names, a video's fingerprint, the
lossless key-frame cache a preprocess run reads its video key frames from, and the small record of a
video's key frames and frame count that lets a rerun skip decoding it."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from . import atomic
from .frames import check_frame_size

# what OpenCV's FFmpeg backend decodes that phones, cameras and screen recorders write
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".3gp", ".webm", ".mts", ".m2ts", ".mpg", ".mpeg"}
FINGERPRINT_CHUNK = 1 << 20  # bytes hashed at each end of a video for its fingerprint

log = logging.getLogger("weakrect")


def is_video_file(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_EXTS


def video_frame_name(index: int) -> str:
    """Frame name of a video frame: its zero-based index, six digits."""
    return f"{index:06d}"


# reads that fail in a row before a video is taken to have ended (a damaged stretch decodes again
# after it; a truncated file never does)
MAX_FAILED_READS = 32


def _scan_video(path: Path, every: int, unreadable: list[int] | None = None) -> Iterator[tuple[int, np.ndarray | None]]:
    """``(index, rgb)`` for every ``every``-th frame of a video and ``(index, None)`` for each frame in
    between (grabbed, not decoded to colour), to the video's end. InputError if it cannot be opened.

    A frame that cannot be read is skipped and the scan goes on (OpenCV decodes the frames after a
    damaged one), to the frame count the container gives, or until ``MAX_FAILED_READS`` reads fail
    in a row; a warning names the video and the frames it skipped, and the frames it says it holds
    but that never decoded (a truncated file). ``unreadable`` receives the skipped key frames'
    indices (those a multiple of ``every``) once the scan ends."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"video {path}: cannot be opened or decoded")
    # the stream as stored, as frames are decoded with their EXIF orientation ignored: OpenCV would
    # turn a phone's portrait video by its rotation metadata, away from the sensor frame K belongs to
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    expected = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0), 0)
    index, last_read, failed, in_a_row = 0, -1, [], 0
    try:
        while True:
            if index % every == 0:
                ok, frame = cap.read()
            else:
                ok, frame = cap.grab(), None
            if not ok:
                in_a_row += 1
                if index >= expected or in_a_row >= MAX_FAILED_READS:
                    break
                failed.append(index)
                index += 1
                continue
            in_a_row, last_read = 0, index
            if frame is not None:
                code = cv2.COLOR_BGR2RGB if frame.ndim == 3 else cv2.COLOR_GRAY2RGB
                frame = cv2.cvtColor(frame, code)
            yield index, frame
            index += 1
    finally:
        cap.release()
    skipped = [i for i in failed if i < last_read]
    if unreadable is not None:
        unreadable.extend(i for i in skipped if i % every == 0)
    if skipped:
        shown = ", ".join(str(i) for i in skipped[:10]) + (" ..." if len(skipped) > 10 else "")
        log.warning("video %s: %d unreadable frame(s) skipped: %s", path, len(skipped), shown)
    if expected > last_read + 1 and failed and failed[-1] > last_read:
        log.warning(
            "video %s: decoding ended at frame %d of the %d its container gives (a truncated or damaged file?)",
            path,
            last_read + 1,
            expected,
        )


def iter_video_frames(path: Path, every: int) -> Iterator[tuple[int, np.ndarray]]:
    """Stream ``(index, rgb)`` for every ``every``-th frame of a video, one frame in memory at a time.

    Frames in between are grabbed without decoding to colour. Raises InputError if the file
    cannot be opened as a video.
    """
    for index, frame in _scan_video(path, every):
        if frame is not None:
            yield index, frame


def probe_video_size(path: Path) -> tuple[int, int]:
    """(width, height) of a video's first frame; InputError when no frame decodes."""
    for _, frame in iter_video_frames(path, 1):
        return frame.shape[1], frame.shape[0]
    raise InputError(f"video {path}: no frame could be decoded")


def video_fingerprint(path: Path, chunk: int = FINGERPRINT_CHUNK) -> dict[str, Any]:
    """What identifies a video file's content without reading it all: its size, its modification time
    (ns) and a SHA-256 of its size and its first and last ``chunk`` bytes. InputError if unreadable."""
    try:
        st = path.stat()
        digest = hashlib.sha256(str(st.st_size).encode())
        with open(path, "rb") as f:
            digest.update(f.read(chunk))
            if st.st_size > chunk:
                f.seek(max(chunk, st.st_size - chunk))
                digest.update(f.read(chunk))
    except OSError as exc:
        raise InputError(f"video {path}: cannot be read: {exc}") from exc
    found = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest.hexdigest()}
    rotation = _rotation_metadata(path)
    if rotation:
        # decoded as stored since this was recorded; a dataset made before from its turned frames
        # (another fingerprint) is not reused
        found["rotation_metadata"] = rotation
    return found


def _rotation_metadata(path: Path) -> int:
    """The display rotation a video's metadata asks for, degrees (0 when none or unreadable)."""
    cap = cv2.VideoCapture(str(path))
    try:
        return int(round(cap.get(cv2.CAP_PROP_ORIENTATION_META))) % 360 if cap.isOpened() else 0
    finally:
        cap.release()


def read_key_frame_record(record: Path, video: Path, every: int) -> tuple[list[str], int] | None:
    """The key frames' names and the video's frame count that :func:`cache_key_frames` recorded in
    ``record``, when it recorded them for this very video (its :func:`video_fingerprint`) at this
    ``every``; None otherwise (no record, a damaged one, or another video or ``every``)."""
    try:
        info = json.loads(record.read_text())
        if info.get("video") == video_fingerprint(video) and info.get("every") == every:
            return [str(n) for n in info["names"]], int(info["num_frames"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    return None


def cache_key_frames(
    video: Path,
    every: int,
    size: tuple[int, int],
    cache: Path,
    on_frame: Callable[[int], None] | None = None,
    record: Path | None = None,
) -> tuple[list[str], int]:
    """Decode a video's key frames once into lossless PNGs under ``cache`` (streamed; a finished cache
    of this very video is reused). Returns the key frames' names and the video's number of frames
    (every frame, not only up to the last key frame).

    ``record``: a small file, outside the cache, that keeps the names and the frame count with the
    video's fingerprint once the decode is done (read back by :func:`read_key_frame_record`).
    Raises InputError when a frame's size differs from ``size`` (width, height).
    """
    fingerprint = video_fingerprint(video)
    done = cache / "done.json"
    info = None
    if done.is_file():
        with contextlib.suppress(OSError, ValueError):
            info = json.loads(done.read_text())
    if not (isinstance(info, dict) and info.get("video") == fingerprint and info.get("every") == every):
        if cache.is_dir():  # another video's or another every's frames, or an unfinished decode
            shutil.rmtree(cache)
        cache.mkdir(parents=True, exist_ok=True)
        names, count, unreadable = [], 0, []
        for index, frame in _scan_video(video, every, unreadable):
            count = index + 1
            if frame is None:
                continue
            check_frame_size(f"{video} (frame {index})", (frame.shape[1], frame.shape[0]), size, video.name)
            name = video_frame_name(index)
            ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            if not ok:
                raise InputError(f"video {video}: frame {index} cannot be encoded for the key-frame cache")
            with atomic.atomic_path(cached_frame_path(cache, name), durable=False) as tmp:
                tmp.write_bytes(png.tobytes())
            names.append(name)
            if on_frame is not None:
                on_frame(count)
        info = {
            "video": fingerprint,
            "every": every,
            "names": names,
            "num_frames": count,
            "unreadable": [video_frame_name(i) for i in unreadable],
        }
        atomic.write_json(done, info, indent=None)
    if record is not None:
        record.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_json(record, info, indent=None)
    return list(info["names"]), int(info["num_frames"])


def recorded_unreadable(record: Path) -> list[str]:
    """The key frames that :func:`cache_key_frames` could not decode, as its ``record`` keeps them."""
    try:
        return [str(n) for n in json.loads(record.read_text()).get("unreadable", [])]
    except (OSError, ValueError, AttributeError, TypeError):
        return []


def cached_frame_path(cache: Path, name: str) -> Path:
    """Where :func:`cache_key_frames` stored the key frame ``name``."""
    return cache / f"{name}.png"
