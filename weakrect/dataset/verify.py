"""Checking a dataset end to end (every shard opens, every pair reads completely and, where the shard
carries checksums, matches them; counts match the manifest) and drawing a contact sheet of sample
pairs (what `weakrect inspect` shows)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from ..errors import DatasetError, InputError
from ..io import atomic
from . import shards
from .manifest import load_manifest
from .reader import iter_pair_refs


def verify(dataset: str | Path, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Open every shard and read every pair completely; compare counts with the manifest;
    ``progress(pairs read, pairs the manifest lists)`` after each shard.

    Returns ``{"manifest": ..., "pairs": N, "checksummed_pairs": M, "problems": [str, ...]}``: the
    ``M`` pairs whose every byte was checked against HDF5's checksums (shards written before they were
    added have none, and a damaged byte there can read as data). Raises DatasetError only when the
    manifest itself is missing or unreadable.
    """
    dataset = Path(dataset)
    manifest = load_manifest(dataset)
    problems: list[str] = []
    total = checksummed = 0
    for entry in manifest.get("shards", []):
        path = dataset / entry["path"]
        expected = int(entry.get("num_pairs", 0))
        if not path.is_file():
            problems.append(f"{entry['path']}: missing")
            continue
        try:
            count, summed = check_shard(path)
        except DatasetError as exc:
            problems.append(f"{entry['path']}: unreadable ({exc})")
            continue
        if count != expected:
            problems.append(f"{entry['path']}: {count} pairs, manifest says {expected}")
        total += count
        checksummed += summed
        if progress is not None:
            progress(total, int(manifest.get("num_pairs", 0)))
    if total != int(manifest.get("num_pairs", total)) and not problems:
        problems.append(f"{total} pairs in the shards, manifest says {manifest['num_pairs']}")
    return {"manifest": manifest, "pairs": total, "checksummed_pairs": checksummed, "problems": problems}


def check_shard(path: str | Path) -> tuple[int, int]:
    """Read every pair of one shard completely (checksums checked where it has them): its number of
    pairs, and how many of them were checked against checksums. DatasetError when it does not read
    back (what ``inspect`` reports, and what a rerun of ``preprocess`` redoes instead of reusing)."""
    try:
        with h5py.File(path, "r") as f:
            groups = shards.pair_groups(f)
            return len(groups), sum(_check_pair(f, group) for group in groups)
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(str(exc)) from exc


def _check_pair(f: h5py.File, group: str) -> bool:
    """Raise DatasetError unless the pair is complete and reads back; return whether its bytes were
    checked against stored checksums."""
    g = f[group]
    for name in shards.REQUIRED_DATASETS:
        if name not in g:
            raise DatasetError(f"{group} lacks {name}")
    # reads (and decompresses) every byte, checking it against its checksum where the shard has them
    values = shards.read_pair(f, group)
    a, b = values["image0"], values["image1"]
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape != b.shape:
        raise DatasetError(f"{group}: images are not matching uint8 HxWx3")
    for name, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,)), ("R0", (3, 3)), ("R1", (3, 3))):
        value = values[name]
        if value.shape != shape or not np.all(np.isfinite(value)):
            raise DatasetError(f"{group}: {name} is not a finite {shape} array")
    for attr in shards.REQUIRED_ATTRS:
        if attr not in g.attrs:
            raise DatasetError(f"{group} lacks the attribute {attr}")
    return shards.has_checksums(f, group)


SHEET_FORMATS = {"": ".png", ".png": ".png", ".jpg": ".jpg", ".jpeg": ".jpg"}  # a sheet's suffix -> its encoding


def contact_sheet(dataset: str | Path, out_png: str | Path, num_pairs: int = 8, seed: int = 0, guides: int = 8) -> int:
    """Draw sample pairs side by side with horizontal guide lines; returns the number drawn. The
    file's format follows its name: ``.png`` (or no suffix: PNG), ``.jpg`` / ``.jpeg``; InputError
    for any other."""
    fmt = SHEET_FORMATS.get(Path(out_png).suffix.lower())
    if fmt is None:
        raise InputError(f"--sheet {out_png}: a contact sheet is written as .png or .jpg, not {Path(out_png).suffix}")
    refs = list(iter_pair_refs(dataset))
    if not refs:
        raise InputError(f"{dataset} holds no pairs to draw: its preprocess run kept none")
    rng = np.random.default_rng(seed)
    picks = sorted(rng.choice(len(refs), size=min(num_pairs, len(refs)), replace=False))
    rows = []
    for k in picks:
        path, group = refs[k]
        with h5py.File(path, "r") as f:
            p = shards.read_pair(f, group)
        row = np.concatenate([p["image0"], np.full((p["image0"].shape[0], 4, 3), 255, np.uint8), p["image1"]], axis=1)
        row = np.ascontiguousarray(row)
        h, w = row.shape[:2]
        for y in np.linspace(0, h - 1, guides + 2)[1:-1]:
            cv2.line(row, (0, int(y)), (w - 1, int(y)), (0, 255, 0), 1)
        label = f"{p['sequence']}: {p['frame0']} | {p['frame1']}  rot {p.get('rotation_deg', float('nan')):.2f} deg"
        cv2.putText(row, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
        rows.append(row)
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.concatenate(rows, axis=0)
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(fmt, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DatasetError(f"cannot encode the contact sheet for {out_png}")
    with atomic.atomic_path(out_png) as tmp:
        tmp.write_bytes(png.tobytes())
    return len(rows)
