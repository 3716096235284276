"""Temporal subsampling, candidate pairs, and the work units that carry them."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import ClassVar

from ..config import check, setting


def pair_seed(sequence: str, frame0: str, frame1: str, seed: int | None = None) -> int:
    """A pair's own random seed (31 bits), from its sequence's and frames' names, so that a pair is
    measured the same whatever else is in the input and in whatever order it runs. ``preprocess``
    seeds each pair's RANSAC with it; ``stats`` passes its ``--seed`` as ``seed``."""
    key = f"{sequence}\0{frame0}\0{frame1}" if seed is None else f"{seed}\0{sequence}\0{frame0}\0{frame1}"
    return zlib.crc32(key.encode()) & 0x7FFFFFFF


@dataclass(frozen=True)
class SamplingConfig:
    """Which frames become key frames and which key frames are paired."""

    SECTION: ClassVar[str] = "sampling"

    every: int = setting(10, "Key frame every N source frames.")
    k: int = setting(10, "Pair each key frame with its following K key frames.")
    unit_size: int = setting(4, "Anchor key frames per work unit (parallelism and resume granularity).")

    def validate(self) -> None:
        check(self, "every", self.every >= 1, "must be >= 1")
        check(self, "k", self.k >= 1, "must be >= 1")
        check(self, "unit_size", self.unit_size >= 1, "must be >= 1")


def key_frame_indices(num_frames: int, every: int) -> list[int]:
    """Indices of the key frames among ``num_frames`` source frames: 0, every, 2*every, ..."""
    return list(range(0, num_frames, every))


def candidate_pairs(num_keys: int, k: int, anchors: range | None = None) -> list[tuple[int, int]]:
    """Key-frame index pairs (i, j): each anchor i with its following k key frames, i < j."""
    anchors = range(num_keys) if anchors is None else anchors
    return [(i, j) for i in anchors for j in range(i + 1, min(i + k + 1, num_keys))]


@dataclass(frozen=True)
class Unit:
    """A bounded run of anchor key frames [start, stop) of one sequence with their candidate pairs.

    Only the bounds are stored (pairs and keys are derived), so a plan of a very long input stays small.
    """

    sequence: str
    index: int
    start: int
    stop: int
    num_keys: int  # key frames of the whole sequence
    k: int

    @property
    def pairs(self) -> list[tuple[int, int]]:
        return candidate_pairs(self.num_keys, self.k, range(self.start, self.stop))

    @property
    def num_pairs(self) -> int:
        return sum(min(self.k, self.num_keys - 1 - i) for i in range(self.start, self.stop))

    @property
    def keys(self) -> list[int]:
        """Every key-frame index the unit reads (its anchors and their partners)."""
        return list(range(self.start, min(self.stop - 1 + self.k, self.num_keys - 1) + 1))


def work_units(sequence: str, num_keys: int, config: SamplingConfig) -> list[Unit]:
    """Split a sequence's candidate pairs into units of ``unit_size`` anchor key frames."""
    units = []
    for n, start in enumerate(range(0, max(num_keys - 1, 0), config.unit_size)):
        stop = min(start + config.unit_size, num_keys)
        unit = Unit(sequence, n, start, stop, num_keys, config.k)
        if unit.num_pairs:
            units.append(unit)
    return units
