"""Colour frames: which files are frames, their order, their size, decoding, and the size check.

EXIF orientation is never applied: a frame is decoded in the sensor's orientation
(``IMREAD_IGNORE_ORIENTATION``), which is where its intrinsics belong and the size its header states,
so a phone JPEG tagged "rotate 90" keeps the K and the size of the rest of its sequence.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from decimal import Decimal
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError

FRAME_EXTS = {".jpg", ".jpeg", ".png"}
# How every frame is decoded: colour, EXIF orientation ignored (frames stay in the sensor's frame, as K is).
DECODE_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
# Non-colour images that sit beside frames in common RGB-D layouts (7-Scenes, TUM, ScanNet, ...).
_NON_COLOUR = re.compile(
    r"(^|[._-])(depth|disp|disparity|mask|normal|normals|seg|label|labels|conf|confidence|ir)([._-]|\d|$)", re.I
)
NON_COLOUR_DIRS = re.compile(
    r"^(depth|depths|depth_.*|disp|disparity|mask|masks|normal|normals|seg|label|labels|ir|confidence)$", re.I
)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


_NUMBER = re.compile(r"(\d+(?:\.\d+)?)")


_INTEGER = re.compile(r"(\d+)")


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``, and names that hold decimal numbers by their
    value: time stamps written to varying precision (``1305031102.1`` after ``1305031102.0333333``, as
    Python's ``str(float)`` and many exporters write them) stay in time order."""
    parts = _NUMBER.split(name)
    return [Decimal(part) if i % 2 else part.lower() for i, part in enumerate(parts)]


def _integer_key(name: str) -> list:
    parts = _INTEGER.split(name)
    return [int(part) if i % 2 else part.lower() for i, part in enumerate(parts)]


def natural_order(names) -> list[str]:
    """``names`` in natural order (:func:`natural_key`), unless reading their numbers as decimals makes
    two names equal: ``GX010023.1.jpg`` and ``GX010023.10.jpg`` (ffmpeg's ``%d`` after a clip name
    that ends in digits) are frame indices, not time stamps, and then every number is read as a whole
    number (``.2`` before ``.10``). Names equal under either key keep their plain string order, so the
    order never depends on how the file system lists a folder."""
    names = sorted(names)
    keys = [tuple(natural_key(n)) for n in names]
    key = natural_key if len(set(keys)) == len(keys) else _integer_key
    return sorted(names, key=key)


def is_frame_name(name: str) -> bool:
    """Whether a file's name (its stem) does not mark it as a non-colour image or video (``depth``,
    ``mask``, ``normal``, ... as a word of it)."""
    return not _NON_COLOUR.search(Path(name).stem)


def is_frame_file(path: Path) -> bool:
    """Whether a file is a colour frame: an image that is not a depth map, mask or similar, nor hidden
    (``.name``: among them the ``._frame.jpg`` resource forks macOS writes beside every file on exFAT,
    FAT and network shares)."""
    return path.suffix.lower() in FRAME_EXTS and not path.name.startswith(".") and not _NON_COLOUR.search(path.stem)


def frame_names(folder: Path) -> list[str]:
    """The colour frames of a folder (file names), in natural order; InputError if it cannot be listed."""
    try:
        entries = [p for p in folder.iterdir() if p.is_file() and is_frame_file(p)]
    except OSError as exc:
        raise InputError(f"cannot list {folder}: {exc}") from exc
    return natural_order(p.name for p in entries)


def safe_stem(name: str, fallback: str = "seq") -> str:
    """``name`` with every run of characters unsafe in a file name turned into ``_`` (and ``/`` too)."""
    return _UNSAFE.sub("_", name).strip("._") or fallback


def safe_name(name: str) -> str:
    """A file-name-safe, collision-free form of a sequence name: its safe stem and a CRC of the name."""
    return f"{safe_stem(name)[:80]}-{zlib.crc32(name.encode()) & 0xFFFFFFFF:08x}"


def check_frame_size(path: Path | str, size: tuple[int, int], expected: tuple[int, int] | None, sequence: str) -> None:
    """InputError (mixed frame sizes) unless ``size`` (width, height) is the sequence's ``expected``
    size; an unknown expected size (None or zeros) accepts any."""
    if expected and any(expected) and tuple(size) != tuple(expected):
        raise InputError(
            f"frame {path} is {size[0]}x{size[1]}, but the sequence {sequence!r} has "
            f"{expected[0]}x{expected[1]} frames (mixed frame sizes)"
        )


def image_size_from_header(path: Path) -> tuple[int, int] | None:
    """(width, height) read from a PNG or JPEG header without decoding; None if unreadable.

    This is the stored (sensor) size, EXIF orientation not applied, as :func:`read_frame` decodes."""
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


def dim_high_bit_depth(path: Path) -> int | None:
    """The largest value of a 16-bit PNG frame whose values all lie below 4096 (12-bit or less data in a
    16-bit file: a raw sensor's, a converter's), else None. :func:`read_frame` reads 16-bit frames as
    8-bit (value / 256, OpenCV's), so such frames decode nearly black (at most 15 of 255) and match
    poorly; the caller warns."""
    try:
        with open(path, "rb") as f:
            head = f.read(25)
    except OSError:
        return None
    if len(head) < 25 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR" or head[24] != 16:
        return None
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint16:
        return None
    top = int(image.max())
    return top if top < 4096 else None


def read_frame(path: Path) -> np.ndarray | None:
    """Decode a frame as uint8 RGB (H, W, 3) in the sensor's orientation (EXIF orientation ignored);
    grayscale becomes RGB. None when corrupt or empty."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    image = cv2.imdecode(data, DECODE_FLAGS)
    if image is None or image.size == 0:
        return None
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_frame_strict(path: Path) -> np.ndarray:
    """:func:`read_frame`, raising InputError naming the file when it cannot be decoded."""
    image = read_frame(path)
    if image is None:
        raise InputError(f"cannot read image {path}")
    return image
