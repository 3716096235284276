"""``weakrect export``: a weakrect dataset in the pair-folder layout of the SC-Depth authors' trainer.

``--format sc-depth`` writes what SC-SfMLearner's ``PairFolder`` (``--folder-type pair``) reads::

    DIR/train.txt, DIR/val.txt      sequence folders, one per line, each line ending in a newline
    DIR/<folder>/<id>_0.jpg         first image of pair <id> (RGB JPEG)
    DIR/<folder>/<id>_1.jpg         second image
    DIR/<folder>/<id>_cam.txt       the pair's 3x3 K, one row per line
    DIR/export.json                 what was exported from where (not read by the authors' code)

That loader pairs the sorted ``*.jpg`` of a folder two by two and takes the sorted ``*.txt`` as their
intrinsics, so ids are zero-padded to one width and a pair folder holds no other ``.txt``. A folder
is the sequence name with ``/`` turned into ``-`` and other unsafe characters into ``_`` (made unique
with a numeric suffix where two names collide).

``val.txt`` is empty by default: SC-SfMLearner's ``train.py --folder-type pair`` reads it with its
validation loaders, not ``PairFolder``: ``ValidationSet`` (``--with-gt``, as its NYU script runs:
folders of test images with ``depth/``) or ``SequenceFolder`` (folders of consecutive frames with one
``cam.txt``), neither of which reads pair folders, so the lines to put there are one's own validation
folders. ``val_fraction`` > 0 lists that share of the sequences' pair folders there instead (for a
reader of pair folders, such as ``PairFolder(train=False)``), split as ``weakrect train`` splits:
by sequence, ranked by name hash (``weakrect.dataset.split``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .._version import __version__
from ..config import fingerprint
from ..errors import ConfigError, InputError, WeakrectError
from ..io import atomic
from ..io.frames import safe_stem
from . import shards
from .manifest import load_manifest
from .reader import walk_pairs
from .split import validation_sequences

FORMATS = ("sc-depth",)


def folder_name(sequence: str, used: set[str]) -> str:
    """A filesystem-safe, single-level folder name for ``sequence``, not in ``used`` (added to it)."""
    base = safe_stem(sequence.replace("/", "-"), fallback="sequence")
    name, k = base, 1
    while name in used:
        k += 1
        name = f"{base}_{k}"
    used.add(name)
    return name


def export_sc_depth(
    dataset: str | os.PathLike,
    out_dir: str | os.PathLike,
    val_fraction: float = 0.0,
    jpeg_quality: int = 95,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write ``dataset`` to ``out_dir`` in the layout above and return the summary also written to
    ``export.json``. ``out_dir`` must not exist or be empty, or, with ``overwrite``, be an earlier
    export (its ``export.json`` names weakrect; no other folder is ever replaced); the layout is built
    beside it and renamed into place, so a failed export leaves nothing half-written under that name
    (and an earlier export in place).
    ``progress(done, total)`` is called after each pair written."""
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError("--val-fraction must be in [0, 1)")
    if not 0 <= jpeg_quality <= 100:
        raise ConfigError("--jpeg-quality must be 0-100")
    out_dir = Path(out_dir).resolve()  # must be new or empty: atomic_folder refuses anything else
    replace = False
    if overwrite and out_dir.is_dir() and any(out_dir.iterdir()):
        if not is_export(out_dir):
            raise InputError(f"--overwrite replaces only an earlier export; {out_dir} holds no weakrect export.json")
        replace = True
    manifest = load_manifest(dataset)
    total = sum(int(shard.get("num_pairs", 0)) for shard in manifest["shards"])

    # built under a fresh hidden name beside DIRECTORY (never a folder of the user's, nor another
    # export's) and renamed into place when complete
    with atomic.atomic_folder(out_dir, replace=replace) as tmp:
        counts: dict[str, int] = {}
        width = max(6, len(str(total - 1)))  # one width, so that sorted names keep pairs together
        folders: dict[str, str] = {}
        used: set[str] = set()
        for h5, _, group in walk_pairs(dataset):
            pair = shards.read_pair(h5, group)
            seq = str(pair.get("sequence", ""))
            if seq not in folders:
                folders[seq] = folder_name(seq, used)
                (tmp / folders[seq]).mkdir()
            n = counts.get(seq, 0)
            counts[seq] = n + 1
            stem = tmp / folders[seq] / f"{n:0{width}d}"
            try:  # cv2.imwrite says only False, on a full disk too: encode here, write with Python's file I/O
                for k in (0, 1):
                    bgr = cv2.cvtColor(np.ascontiguousarray(pair[f"image{k}"]), cv2.COLOR_RGB2BGR)
                    ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                    if not ok:
                        raise WeakrectError(f"cannot encode {stem}_{k}.jpg as JPEG")
                    Path(f"{stem}_{k}.jpg").write_bytes(jpeg.tobytes())
                np.savetxt(f"{stem}_cam.txt", np.asarray(pair["K"], dtype=np.float64).reshape(3, 3), fmt="%.8f")
            except OSError as exc:
                raise WeakrectError(f"cannot write {stem}_*: {atomic.why(exc, stem)}") from exc
            if progress is not None:
                progress(sum(counts.values()), total)
        if not folders:
            raise InputError(f"{dataset} holds no pairs: its preprocess run kept none")
        val = validation_sequences(folders, val_fraction)
        for name, chosen in (
            ("train.txt", [s for s in folders if s not in val]),
            ("val.txt", [s for s in folders if s in val]),
        ):
            (tmp / name).write_text("".join(folders[s] + "\n" for s in chosen))
        summary = {
            "format": "sc-depth",
            "source": str(Path(dataset).resolve()),
            "source_fingerprint": fingerprint(manifest),
            "num_pairs": sum(counts.values()),
            "val_fraction": val_fraction,
            "sequences": [
                {"sequence": s, "folder": folders[s], "num_pairs": counts[s], "split": "val" if s in val else "train"}
                for s in folders
            ],
            "weakrect_version": __version__,
        }
        (tmp / "export.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def is_export(folder: Path) -> bool:
    """Whether ``folder`` holds a weakrect export (its ``export.json`` names the weakrect that wrote it)."""
    try:
        return "weakrect_version" in json.loads((folder / "export.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def export(
    dataset: str | os.PathLike, out_dir: str | os.PathLike, format: str = "sc-depth", **options: Any
) -> dict[str, Any]:
    """Export ``dataset`` to ``out_dir`` in ``format`` (one of FORMATS)."""
    if format != "sc-depth":
        raise ConfigError(f"unknown export format {format!r}; known: {', '.join(FORMATS)}")
    return export_sc_depth(dataset, out_dir, **options)
