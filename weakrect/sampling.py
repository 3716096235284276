"""Temporal subsampling, candidate pairs, and the work units that carry them."""

from __future__ import annotations

from dataclasses import dataclass

from .config import require


@dataclass(frozen=True)
class SamplingConfig:
    """Which frames become key frames and which key frames are paired."""

    every: int = 10  # one key frame every N source frames
    k: int = 10  # each key frame is paired with its following k key frames
    unit_size: int = 4  # key frames anchoring one work unit (the unit of parallelism and resume)

    def validate(self) -> None:
        require(self.every >= 1, "--every must be >= 1")
        require(self.k >= 1, "--k must be >= 1")
        require(self.unit_size >= 1, "--unit-size must be >= 1")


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
