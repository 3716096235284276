"""Walking a dataset's pairs and splitting them into train and validation sets (no torch here).

Split rule: sequences are ranked by the SHA-1 of their name; the first ``round(val_fraction * n)``
are validation (at least one when ``val_fraction > 0`` and there are two or more sequences; never
all). It depends only on the names, so it is the same across runs, machines and ``weakrect export``.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import h5py

from .. import shards
from ..errors import DatasetError


@dataclass(frozen=True)
class PairRef:
    """Where one pair lives: shard file, group path inside it, and its sequence name."""

    shard: str
    group: str
    sequence: str


def walk_pairs(dataset: str | os.PathLike) -> Iterator[tuple[h5py.File, Path, str]]:
    """Yield ``(open shard, shard path, group)`` for every pair in manifest order, keeping one shard
    open at a time (closed when the walk ends). Raises DatasetError for unreadable shards."""
    current: tuple[Path, h5py.File] | None = None
    try:
        for path, group in shards.iter_pair_refs(dataset):
            if current is None or current[0] != path:
                if current is not None:
                    current[1].close()
                current = (path, h5py.File(path, "r"))
            yield current[1], path, group
    except OSError as exc:
        raise DatasetError(f"cannot read dataset {dataset}: {exc}") from exc
    finally:
        if current is not None:
            current[1].close()


def sequence_of(h5: h5py.File, group: str) -> str:
    value = h5[group].attrs.get("sequence", "")
    return value.decode() if isinstance(value, bytes) else str(value)


def list_pairs(datasets: Iterable[str | os.PathLike]) -> list[PairRef]:
    """Every pair of the given weakrect datasets, in manifest order."""
    return [PairRef(str(path), group, sequence_of(h5, group)) for d in datasets for h5, path, group in walk_pairs(d)]


def validation_sequences(sequences: Iterable[str], val_fraction: float) -> set[str]:
    """The sequences held out for validation (see the module docstring for the rule)."""
    names = sorted(set(sequences), key=lambda s: (hashlib.sha1(s.encode()).hexdigest(), s))
    if val_fraction <= 0 or len(names) < 2:
        return set()
    count = min(max(1, round(val_fraction * len(names))), len(names) - 1)
    return set(names[:count])


def split_pairs(refs: Sequence[PairRef], val_fraction: float) -> tuple[list[PairRef], list[PairRef]]:
    """(train, val) pairs by sequence."""
    val = validation_sequences((r.sequence for r in refs), val_fraction)
    return [r for r in refs if r.sequence not in val], [r for r in refs if r.sequence in val]
