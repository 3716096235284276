"""`weakrect preprocess`: raw sequences -> sharded HDF5 dataset of weakly rectified pairs.

The driver validates every input before any work starts, splits each sequence into work units
(a bounded run of key frames with their candidate pairs), runs the units through joblib (local
processes or a Dask cluster), and writes the manifest last. Each unit writes its own shard
atomically, so an interrupted run resumes by skipping the units whose shard is complete and was
made by the same configuration.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from . import __version__, filters, geometry, matching, rectify, shards, sources
from .config import fingerprint, merge, require, to_dict
from .errors import ConfigError, InputError
from .filters import FilterConfig
from .geometry import PoseConfig
from .matching import MatchingConfig
from .rectify import RectifyConfig
from .shards import ShardConfig
from .sampling import SamplingConfig, Unit, key_frame_indices, work_units

log = logging.getLogger("weakrect")

RUN_FILE = ".weakrect-run.json"
WORK_DIR = ".work"
STAGES = ("decode", "sift", "match", "gms", "pose", "warp", "write")
FEATURE_CHUNK = 4  # key frames per feature task
# --matcher auto takes the int8 engine from this many candidate pairs per worker: its torch import
# costs a worker about 2.7 s, and it saves about 24 ms a pair (make bench, 200 and 2,000 frames)
INT8_MIN_PAIRS_PER_WORKER = 200


@dataclass(frozen=True)
class PreprocessConfig:
    """Every setting that changes what `weakrect preprocess` writes."""

    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    rectify: RectifyConfig = field(default_factory=RectifyConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    shards: ShardConfig = field(default_factory=ShardConfig)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "PreprocessConfig":
        """Strict merge of a nested dict ``{"sampling": {...}, ...}``; unknown keys are errors."""
        parts = {"sampling": SamplingConfig, "matching": MatchingConfig, "pose": PoseConfig,
                 "rectify": RectifyConfig, "filter": FilterConfig, "shards": ShardConfig}
        unknown = sorted(set(values) - set(parts))
        if unknown:
            raise ConfigError(f"unknown config section(s): {', '.join(unknown)}")
        return cls(**{name: merge(kind, values.get(name)) for name, kind in parts.items()})

    def validate(self) -> None:
        for part in (self.sampling, self.matching, self.pose, self.rectify, self.filter, self.shards):
            part.validate()


@dataclass
class SequencePlan:
    """A validated sequence with its key frames, ready to be cut into units."""

    sequence: sources.Sequence
    key_names: list[str]  # frame names relative to the sequence folder ("000120" for videos)
    key_paths: list[Path]  # where each key frame is read from (the video cache for videos)
    num_frames: int
    image_size: tuple[int, int] | None
    skipped: str | None = None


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


# ---------------------------------------------------------------------------------------------
# Work of one unit (runs in a worker process)


def _pair_seed(sequence: str, frame0: str, frame1: str) -> int:
    return zlib.crc32(f"{sequence}\0{frame0}\0{frame1}".encode()) & 0x7FFFFFFF


def run_task(task: "UnitTask | FeatureTask") -> dict[str, Any]:
    """Run one task of the stream (what the backends execute)."""
    if task.matcher == "int8":
        # Load torch with a worker's first task, whatever it is: loky takes a worker's memory after
        # its first task as the reference, and restarts a worker that grows 300 MB past it.
        matching.int8_engine()
    return run_features(task) if isinstance(task, FeatureTask) else run_unit(task)


def run_features(task: FeatureTask) -> dict[str, Any]:
    """Extract and cache the SIFT features of a chunk of key frames; returns its statistics."""
    cv2.setNumThreads(1)
    timings = Counter()
    corrupt = []
    for key, path in zip(task.keys, task.key_paths):
        if _load_cached(task.feature_cache, key) is None and _extract(
                task.feature_cache, key, Path(path), task.image_size, task.sequence, task.config, timings)[0] is None:
            corrupt.append(key)
    return {"kind": "features", "sequence": task.sequence, "frames": len(task.keys), "corrupt": corrupt,
            "timings": dict(timings)}


def _feature_path(cache: str, key: int) -> Path:
    return Path(cache) / f"{key:07d}.npz"


def _load_cached(cache: str | None, key: int) -> matching.Features | None:
    if cache:
        path = _feature_path(cache, key)
        if path.is_file():
            try:
                return matching.load_features(path)
            except (OSError, ValueError, KeyError, EOFError):
                pass  # a damaged cache entry is recomputed
    return None


def _check_size(path: Path, size: tuple[int, int], expected: tuple[int, int], sequence: str) -> None:
    if any(expected) and tuple(size) != tuple(expected):
        raise InputError(
            f"frame {path} is {size[0]}x{size[1]}, but the sequence {sequence!r} has "
            f"{expected[0]}x{expected[1]} frames (mixed frame sizes)")


def _extract(cache: str | None, key: int, path: Path, image_size: tuple[int, int], sequence: str,
             config: MatchingConfig, timings: Counter) -> tuple[matching.Features | None, np.ndarray | None]:
    """Decode a key frame and run SIFT on it, caching the features; (None, None) for a corrupt frame."""
    t0 = time.perf_counter()
    image = sources.read_frame(path)
    timings["decode"] += time.perf_counter() - t0
    if image is None:
        return None, None
    _check_size(path, (image.shape[1], image.shape[0]), image_size, sequence)
    t0 = time.perf_counter()
    features = matching.extract_features(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), config)
    timings["sift"] += time.perf_counter() - t0
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
        matching.save_features(_feature_path(cache, key), features)
    return features, image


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
            features = _load_cached(task.feature_cache, key)
            if features is None:
                features, image = _extract(task.feature_cache, key, path, task.image_size, task.unit.sequence,
                                           task.config.matching, self.timings)
                if image is not None:
                    self.images[key] = image
            if features is None:
                self.corrupt.add(task.key_names[key])
            else:
                if not any(task.image_size):  # no key frame header was readable
                    task.image_size = features.image_size
                _check_size(path, features.image_size, task.image_size, task.unit.sequence)
            self.features[key] = features
        return self.features[key]

    def image(self, key: int) -> np.ndarray | None:
        if key not in self.images:
            t0 = time.perf_counter()
            image = sources.read_frame(Path(self.task.key_paths[key]))
            self.timings["decode"] += time.perf_counter() - t0
            if image is None:
                self.corrupt.add(self.task.key_names[key])
            else:
                _check_size(Path(self.task.key_paths[key]), (image.shape[1], image.shape[0]), self.task.image_size,
                            self.task.unit.sequence)
            self.images[key] = image
        return self.images[key]


def run_unit(task: UnitTask) -> dict[str, Any]:
    """Process one unit and write its shard; returns the unit's statistics (JSON-ready)."""
    cv2.setNumThreads(1)  # parallelism comes from joblib, one task per worker
    timings = Counter()
    unit = task.unit
    frames = _Frames(task, timings)
    for key in unit.keys:
        frames.feature(key)
    records: list[shards.PairRecord] = []
    rejected = Counter()
    for i, j in unit.pairs:
        if frames.feature(i) is None or frames.feature(j) is None:
            rejected[filters.CORRUPT_FRAME] += 1
            continue
        record, reason = _process_pair(task, i, j, frames, timings)
        if record is None:
            rejected[reason] += 1
        else:
            records.append(record)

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
    }
    shards.write_shard(task.shard_path, records, stats, task.config.shards.compression)
    timings["write"] += time.perf_counter() - t0
    return {**stats, "kind": "unit", "shard": task.shard_rel, "timings": dict(timings), "reused": False}


