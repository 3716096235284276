"""Input sequences: discovery and validation of every sequence below an input root.

A sequence is a folder of frames (jpg/png, natural sort order) or one video file (mp4/avi/mov/
mkv/m4v). A root may hold many sequences, nested; a sequence's name is its path relative to the
root with ``/`` separators, or its own name when the input is itself one sequence
(CONVENTIONS.md). Depth maps, pose files and other non-colour files are never frames.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .frames import FRAME_EXTS, NON_COLOUR_DIRS, frame_names, is_frame_file, is_frame_name, natural_key, natural_order
from .intrinsics import (
    INTRINSICS_NAMES,
    conflicting_intrinsics_files,
    find_intrinsics_file,
    kitti_calib_for,
    load_intrinsics_file,
    read_kitti_calib,
)
from .lock import RUN_FILE, STATE_DIR
from .video import VIDEO_EXTS, is_video_file

log = logging.getLogger("weakrect")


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


# Folders that file servers and archivers write beside a user's files: Synology's thumbnails
# (``@eaDir/``, real JPEGs), its and QNAP's recycle bins and snapshots, a zip's ``__MACOSX/``, Windows'.
SYSTEM_DIRS = frozenset({"@eaDir", "#recycle", "#snapshot", "@Recycle", "@Recently-Snapshot", "__MACOSX"})
SYSTEM_DIRS |= {"$RECYCLE.BIN", "System Volume Information"}


def _visible_dirs(dirnames: list[str]) -> list[str]:
    """Sub-folders worth walking, in natural order: not hidden (``.name``) nor a file server's own."""
    return sorted((d for d in dirnames if not d.startswith(".") and d not in SYSTEM_DIRS), key=natural_key)


def _walk(root: Path) -> Iterator[tuple[str, list[str], list[str]]]:
    """``os.walk(root, followlinks=True)`` that enters each real folder once: a link back to a folder
    already walked (``seq/up -> ..``) is skipped, not followed until the path is too long. The caller
    may prune ``dirnames`` as with ``os.walk``."""
    seen = {os.path.realpath(root)}

    def refuse(exc: OSError) -> None:  # a folder that cannot be listed is never skipped without a word
        raise InputError(f"cannot list {exc.filename}: {exc.strerror or exc}") from exc

    for dirpath, dirnames, filenames in os.walk(root, onerror=refuse, followlinks=True):
        yield dirpath, dirnames, filenames
        kept = []
        for d in dirnames:
            real = os.path.realpath(os.path.join(dirpath, d))
            if real in seen:
                log.warning("not walking %s again: it leads to %s, already walked", Path(dirpath) / d, real)
            else:
                seen.add(real)
                kept.append(d)
        dirnames[:] = kept


def walk_folders(
    root: Path, prune: Callable[[Path], bool] | None = None, skipped: list[Path] | None = None
) -> Iterator[tuple[Path, list[str]]]:
    """``(folder, file names)`` of ``root`` and every folder below it, in natural order, following
    links (each real folder once); hidden folders, file servers' own (``@eaDir/``, ...) and non-colour
    ones (``depth/``, ``mask/``, ...) are skipped, and so are the subfolders of a folder for which
    ``prune(folder)`` is true. The non-colour folders skipped are appended to ``skipped`` when it is
    given, in the order they are met."""
    for dirpath, dirnames, filenames in _walk(root):
        here = Path(dirpath)
        if prune is not None and prune(here):
            dirnames[:] = []
        else:
            visible = _visible_dirs(dirnames)
            dirnames[:] = [d for d in visible if not NON_COLOUR_DIRS.match(d)]
            if skipped is not None:
                skipped += [here / d for d in visible if NON_COLOUR_DIRS.match(d)]
        yield here, sorted(filenames, key=natural_key)


def sequence_name(path: Path, root: Path | None) -> str:
    """A sequence's name (CONVENTIONS.md): its path relative to the input root, or its own name when
    the input is the sequence itself (``.`` and ``..`` named by the folders they stand for, links not
    resolved)."""
    if root is None or path == root:
        return Path(os.path.abspath(path)).name
    return path.relative_to(root).as_posix()


def _holds_colour_images(folder: Path) -> Path | None:
    """The first image directly in ``folder`` that decodes as 8-bit, 3-channel colour (a folder of
    depth maps or masks holds single-channel or 16-bit images), or None."""
    try:
        images = natural_order(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_EXTS)
    except OSError:
        return None
    for name in images[:1]:
        image = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
        if image is not None and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
            return folder / name
    return None


# What marks a folder as weakrect's own output, never a sequence even inside an input root: a
# preprocess OUTPUT from its first moment (its run fingerprint, its lock folder), and the JSON records
# of the other commands (an export, a training run, a stats folder), which name weakrect.
OUTPUT_MARKERS = (RUN_FILE, STATE_DIR)
OUTPUT_RECORDS = {"export.json": "weakrect_version", "config.json": "weakrect_version", "stats.json": "flow_unit"}


def weakrect_output(folder: Path) -> str | None:
    """The file that marks ``folder`` as a weakrect output (a dataset, an export, a training run, a
    stats folder), or None: such folders are never read as input sequences (a contact sheet or an
    export's JPEGs would be taken for frames)."""
    for name in OUTPUT_MARKERS:
        if (folder / name).exists():
            return name
    for name, key in OUTPUT_RECORDS.items():
        record = folder / name
        try:
            if record.is_file() and record.stat().st_size < 1 << 20 and key in json.loads(record.read_text()):
                # `stats FRAMES --out FRAMES` writes its record among the frames: a folder of frames
                # stays one (only its stats.png is not a frame); a stats folder holds no other image
                if name == "stats.json" and any(
                    is_frame_file(f) and f.name != "stats.png" for f in folder.iterdir() if f.is_file()
                ):
                    continue
                return name
        except (OSError, ValueError, TypeError):
            continue
    return None


