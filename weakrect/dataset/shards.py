"""HDF5 shards of rectified pairs (schema in CONVENTIONS.md): writing one atomically, reading pairs.

Layout::

    OUT/manifest.json            written last, atomically
    OUT/shards/<unit>.h5         one shard per work unit, renamed into place when complete

Every pair is a group below ``/pairs`` holding ``image0``, ``image1`` (uint8 H x W x 3 RGB, one
chunk per image so a loader reads a pair with two chunk reads), ``K``, ``R``, ``t``, ``R0``,
``R1`` (float64) and the attributes ``sequence``, ``frame0``, ``frame1``, ``num_inliers``.
weakrect adds ``H0``, ``H1`` (source pixel -> stored pixel homographies, after undistortion) and
``K_source`` so that ground truth can be carried into the stored images.

Every byte of a pair is checksummed, so damage is found on reading instead of passing as data: each
image chunk carries HDF5's Fletcher-32 filter, and the small arrays are stored compact, inside their
object headers, which the file format written (HDF5 1.10's, readable by every HDF5 since 1.10, 2016)
checksums together with the attributes and the groups. Without them a flipped byte in an
lzf-compressed image decoded silently to a wrong image. Shards written before carry no checksums and
read as before.
"""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import h5py
import numpy as np

from ..config import setting
from ..errors import DatasetError, WeakrectError
from ..io import atomic

FORMAT = "weakrect-pairs"
VERSION = 1
SHARD_DIR = "shards"
PARTIAL_SUFFIX = atomic.PARTIAL_SUFFIX

_ARRAYS = ("K", "R", "t", "R0", "R1", "H0", "H1", "K_source")
REQUIRED_DATASETS = ("image0", "image1", "K", "R", "t", "R0", "R1")
REQUIRED_ATTRS = ("sequence", "frame0", "frame1", "num_inliers")


COMPRESSION = {"lzf": ("lzf", None), "gzip": ("gzip", 1), "none": (None, None)}
# the file format's bounds: 1.10's object headers carry checksums; the upper bound keeps the shards
# readable by HDF5 1.10 and later whatever HDF5 writes them
LIBVER = ("v110", "v110")


def _compact() -> h5py.h5p.PropDCID:
    """Dataset creation properties for a small array stored in its object header (checksummed)."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_layout(h5py.h5d.COMPACT)
    return dcpl


def has_checksums(h5: h5py.File, group: str) -> bool:
    """Whether a pair's images carry Fletcher-32 checksums (shards written since they were added)."""
    return bool(h5[group]["image0"].fletcher32)


@dataclass(frozen=True)
class ShardConfig:
    """How images are stored in the shards."""

    SECTION: ClassVar[str] = "shards"

    compression: str = setting(
        "lzf",
        "Image compression in the shards (lzf: fast, in every h5py; gzip: level 1, smaller, readable by "
        "any HDF5 tool; none).",
        choices=COMPRESSION,
    )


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


def write_shard(
    path: str | os.PathLike, pairs: list[PairRecord], attrs: dict[str, Any], compression: str = "lzf"
) -> None:
    """Write ``pairs`` to ``path`` atomically: a crash never leaves a file named like a shard.

    ``attrs`` (JSON-ready) is stored as the root attribute ``unit`` so a resumed run can reuse the
    unit's statistics without recomputing it. ``compression`` is a key of COMPRESSION. The file is
    built in memory (a unit's shard is a few MB) and then written in one piece, so a full disk is
    an ``OSError`` of that write, turned into a WeakrectError naming the file and the space left;
    HDF5 writing to a full disk itself crashed the process (a segmentation fault while flushing).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        image = _shard_image(pairs, attrs, compression)
    except (OSError, MemoryError) as exc:  # HDF5's own failures, in memory
        raise WeakrectError(f"cannot build the shard {path} in memory: {exc}") from exc
    try:
        with atomic.atomic_path(path) as tmp:
            tmp.write_bytes(image)
    except OSError as exc:
        raise WeakrectError(f"cannot write {path} ({len(image) / 2**20:.1f} MiB): {atomic.why(exc, path)}") from exc


def _shard_image(pairs: list[PairRecord], attrs: dict[str, Any], compression: str) -> bytes:
    """A shard's file content, written by HDF5 into memory (under a name of its own: HDF5 takes two
    in-memory files of one name, built at once by two threads, for the same file)."""
    filter_, level = COMPRESSION[compression]
    with h5py.File(f"{uuid.uuid4().hex}.h5", "w", libver=LIBVER, driver="core", backing_store=False) as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["unit"] = json.dumps(attrs, sort_keys=True)
        root = f.create_group("pairs")
        for i, p in enumerate(pairs):
            g = root.create_group(f"{i:06d}")
            for name in ("image0", "image1"):
                img = np.ascontiguousarray(getattr(p, name), dtype=np.uint8)
                g.create_dataset(
                    name, data=img, chunks=img.shape, compression=filter_, compression_opts=level, fletcher32=True
                )
            for name in _ARRAYS:
                value = getattr(p, name)
                if value is not None:
                    g.create_dataset(name, data=np.asarray(value, dtype=np.float64), dcpl=_compact())
            g.attrs["sequence"] = p.sequence
            g.attrs["frame0"] = p.frame0
            g.attrs["frame1"] = p.frame1
            g.attrs["num_inliers"] = int(p.num_inliers)
            for key, value in p.attrs.items():
                g.attrs[key] = value
        f.flush()
        return f.id.get_file_image()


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

    try:
        h5["pairs"].visititems(visit)
    except (RuntimeError, KeyError) as exc:  # a failed header checksum, as h5py reports it in a visit
        raise DatasetError(f"{h5.filename}: its groups are damaged ({exc})") from exc
    return sorted(found)


def read_pair(h5: h5py.File, group: str) -> dict[str, Any]:
    """Read one pair group into a dict of arrays and attributes (numpy arrays, python scalars).

    Raises DatasetError naming the pair when it does not read back (a failed checksum among them)."""
    try:
        g = h5[group]
        out: dict[str, Any] = {name: g[name][()] for name in g}
        attrs = dict(g.attrs.items())
    except (OSError, KeyError, RuntimeError) as exc:
        raise DatasetError(f"{h5.filename}: pair {group} is damaged or incomplete ({exc})") from exc
    for key, value in attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.ndarray) and value.ndim == 0 or isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out