def _process_pair(task: UnitTask, i: int, j: int, frames: _Frames, timings) -> tuple[shards.PairRecord | None, str | None]:
    cfg = task.config
    f0, f1 = frames.feature(i), frames.feature(j)
    t0 = time.perf_counter()
    m = matching.ratio_test_matches(f0, f1, cfg.matching.ratio, task.matcher)
    t1 = time.perf_counter()
    timings["match"] += t1 - t0
    if cfg.matching.gms:
        m = matching.gms_filter(f0, f1, m, cfg.matching)
    timings["gms"] += time.perf_counter() - t1
    if len(m) < cfg.filter.min_matches:
        return None, filters.TOO_FEW_MATCHES

    t0 = time.perf_counter()
    K, dist = task.K, task.distortion
    p0 = rectify.undistort_points(f0.points[m[:, 0]], K, dist)
    p1 = rectify.undistort_points(f1.points[m[:, 1]], K, dist)
    name0, name1 = task.key_names[i], task.key_names[j]
    pose = geometry.estimate_pose(p0, p1, K, task.image_size, cfg.pose, seed=_pair_seed(task.unit.sequence, name0, name1))
    if pose is None:
        timings["pose"] += time.perf_counter() - t0
        return None, filters.ESTIMATION_FAILED
    inl = pose.inlier_mask
    parallax = float(np.median(geometry.rotation_removed_parallax_px(p0[inl], p1[inl], K, pose.R))) if inl.any() else 0.0
    ambiguity = geometry.planar_ambiguity_deg(p0[inl], p1[inl], K, pose.R, pose.t, cfg.pose.max_error_px, cfg.filter.rival_cost_ratio)
    timings["pose"] += time.perf_counter() - t0
    reason = filters.pose_rejection(len(m), pose.num_inliers, ambiguity, parallax, cfg.filter)
    if reason:
        return None, reason

    t0 = time.perf_counter()
    R0, R1 = geometry.rectifying_rotations(pose.R)
    plan = rectify.plan_crop(K, dist, R0, R1, task.image_size, cfg.rectify)
    reason = filters.crop_rejection(plan.crop_fraction, plan.aspect_distortion, cfg.filter) if plan.rect else filters.CROP_TOO_SMALL
    if reason:
        timings["warp"] += time.perf_counter() - t0
        return None, reason
    image0, image1 = frames.image(i), frames.image(j)
    if image0 is None or image1 is None:  # decoded for SIFT earlier, unreadable now
        timings["warp"] += time.perf_counter() - t0
        return None, filters.CORRUPT_FRAME
    out = rectify.rectify_pair(image0, image1, K, dist, R0, R1, plan, cfg.rectify)
    timings["warp"] += time.perf_counter() - t0
    record = shards.PairRecord(
        image0=out.image0, image1=out.image1, K=out.K, R=pose.R, t=pose.t, R0=R0, R1=R1,
        sequence=task.unit.sequence, frame0=name0, frame1=name1, num_inliers=pose.num_inliers,
        H0=out.H0, H1=out.H1, K_source=K,
        attrs={
            "num_matches": int(len(m)),
            "inlier_ratio": float(pose.num_inliers / len(m)),
            "parallax_px": parallax,
            "ambiguity_deg": ambiguity,
            "rotation_deg": geometry.rotation_angle_deg(pose.R),
            "crop": np.asarray(out.crop, dtype=np.int64),
            "crop_fraction": float(out.crop_fraction),
            "aspect_distortion": float(out.aspect_distortion),
        },
    )
    return record, None


