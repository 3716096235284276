"""The work of one task, run in a worker process: SIFT of a chunk of key frames (a feature task),
or a unit's candidate pairs through matching, pose, filter and rectification into its shard."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..dataset import shards
from ..io.frames import check_frame_size, read_frame
from . import features, filters, graph, matching, pair
from .config import PreprocessConfig
from .matching import MatchingConfig
from .sampling import Unit, pair_seed


@dataclass
class UnitTask:
    """All a worker needs to run one unit; plain data so it pickles to any backend."""

    unit: Unit
    key_names: dict[int, str]  # the unit's key frames only: a task stays small however long the sequence
    key_paths: dict[int, str]
    image_size: tuple[int, int]
    K: np.ndarray
    distortion: np.ndarray | None
    config: PreprocessConfig
    shard_path: str
    shard_rel: str
    fingerprint: str
    feature_cache: str | None = None  # folder shared by the units of a sequence (SIFT once per key frame)
    matcher: str = "float32"  # ratio-test engine (exact either way: not part of the configuration)
    phase: str = "all"  # "all" (pairwise), or a graph run's "poses" then "warp" (see run_unit)
    pose_cache: str | None = None  # the unit's cached two-view results (graph runs)
    graph_rotations: dict[tuple[int, int], np.ndarray | None] | None = None  # phase "warp": R_ij per pair


@dataclass
class FeatureTask:
    """SIFT of a chunk of one sequence's key frames into its feature cache, ahead of its units.

    Units that find a frame's features missing (its chunk still in flight) compute them themselves,
    so a feature task is never a dependency, only work taken off the units.
    """

    sequence: str
    keys: list[int]
    key_paths: list[str]
    image_size: tuple[int, int]
    config: MatchingConfig
    feature_cache: str
    matcher: str = "float32"


def run_task(task: UnitTask | FeatureTask) -> dict[str, Any]:
    """Run one task of the stream (what the backends execute)."""
    if task.matcher != "float32":
        # Load the engine with a worker's first task, whatever it is: loky takes a worker's memory
        # after its first task as the reference, and restarts a worker that grows 300 MB past it.
        matching.engine(task.matcher)
    return run_features(task) if isinstance(task, FeatureTask) else run_unit(task)


def run_features(task: FeatureTask) -> dict[str, Any]:
    """Extract and cache the SIFT features of a chunk of key frames; returns its statistics."""
    cv2.setNumThreads(1)
    timings = Counter()
    corrupt = []
    for key, path in zip(task.keys, task.key_paths):
        if (
            features.load_cached(task.feature_cache, key) is None
            and features.extract(
                task.feature_cache, key, Path(path), task.image_size, task.sequence, task.config, timings
            )[0]
            is None
        ):
            corrupt.append(key)
    return {
        "kind": "features",
        "sequence": task.sequence,
        "frames": len(task.keys),
        "corrupt": corrupt,
        "timings": dict(timings),
    }


class _Frames:
    """A unit's key frames: features from the cache (or extracted), images decoded only when a pair
    reaches the warp."""

    def __init__(self, task: UnitTask, timings: Counter) -> None:
        self.task, self.timings = task, timings
        self.features: dict[int, matching.Features | None] = {}
        self.images: dict[int, np.ndarray | None] = {}
        self.corrupt: set[str] = set()

    def feature(self, key: int) -> matching.Features | None:
        if key not in self.features:
            task = self.task
            path = Path(task.key_paths[key])
            found = features.load_cached(task.feature_cache, key)
            if found is None:
                found, image = features.extract(
                    task.feature_cache,
                    key,
                    path,
                    task.image_size,
                    task.unit.sequence,
                    task.config.matching,
                    self.timings,
                )
                if image is not None:
                    self.images[key] = image
            if found is None:
                self.corrupt.add(task.key_names[key])
            else:
                if not any(task.image_size):  # no key frame header was readable
                    task.image_size = found.image_size
                check_frame_size(path, found.image_size, task.image_size, task.unit.sequence)
            self.features[key] = found
        return self.features[key]

    def image(self, key: int) -> np.ndarray | None:
        if key not in self.images:
            t0 = time.perf_counter()
            image = read_frame(Path(self.task.key_paths[key]))
            self.timings["decode"] += time.perf_counter() - t0
            if image is None:
                self.corrupt.add(self.task.key_names[key])
            else:
                check_frame_size(
                    self.task.key_paths[key],
                    (image.shape[1], image.shape[0]),
                    self.task.image_size,
                    self.task.unit.sequence,
                )
            self.images[key] = image
        return self.images[key]


def run_unit(task: UnitTask) -> dict[str, Any]:
    """Process one unit; returns its statistics (JSON-ready).

    Phase ``all`` (``--rotations pairwise``): each pair through matching, pose, filter and warp
    into the unit's shard. Phase ``poses`` (graph runs, first): each pair's two-view result into the
    unit's pose cache, nothing stored yet. Phase ``warp`` (graph runs, after the sequence's
    averaging): each pair from its cached matches with the graph rotation into the shard.
    """
    cv2.setNumThreads(1)  # parallelism comes from joblib, one task per worker
    timings = Counter()
    unit = task.unit
    frames = _Frames(task, timings)
    if task.phase == "warp":
        views, corrupt = graph.load_views(task.pose_cache)
        frames.corrupt.update(corrupt)
    else:
        for key in unit.keys:
            frames.feature(key)
        views = {(i, j): _two_view(task, i, j, frames, timings) for i, j in unit.pairs}
    if task.phase == "poses":
        t0 = time.perf_counter()
        graph.save_views(task.pose_cache, unit.pairs, list(views.values()), task.fingerprint, sorted(frames.corrupt))
        timings["write"] += time.perf_counter() - t0
        return {
            "kind": "poses",
            "sequence": unit.sequence,
            "unit": unit.index,
            "candidate_pairs": unit.num_pairs,
            "corrupt_frames": sorted(frames.corrupt),
            "timings": dict(timings),
        }

    records: list[shards.PairRecord] = []
    rejected = Counter()
    by_gap: dict[int, Counter] = {}  # key-frame gap j - i -> candidates, kept and each rejection
    for i, j in unit.pairs:
        view = views[(i, j)]
        if task.phase == "warp":
            t0 = time.perf_counter()
            R_graph = task.graph_rotations.get((i, j)) if task.graph_rotations else None
            seed = pair_seed(unit.sequence, task.key_names[i], task.key_names[j])
            pose, reason = pair.graph_pose(view, R_graph, task.K, task.config, seed)
            timings["pose"] += time.perf_counter() - t0
        else:
            pose, reason = pair.pairwise_pose(view), view.reason
        record = None
        if pose is not None:
            record, reason = pair.warp(
                view,
                pose,
                lambda i=i, j=j: (frames.image(i), frames.image(j)),
                task.K,
                task.distortion,
                task.image_size,
                task.config,
                (unit.sequence, task.key_names[i], task.key_names[j]),
                timings,
            )
        gap = by_gap.setdefault(j - i, Counter())
        gap["candidates"] += 1
        if record is None:
            rejected[reason] += 1
            gap[reason] += 1
        else:
            records.append(record)
            gap["kept"] += 1

    t0 = time.perf_counter()
    stats = {
        "fingerprint": task.fingerprint,
        "sequence": unit.sequence,
        "unit": unit.index,
        "anchors": [unit.start, unit.stop],
        "candidate_pairs": unit.num_pairs,
        "kept_pairs": len(records),
        "rejected": dict(sorted(rejected.items())),
        "corrupt_frames": sorted(frames.corrupt),
        "by_gap": {str(g): dict(sorted(c.items())) for g, c in sorted(by_gap.items())},
    }
    shards.write_shard(task.shard_path, records, stats, task.config.shards.compression)
    timings["write"] += time.perf_counter() - t0
    return {**stats, "kind": "unit", "shard": task.shard_rel, "timings": dict(timings), "reused": False}


def _two_view(task: UnitTask, i: int, j: int, frames: _Frames, timings: Counter) -> pair.TwoView:
    f0, f1 = frames.feature(i), frames.feature(j)
    if f0 is None or f1 is None:
        empty = np.zeros((0, 2))
        return pair.TwoView(0, empty, empty, reason=filters.CORRUPT_FRAME)
    seed = pair_seed(task.unit.sequence, task.key_names[i], task.key_names[j])
    return pair.two_view(f0, f1, task.K, task.distortion, task.image_size, task.config, seed, task.matcher, timings)
