"""Random access to a dataset's stored pairs (``weakrect.open_dataset``), without torch.

:class:`PairReader` reads the pairs named by a list of :class:`~weakrect.dataset.reader.PairRef`
(from one dataset or several); :class:`WeakrectDataset` is one dataset folder's pairs with its
manifest. Both are lazy: listing the pairs opens each shard once to find its groups, and a pair's
arrays are read only when it is asked for. Each process keeps one open read-only handle per shard
and opens its own after a fork; a pickled reader (for ``spawn`` workers) carries no handles. The
torch ``PairDataset`` of ``weakrect.train.data`` reads through a :class:`PairReader`.

A pair comes back as a :class:`~weakrect.dataset.shards.PairRecord`, the schema of CONVENTIONS.md:
``image0``, ``image1`` uint8 (H, W, 3) RGB, ``K`` float64 (3, 3) of the stored images (pixels, OpenCV
convention: the centre of the top-left pixel is (0, 0)), ``R`` (3, 3) and ``t`` (3,) float64 the
estimated relative pose of the source frames (``X1 = R @ X0 + t``, t a unit vector), ``R0``, ``R1``
(3, 3) the rectifying rotations (``X0' = R0 @ X0``, ``X1' = R1 @ X1``; identity in a raw dataset),
``sequence``, ``frame0``, ``frame1`` (str), ``num_inliers`` (int), weakrect's ``H0``, ``H1``,
``K_source`` when stored, and every other stored attribute (``rotation_source``, ...) in ``attrs``.
"""

from __future__ import annotations

import dataclasses
import operator
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py

from ..errors import DatasetError
from .manifest import load_manifest
from .reader import PairRef, list_pairs
from .shards import PairRecord, read_pair

_RECORD_FIELDS = frozenset(f.name for f in dataclasses.fields(PairRecord)) - {"attrs"}


def to_record(pair: dict[str, Any]) -> PairRecord:
    """A :class:`PairRecord` of a pair as ``shards.read_pair`` returns it; stored names that are not
    fields of the record (optional attributes, extra datasets) go to ``attrs``. Raises DatasetError
    when a required field of the schema is missing."""
    fields = {k: v for k, v in pair.items() if k in _RECORD_FIELDS}
    try:
        return PairRecord(**fields, attrs={k: v for k, v in pair.items() if k not in _RECORD_FIELDS})
    except TypeError as exc:  # a required dataset or attribute is missing
        missing = sorted(f.name for f in dataclasses.fields(PairRecord) if f.name not in pair and f.name != "attrs")
        raise DatasetError(f"pair lacks {', '.join(missing) or 'required fields'}: {exc}") from exc


class PairReader:
    """The pairs named by ``refs``, in that order, read lazily from their HDF5 shards.

    ``reader[i]`` is pair ``i`` as a :class:`PairRecord` (negative indices count from the end),
    ``reader.read(i)`` the same pair as the dict ``shards.read_pair`` gives, ``len(reader)`` the
    number of pairs, and iteration yields every pair in order. Shards stay open (read-only, one
    handle per shard per process) until :meth:`close` or the end of a ``with`` block. Raises
    DatasetError when a shard or a pair cannot be read. Not safe to share between threads.
    """

    def __init__(self, refs: Sequence[PairRef]):
        self.refs: list[PairRef] = list(refs)
        self._files: dict[str, h5py.File] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, index: int) -> PairRecord:
        return to_record(self.read(index))

    def __iter__(self) -> Iterator[PairRecord]:
        for i in range(len(self.refs)):
            yield self[i]

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_files"] = {}  # h5py handles do not pickle; the unpickled copy opens its own
        return state

    def close(self) -> None:
        """Close this process's shard handles (a later read opens them again)."""
        if os.getpid() == self._pid:
            for f in self._files.values():
                f.close()
        self._files = {}

    def _file(self, path: str) -> h5py.File:
        if os.getpid() != self._pid:  # forked: the parent's handles are not ours to use or close
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(path)
        if f is None:
            try:
                f = self._files[path] = h5py.File(path, "r")
            except OSError as exc:
                raise DatasetError(f"shard {path} is unreadable: {exc}") from exc
        return f

    def read(self, index: int) -> dict[str, Any]:
        """Pair ``index`` as ``shards.read_pair`` returns it: a dict of numpy arrays and python
        scalars keyed by the stored names."""
        ref = self.refs[operator.index(index)]  # TypeError for a slice, IndexError past the end
        try:
            return read_pair(self._file(ref.shard), ref.group)
        except (OSError, KeyError) as exc:
            raise DatasetError(f"pair {ref.group} of {ref.shard} is unreadable: {exc}") from exc


class WeakrectDataset(PairReader):
    """One weakrect dataset folder (``OUT/manifest.json`` + ``OUT/shards/*.h5``): its manifest and
    its pairs in manifest order (see :class:`PairReader` for access)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        #: the dataset's ``manifest.json`` as a dict (format, version, config, shards, totals, ...)
        self.manifest: dict[str, Any] = load_manifest(self.path)
        super().__init__(list_pairs([self.path]))

    @property
    def sequences(self) -> list[str]:
        """The names of the sequences that have pairs, in order of first appearance."""
        return list(dict.fromkeys(r.sequence for r in self.refs))

    def __repr__(self) -> str:
        return f"WeakrectDataset({str(self.path)!r}, {len(self)} pairs)"


def open_dataset(path: str | os.PathLike) -> WeakrectDataset:
    """Open the weakrect dataset written to ``path`` by ``weakrect preprocess``.

    Reads and checks the manifest and lists the pairs of every shard (in manifest order, as
    ``reader.list_pairs`` does); images are read only when a pair is indexed. Raises DatasetError
    when ``path`` is not a finished weakrect dataset or a shard is unreadable::

        with open_dataset("out") as ds:
            pair = ds[0]  # PairRecord: pair.image0 (H, W, 3) uint8, pair.K, pair.R, pair.t, ...
    """
    return WeakrectDataset(path)