# ---------------------------------------------------------------------------------------------
# The driver


def _safe_name(name: str) -> str:
    """A file-name-safe, collision-free form of a sequence name."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "seq"
    return f"{stem[:80]}-{zlib.crc32(name.encode()) & 0xFFFFFFFF:08x}"


def plan_sequences(seqs: list[sources.Sequence], every: int) -> list[SequencePlan]:
    """Select key frames and check frame sizes; videos are checked to decode (frames cached later)."""
    plans = []
    for seq in seqs:
        if seq.kind == "frames":
            names = [seq.frames[i] for i in key_frame_indices(len(seq.frames), every)]
            paths = [seq.path / n for n in names]
            size = None
            for path in paths:
                got = sources.image_size_from_header(path)
                if got is None:
                    continue  # decoded later; a corrupt frame is skipped with a warning
                if size is None:
                    size = got
                elif got != size:
                    raise InputError(f"frame {path} is {got[0]}x{got[1]}, but earlier frames of sequence "
                                     f"{seq.name!r} are {size[0]}x{size[1]} (mixed frame sizes)")
            plans.append(SequencePlan(seq, names, paths, len(seq.frames), size))
        else:
            plans.append(SequencePlan(seq, [], [], 0, _probe_video(seq.path)))
    return plans


def _probe_video(path: Path) -> tuple[int, int]:
    for _, frame in sources.iter_video_frames(path, 1):
        return frame.shape[1], frame.shape[0]
    raise InputError(f"video {path}: no frame could be decoded")


def _cache_video(plan: SequencePlan, every: int, cache: Path, progress) -> None:
    """Decode a video's key frames once into a lossless cache (streamed; resumable)."""
    done = cache / "done.json"
    if done.is_file():
        info = json.loads(done.read_text())
    else:
        cache.mkdir(parents=True, exist_ok=True)
        names, count = [], 0
        for index, frame in sources.iter_video_frames(plan.sequence.path, every):
            if (frame.shape[1], frame.shape[0]) != plan.image_size:
                raise InputError(f"video {plan.sequence.path}: frame {index} changes size (mixed frame sizes)")
            name = sources.video_frame_name(index)
            tmp = cache / f"{name}.tmp.png"
            cv2.imwrite(str(tmp), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            os.replace(tmp, cache / f"{name}.png")
            names.append(name)
            count = index + 1
            progress("video", sequence=plan.sequence.name, frames=count)
        info = {"names": names, "decoded_until": count}
        tmp = cache / "done.json.tmp"
        tmp.write_text(json.dumps(info))
        os.replace(tmp, done)
    plan.key_names = info["names"]
    plan.key_paths = [cache / f"{n}.png" for n in info["names"]]
    plan.num_frames = int(info["decoded_until"])


def _prepare_output(out: Path, fp: str, overwrite: bool) -> None:
    """Refuse to mix configurations in one OUTPUT; clear it on --overwrite; drop partial files."""
    run_file = out / RUN_FILE
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    ours = [out / RUN_FILE, out / shards.MANIFEST, out / shards.SHARD_DIR, out / WORK_DIR]
    if out.is_dir() and any(out.iterdir()):
        if not run_file.is_file() and not (out / shards.MANIFEST).is_file():
            raise InputError(f"output {out} is a non-empty folder that is not a weakrect dataset; choose an empty or new folder")
        previous = json.loads(run_file.read_text()).get("fingerprint") if run_file.is_file() else None
        if previous != fp:
            if not overwrite:
                raise ConfigError(
                    f"output {out} holds a dataset made with a different configuration or input; "
                    f"pass --overwrite to replace it, or choose another OUTPUT")
            for path in ours:
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    for partial in (out / shards.SHARD_DIR).glob("*" + shards.PARTIAL_SUFFIX) if (out / shards.SHARD_DIR).is_dir() else []:
        partial.unlink()


def _identity(plans: list[SequencePlan], config: PreprocessConfig) -> dict[str, Any]:
    return {
        "format_version": shards.VERSION,
        "weakrect_version": __version__,
        "config": to_dict(config),
        "sequences": [
            {"name": p.sequence.name, "kind": p.sequence.kind, "path": str(p.sequence.path.resolve()),
             "frames": p.sequence.frames if p.sequence.kind == "frames" else None,
             "K": p.sequence.K.tolist(),
             "distortion": None if p.sequence.distortion is None else np.asarray(p.sequence.distortion).tolist()}
            for p in plans
        ],
    }


def _noop_progress(event: str, **info: Any) -> None:
    pass


def preprocess(
    input_path: str | os.PathLike,
    output: str | os.PathLike,
    config: PreprocessConfig | None = None,
    intrinsics: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
    jobs: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    overwrite: bool = False,
    progress: Callable[..., None] = _noop_progress,
    matcher: str = "auto",
) -> dict[str, Any]:
    """Run the whole pipeline; returns the manifest (also written to OUTPUT/manifest.json).

    ``progress(event, **info)`` is called with events ``plan``, ``video``, ``features``, ``unit`` and
    ``done``.
    Raises InputError/ConfigError for bad input before anything is written. ``matcher`` picks the
    ratio test's engine (``float32``, ``int8``, or ``auto``: int8 for runs long enough to repay
    loading torch); both give identical output.
    """
    config = config or PreprocessConfig()
    config.validate()
    require(jobs >= 1 or jobs == -1, "--jobs must be >= 1 (or -1 for all cores)")
    require(backend in ("loky", "dask", "sequential"), "--backend must be loky, dask or sequential")
    require(matcher in ("auto",) + matching.ENGINES, "--matcher must be auto, float32 or int8")
    if backend == "dask" and not scheduler:
        raise ConfigError("--backend dask needs --scheduler ADDRESS (e.g. tcp://host:8786)")
    out = Path(output)
    seqs = sources.discover_sequences(input_path, intrinsics, distortion)
    plans = plan_sequences(seqs, config.sampling.every)
    identity = _identity(plans, config)
    fp = fingerprint(identity)
    _prepare_output(out, fp, overwrite)
    run_file = out / RUN_FILE
    if not run_file.is_file():
        run_file.write_text(json.dumps({"fingerprint": fp, "weakrect": __version__}, indent=2) + "\n")

    for plan in plans:
        if plan.sequence.kind == "video":
            _cache_video(plan, config.sampling.every, out / WORK_DIR / "frames" / _safe_name(plan.sequence.name), progress)

    reused, warnings, work = [], [], []
    seq_units: dict[str, list[str]] = {}
    for plan in plans:
        name = plan.sequence.name
        seq_units[name] = []
        cache = str(out / WORK_DIR / "features" / _safe_name(name))
        pending: list[Unit] = []
        units = work_units(name, len(plan.key_names), config.sampling)
        if not units:
            plan.skipped = f"too short to form a pair ({len(plan.key_names)} key frame(s) at --every {config.sampling.every})"
            warnings.append(f"sequence {name!r} skipped: {plan.skipped}")
            continue
        for unit in units:
            rel = _shard_rel(name, unit)
            seq_units[name].append(rel)
            path = out / rel
            if path.is_file():
                try:
                    attrs = shards.read_unit_attrs(path)
                except Exception:  # an unreadable shard is redone, never trusted
                    attrs = None
                if attrs and attrs.get("fingerprint") == fp:
                    reused.append({**attrs, "shard": rel, "timings": {}, "reused": True})
                    continue
                path.unlink()
            pending.append(unit)
        # SIFT once per key frame, in chunks ahead of the sequence's units (resumed runs keep the cache)
        needed = sorted({k for u in pending for k in u.keys if not _feature_path(cache, k).is_file()})
        if pending:
            work.append((plan, cache, pending, needed))
    for w in warnings:
        log.warning(w)
    in_flight = Counter({plan.sequence.name: len(pending) + -(-len(needed) // FEATURE_CHUNK)
                         for plan, _, pending, needed in work})
    pending_pairs = sum(u.num_pairs for _, _, p, _ in work for u in p)
    reused_pairs = sum(r["candidate_pairs"] for r in reused)
    progress("plan", units=sum(len(p) for _, _, p, _ in work) + len(reused), reused_units=len(reused),
             pairs=pending_pairs + reused_pairs, reused_pairs=reused_pairs, sequences=len(plans),
             feature_frames=sum(len(n) for *_, n in work))
    if matcher == "auto":
        workers = (os.cpu_count() or 1) if jobs == -1 else (1 if backend == "dask" else jobs)
        matcher = "int8" if pending_pairs >= INT8_MIN_PAIRS_PER_WORKER * workers else "float32"
    tasks = _task_stream(out, work, config, fp, matcher)  # made as the backend asks for them: a long input's plan stays small

    results = list(reused)
    for result in _run_tasks(tasks, sum(in_flight.values()), jobs, backend, scheduler):
        if result["kind"] == "features":
            progress("features", **result)
        else:
            for frame in result["corrupt_frames"]:
                log.warning("corrupt or unreadable frame skipped: %s/%s", result["sequence"], frame)
            results.append(result)
            progress("unit", **result)
        in_flight[result["sequence"]] -= 1
        if not in_flight[result["sequence"]]:  # a finished sequence's caches are not needed again
            for kind in ("features", "frames"):
                shutil.rmtree(out / WORK_DIR / kind / _safe_name(result["sequence"]), ignore_errors=True)

    manifest = _manifest(out, plans, results, seq_units, config, fp, intrinsics, distortion, jobs, backend,
                         scheduler, overwrite, input_path, matcher)
    shards.write_manifest(out, manifest)
    shutil.rmtree(out / WORK_DIR, ignore_errors=True)  # caches of a finished run (features, video key frames)
    progress("done", manifest=manifest)
    return manifest


def _shard_rel(sequence: str, unit: Unit) -> str:
    return f"{shards.SHARD_DIR}/{_safe_name(sequence)}.u{unit.index:05d}.h5"


def _task_stream(out: Path, work, config: PreprocessConfig, fp: str, matcher: str):
    """Each sequence's feature tasks, then its unit tasks, one at a time."""
    for plan, cache, pending, needed in work:
        name, size = plan.sequence.name, plan.image_size or (0, 0)
        for c in range(0, len(needed), FEATURE_CHUNK):
            keys = needed[c:c + FEATURE_CHUNK]
            yield FeatureTask(name, keys, [str(plan.key_paths[k]) for k in keys], size, config.matching, cache, matcher)
        for unit in pending:
            rel = _shard_rel(name, unit)
            yield UnitTask(unit, {k: plan.key_names[k] for k in unit.keys}, {k: str(plan.key_paths[k]) for k in unit.keys},
                           size, plan.sequence.K, plan.sequence.distortion, config, str(out / rel), rel, fp, cache,
                           matcher)


def _run_tasks(tasks, count: int, jobs: int, backend: str, scheduler: str | None):
    """Run ``count`` tasks from the iterable in order of submission, yielding results as they finish."""
    if not count:
        return
    if backend == "sequential" or (jobs == 1 and backend == "loky"):
        for task in tasks:
            yield run_task(task)
        return
    import joblib

    if backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError as exc:
            raise ConfigError("--backend dask needs the optional extra: pip install 'weakrect[dask]'") from exc
        with Client(scheduler) as client:  # noqa: F841 (joblib's dask backend finds the client)
            with joblib.parallel_config(backend="dask"):
                yield from joblib.Parallel(n_jobs=-1, return_as="generator_unordered")(joblib.delayed(run_task)(t) for t in tasks)
        return
    with joblib.parallel_config(backend="loky", inner_max_num_threads=1):
        yield from joblib.Parallel(n_jobs=jobs, return_as="generator_unordered", pre_dispatch="2*n_jobs")(
            joblib.delayed(run_task)(t) for t in tasks)


def _manifest(out, plans, results, seq_units, config, fp, intrinsics, distortion, jobs, backend,
              scheduler, overwrite, input_path, matcher) -> dict[str, Any]:
    by_shard = {r["shard"]: r for r in results}
    sequences, shard_list = [], []
    totals = Counter()
    for plan in plans:
        name = plan.sequence.name
        rejected, corrupt = Counter(), set()
        cand = kept = 0
        for rel in seq_units[name]:
            r = by_shard[rel]
            cand += r["candidate_pairs"]
            kept += r["kept_pairs"]
            rejected.update(r["rejected"])
            corrupt.update(r["corrupt_frames"])
            shard_list.append({"path": rel, "num_pairs": r["kept_pairs"], "sequence": name, "unit": r["unit"]})
        entry = {
            "name": name, "kind": plan.sequence.kind, "path": str(plan.sequence.path),
            "intrinsics": plan.sequence.intrinsics_source,
            "frames": plan.num_frames, "key_frames": len(plan.key_names),
            "candidate_pairs": cand, "kept_pairs": kept,
            "rejected": {reason: int(rejected.get(reason, 0)) for reason in filters.REASONS},
            "corrupt_frames": sorted(corrupt, key=sources.natural_key),
            "skipped": plan.skipped,
        }
        sequences.append(entry)
        for key in ("frames", "key_frames", "candidate_pairs", "kept_pairs"):
            totals[key] += entry[key]
        for reason, n in entry["rejected"].items():
            totals["rejected." + reason] += n
        totals["corrupt_frames"] += len(corrupt)
        totals["skipped_sequences"] += plan.skipped is not None
    return {
        "format": shards.FORMAT,
        "version": shards.VERSION,
        "weakrect_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "fingerprint": fp,
        "num_pairs": int(totals["kept_pairs"]),
        "config": to_dict(config),
        "input": str(Path(input_path).resolve()),
        "options": {
            "intrinsics": None if intrinsics is None else np.asarray(intrinsics).tolist(),
            "distortion": None if distortion is None else np.asarray(distortion).tolist(),
            "jobs": jobs, "backend": backend, "scheduler": scheduler, "overwrite": overwrite, "matcher": matcher,
        },
        "shards": shard_list,
        "sequences": sequences,
        "totals": {
            **{k: int(totals[k]) for k in ("frames", "key_frames", "candidate_pairs", "kept_pairs", "corrupt_frames", "skipped_sequences")},
            "rejected": {reason: int(totals["rejected." + reason]) for reason in filters.REASONS},
        },
    }
