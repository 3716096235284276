"""Rectified-pair datasets on disk: HDF5 shards and the manifest (schema in CONVENTIONS.md).

Layout::

    OUT/manifest.json            written last, atomically
    OUT/shards/<unit>.h5         one shard per work unit, renamed into place when complete

Every pair is a group below ``/pairs`` holding ``image0``, ``image1`` (uint8 H x W x 3 RGB, one
chunk per image so a loader reads a pair with two chunk reads), ``K``, ``R``, ``t``, ``R0``,
``R1`` (float64) and the attributes ``sequence``, ``frame0``, ``frame1``, ``num_inliers``.
weakrect adds ``H0``, ``H1`` (source pixel -> stored pixel homographies, after undistortion) and
``K_source`` so that ground truth can be carried into the stored images.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from .config import require
from .errors import DatasetError

FORMAT = "weakrect-pairs"
VERSION = 1
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
PARTIAL_SUFFIX = ".partial"

_ARRAYS = ("K", "R", "t", "R0", "R1", "H0", "H1", "K_source")
REQUIRED_DATASETS = ("image0", "image1", "K", "R", "t", "R0", "R1")
REQUIRED_ATTRS = ("sequence", "frame0", "frame1", "num_inliers")


COMPRESSION = {"lzf": ("lzf", None), "gzip": ("gzip", 1), "none": (None, None)}


@dataclass(frozen=True)
class ShardConfig:
    """How images are stored in the shards."""

    # lzf: fast, in every h5py; gzip: level 1, readable by any HDF5 tool, a little smaller, slower
    compression: str = "lzf"

    def validate(self) -> None:
        require(self.compression in COMPRESSION, f"compression must be one of {', '.join(COMPRESSION)}")


@dataclass
class PairRecord:
    """One rectified pair, as stored. Images are uint8 (H, W, 3) RGB; K is of the stored images."""

    image0: np.ndarray
    image1: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    R0: np.ndarray
    R1: np.ndarray
    sequence: str
    frame0: str
    frame1: str
    num_inliers: int
    H0: np.ndarray | None = None
    H1: np.ndarray | None = None
    K_source: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)


def write_shard(path: str | os.PathLike, pairs: list[PairRecord], attrs: dict[str, Any], compression: str = "lzf") -> None:
    """Write ``pairs`` to ``path`` atomically: a crash never leaves a file named like a shard.

    ``attrs`` (JSON-ready) is stored as the root attribute ``unit`` so a resumed run can reuse the
    unit's statistics without recomputing it. ``compression`` is a key of COMPRESSION.
    """
    filter_, level = COMPRESSION[compression]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + PARTIAL_SUFFIX)
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["unit"] = json.dumps(attrs, sort_keys=True)
        root = f.create_group("pairs")
        for i, p in enumerate(pairs):
            g = root.create_group(f"{i:06d}")
            for name in ("image0", "image1"):
                img = np.ascontiguousarray(getattr(p, name), dtype=np.uint8)
                g.create_dataset(name, data=img, chunks=img.shape, compression=filter_, compression_opts=level)
            for name in _ARRAYS:
                value = getattr(p, name)
                if value is not None:
                    g.create_dataset(name, data=np.asarray(value, dtype=np.float64))
            g.attrs["sequence"] = p.sequence
            g.attrs["frame0"] = p.frame0
            g.attrs["frame1"] = p.frame1
            g.attrs["num_inliers"] = int(p.num_inliers)
            for key, value in p.attrs.items():
                g.attrs[key] = value
        f.flush()
    _fsync(tmp)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def read_unit_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """The ``unit`` attributes of a finished shard (raises DatasetError when unreadable)."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["unit"])
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"shard {path} is unreadable: {exc}") from exc


def pair_groups(h5: h5py.File) -> list[str]:
    """Paths of every pair group below ``/pairs`` (a group holding ``image0``), sorted."""
    found: list[str] = []
    if "pairs" not in h5:
        return found

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Group) and "image0" in obj:
            found.append("pairs/" + name)

    h5["pairs"].visititems(visit)
    return sorted(found)


def read_pair(h5: h5py.File, group: str) -> dict[str, Any]:
    """Read one pair group into a dict of arrays and attributes (numpy arrays, python scalars)."""
    g = h5[group]
    out: dict[str, Any] = {name: g[name][()] for name in g.keys()}
    for key, value in g.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.ndarray) and value.ndim == 0 or isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


def write_manifest(out_dir: str | os.PathLike, manifest: dict[str, Any]) -> None:
    """Write ``manifest.json`` atomically (temporary file, fsync, rename)."""
    out_dir = Path(out_dir)
    tmp = out_dir / (MANIFEST + PARTIAL_SUFFIX)
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out_dir / MANIFEST)
    _fsync_dir(out_dir)


def load_manifest(dataset: str | os.PathLike) -> dict[str, Any]:
    """Read and check a dataset's manifest; raises DatasetError when it is missing or foreign."""
    path = Path(dataset) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{dataset} is not a finished weakrect dataset: no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is unreadable: {exc}") from exc
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a weakrect-pairs manifest")
    if int(manifest.get("version", -1)) > VERSION:
        raise DatasetError(f"{path} has format version {manifest['version']}; this weakrect reads up to {VERSION}")
    return manifest


def iter_pair_refs(dataset: str | os.PathLike) -> Iterator[tuple[Path, str]]:
    """Yield ``(shard_path, group_path)`` for every pair of a dataset, in manifest order."""
    dataset = Path(dataset)
    manifest = load_manifest(dataset)
    for shard in manifest["shards"]:
        if int(shard.get("num_pairs", 0)) == 0:
            continue
        path = dataset / shard["path"]
        try:
            with h5py.File(path, "r") as f:
                groups = pair_groups(f)
        except OSError as exc:
            raise DatasetError(f"shard {path} is unreadable: {exc}") from exc
        for group in groups:
            yield path, group


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        _fsync(path)
    except OSError:  # some filesystems refuse fsync on directories
        pass