def walk_sequences(root: Path) -> list[tuple[Path, str]]:
    """(path, kind) of every sequence below root, frame folders and video files, sorted (not
    validated: :func:`discover_sequences` validates them). The images of non-colour folders
    (``depth/``, ``mask/``, ``normal/``, ...) are never frames, but a video in one (``normal/clip.mp4``:
    a phone user's folder of clips at normal speed) is a sequence, unless its own name says it is not
    colour (``depth.mp4``). A skipped folder whose images are colour is named in a warning.
    weakrect's own outputs (:func:`weakrect_output`: an OUTPUT written inside its INPUT, an export, a
    run) are skipped with everything below them, and named in the log."""
    found: list[tuple[Path, str]] = []
    non_colour: list[Path] = []
    outputs: dict[Path, str] = {}

    def prune(folder: Path) -> bool:
        marker = weakrect_output(folder)
        if marker is not None:
            outputs[folder] = marker
        return marker is not None

    for here, filenames in walk_folders(root, prune=prune, skipped=non_colour):
        if here in outputs:
            log.info("skipped %s: weakrect's own output (its %s), not an input sequence", here, outputs[here])
            continue
        if any(is_frame_file(here / f) for f in filenames):
            found.append((here, "frames"))
        found += [(here / f, "video") for f in filenames if is_video_file(here / f)]
    for folder in non_colour:
        for dirpath, dirnames, filenames in _walk(folder):
            dirnames[:] = _visible_dirs(dirnames)
            here = Path(dirpath)
            colour = _holds_colour_images(here)
            if colour is not None:
                log.warning(
                    "skipped %s: its name marks depth maps, masks or other non-colour images, but %s is a "
                    "colour image; rename the folder if it holds frames",
                    here,
                    colour.name,
                )
            videos = (f for f in sorted(filenames, key=natural_key) if is_frame_name(f) and is_video_file(here / f))
            found += [(here / f, "video") for f in videos]
    return found


def discover_sequences(
    input_path: str | os.PathLike,
    intrinsics: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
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
        found = walk_sequences(root)
        base = root
    if base is not None and (marker := weakrect_output(root)) is not None:
        raise InputError(f"input {root} is weakrect's own output (its {marker}), not frames or videos: pass theirs")
    if not found:
        raise InputError(f"no sequences in {root}: no frame images ({', '.join(sorted(FRAME_EXTS))}) or videos found")
    sequences, missing, replaced = [], [], []
    for path, kind in found:
        if intrinsics is not None:
            K, origin = intrinsics, "--intrinsics"
            if find_intrinsics_file(path, kind) is not None or (kind == "frames" and kitti_calib_for(path)):
                replaced.append(path)
        else:
            cam = find_intrinsics_file(path, kind)
            kitti = kitti_calib_for(path) if cam is None and kind == "frames" else None
            if kitti is not None:  # a KITTI odometry sequence's image_N/: line PN of its calib.txt
                K, origin = read_kitti_calib(*kitti), f"{kitti[0]} ({kitti[1]})"
            elif cam is None:
                missing.append(path)
                continue
            else:
                K, origin = load_intrinsics_file(cam), str(cam)
                if cam.name in INTRINSICS_NAMES and (clash := conflicting_intrinsics_files(path, kind)):
                    raise InputError(
                        f"{path}: {' and '.join(f.name for f in clash)} give different intrinsics; keep the right "
                        f"one, or pass --intrinsics"
                    )
        frames = frame_names(path) if kind == "frames" else []
        sequences.append(
            Sequence(
                name=sequence_name(path, base),
                path=path,
                kind=kind,
                K=K,
                intrinsics_source=origin,
                frames=frames,
                distortion=distortion,
            )
        )
    _refuse_name_clashes(sequences)
    if replaced:
        log.warning("--intrinsics replaces the intrinsics file of %d sequence(s), e.g. %s", len(replaced), replaced[0])
    if missing:
        listed = "\n  ".join(str(p) for p in missing)
        raise InputError(
            f"{len(missing)} sequence(s) have no intrinsics:\n  {listed}\n"
            f"put a 3x3 K in cam.txt or camera-intrinsics.txt in each sequence folder "
            f"(for a video: <video stem>.cam.txt beside it; a KITTI odometry image_N/ folder takes line PN of the "
            f"calib.txt beside it), or pass --intrinsics fx,fy,cx,cy or --intrinsics FILE"
        )
    return sequences


def _refuse_name_clashes(sequences: list[Sequence]) -> None:
    """InputError when two sequences would share a name (the root's own frames, named as the root,
    beside a sub-folder of the same name): their pairs would share a shard, one overwriting the other."""
    by_name: dict[str, list[Path]] = {}
    for s in sequences:
        by_name.setdefault(s.name, []).append(s.path)
    clashes = {name: paths for name, paths in by_name.items() if len(paths) > 1}
    if clashes:
        listed = "; ".join(f"{name!r}: {', '.join(str(p) for p in paths)}" for name, paths in clashes.items())
        raise InputError(
            f"sequences would share a name (and so their shards): {listed}; move the input root's own frames "
            f"into a sub-folder, or rename one of them"
        )
