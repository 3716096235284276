"""`weakrect preprocess`: raw sequences -> sharded HDF5 dataset of weakly rectified pairs.

The run, stage by stage:

1. discover and validate every input sequence (``weakrect.io``) before anything is written;
2. subsample key frames and cut each sequence into work units of candidate pairs (``sampling``);
3. claim OUTPUT (``output``): a finished shard made by the same configuration is reused;
4. SIFT once per key frame in feature tasks ahead of the units (``features``);
5. per unit, in a worker (``worker``, one pair at a time through ``pair``): matching
   (``matching``), pose (``pose``), validity filter (``filters``), rectification, crop and resize
   (``rectify``), one shard written atomically. With ``--rotations graph`` step 5 is
   split: each unit's two-view results are cached first, each sequence's pair graph is averaged
   (``graph``), then each unit is warped with the graph's rotations into its shard;
6. the manifest, written last (``report``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import hardware
from .._version import __version__
from ..config import fingerprint, to_dict
from ..dataset import shards
from ..dataset.manifest import load_manifest, write_manifest
from ..dataset.verify import check_shard
from ..errors import DatasetError, InputError, WeakrectError
from ..io import video
from ..io.frames import dim_high_bit_depth, image_size_from_header
from ..io.intrinsics import OFF_CENTRE, SCALE_K_HINT, off_centre, principal_point_outside
from ..io.sequences import Sequence, discover_sequences
from . import graph, output
from .backends import run_tasks
from .config import PreprocessConfig, resolve_config
from .features import feature_path
from .report import build_manifest
from .sampling import Unit, key_frame_indices, work_units
from .worker import FeatureTask, UnitTask

log = logging.getLogger("weakrect")

STAGES = ("decode", "sift", "match", "gms", "pose", "warp", "write")
FEATURE_CHUNK = 4  # key frames per feature task
# --matcher auto takes an accelerated engine from this many candidate pairs per worker. bf16 loads
# torch's library without importing torch (about 0.25 s of a worker's CPU) and saves about 11 ms a
# pair; int8 imports torch (about 1.5 s a worker, as much again in this process for its self-test)
# and saves about 14 ms (bench/matchers.py on the Xeon: bf16 the faster on 200 to 2,000 frames; on
# an AMD EPYC with AVX-512, whose bf16 MKL does not accelerate, int8 saved 25-29 ms a pair)
AUTO_MIN_PAIRS_PER_WORKER = {"bf16": 30, "int8": 200}
NATIVE = {"bf16": hardware.mkl_has_native_bf16, "int8": hardware.cpu_has_native_int8}  # auto needs these


@dataclass
class SequencePlan:
    """A validated sequence with its key frames, ready to be cut into units."""

    sequence: Sequence
    key_names: list[str]  # frame names relative to the sequence folder ("000120" for videos)
    key_paths: list[Path]  # where each key frame is read from (the video cache for videos)
    num_frames: int
    image_size: tuple[int, int] | None
    skipped: str | None = None
    unreadable: list[str] = field(default_factory=list)  # a video's key frames that did not decode
    graph: dict[str, Any] | None = None  # --rotations graph: what the averaging placed (manifest)


@dataclass
class SequenceWork:
    """What is left to do for one sequence: its units without a reusable shard, and the key frames
    whose features are not cached yet."""

    plan: SequencePlan
    feature_cache: str
    units: list[Unit]
    feature_keys: list[int]
    # --rotations graph: every unit of the sequence (the averaging needs its whole graph), those
    # whose two-view results are not cached yet, and where they are cached
    all_units: list[Unit] | None = None
    pose_units: list[Unit] | None = None
    pose_cache: str | None = None

    @property
    def num_tasks(self) -> int:
        return len(self.units) + len(self.pose_units or []) + -(-len(self.feature_keys) // FEATURE_CHUNK)


def capped_jobs(jobs: int, tasks: int) -> int:
    """``--jobs`` (-1: one per usable core) capped at the run's ``tasks``, but never below two when
    more than one was asked for (the work stays in worker processes)."""
    asked = hardware.usable_cores() if jobs == -1 else jobs
    return asked if asked <= 1 or tasks >= asked else max(tasks, 2)


def plan_sequences(seqs: list[Sequence], every: int) -> list[SequencePlan]:
    """Select key frames and check frame sizes; videos are checked to decode (frames cached later)."""
    plans = []
    for seq in seqs:
        if seq.kind == "frames":
            names = [seq.frames[i] for i in key_frame_indices(len(seq.frames), every)]
            paths = [seq.path / n for n in names]
            sizes: dict[tuple[int, int], list[Path]] = {}
            for path in paths:
                got = image_size_from_header(path)
                if got is not None:  # else decoded later; a corrupt frame is skipped with a warning
                    sizes.setdefault(got, []).append(path)
            _refuse_mixed_sizes(seq.name, sizes)
            if paths and (top := dim_high_bit_depth(paths[0])) is not None:
                log.warning(
                    "%s: its frames are 16-bit PNGs whose values stay below 4096 (%s: at most %d), 12-bit or "
                    "less data; weakrect reads 16-bit frames as 8-bit (value / 256), so they decode nearly "
                    "black (at most %d of 255) and match poorly: convert them to 8-bit over their own range first",
                    seq.name,
                    paths[0].name,
                    top,
                    top >> 8,
                )
            size = next(iter(sizes), None)
            plans.append(SequencePlan(seq, names, paths, len(seq.frames), size))
        else:
            plans.append(SequencePlan(seq, [], [], 0, video.probe_video_size(seq.path)))
    _check_principal_points(plans)
    return plans


def _refuse_mixed_sizes(sequence: str, sizes: dict[tuple[int, int], list[Path]]) -> None:
    """InputError (mixed frame sizes) naming each size of a sequence's key frames, the most common
    first, with how many key frames have it and the odd ones' files."""
    if len(sizes) < 2:
        return
    ranked = sorted(sizes.items(), key=lambda item: -len(item[1]))
    listed = "; ".join(
        f"{len(paths)} {w}x{h} ({', '.join(p.name for p in paths[:3])}{', ...' if len(paths) > 3 else ''})"
        for (w, h), paths in ranked
    )
    raise InputError(
        f"sequence {sequence!r} has mixed frame sizes among its key frames: {listed}; "
        f"every frame of a sequence must have its camera's size"
    )


def _check_principal_points(plans: list[SequencePlan]) -> None:
    """InputError naming every sequence whose K puts the principal point outside its frames."""
    bad = []
    for plan in plans:
        problem = None if plan.image_size is None else principal_point_outside(plan.sequence.K, plan.image_size)
        if problem:
            bad.append(f"{plan.sequence.name}: {problem} (K from {plan.sequence.intrinsics_source})")
        elif plan.image_size is not None and off_centre(plan.sequence.K, plan.image_size) > OFF_CENTRE:
            K = plan.sequence.K
            log.warning(
                "sequence %r: the principal point (%g, %g) lies %.0f %% from the centre of its %dx%d frames "
                "(K from %s): if K is for another image size or orientation, every pair's rotation is wrong",
                plan.sequence.name,
                K[0, 2],
                K[1, 2],
                100 * off_centre(K, plan.image_size),
                *plan.image_size,
                plan.sequence.intrinsics_source,
            )
    if bad:
        raise InputError(
            f"{len(bad)} sequence(s) have intrinsics for another image size:\n  "
            + "\n  ".join(bad)
            + f"\n{SCALE_K_HINT}"
        )


def _cache_video(plan: SequencePlan, every: int, out: Path, progress: Callable[..., None]) -> None:
    """Decode a video's key frames once into the lossless cache (streamed; resumable), and count all
    its frames. A video whose every candidate pair already has a finished shard of this run is not
    decoded again: its key frames and frame count come from its record (tied to the video's
    fingerprint, kept in OUTPUT across runs)."""
    name = plan.sequence.name
    cache = output.cache_dir(out, "frames", name)
    record = output.video_record_path(out, name)
    known = video.read_key_frame_record(record, plan.sequence.path, every)
    if known is not None and output.sequence_finished(out, name, len(known[0])):
        names, count = known  # every unit is reused: no key frame is read, so none is decoded
    else:
        names, count = video.cache_key_frames(
            plan.sequence.path,
            every,
            plan.image_size,
            cache,
            lambda n: progress("video", sequence=name, frames=n),
            record,
        )
    plan.key_names = names
    plan.key_paths = [video.cached_frame_path(cache, n) for n in names]
    plan.num_frames = count
    plan.unreadable = video.recorded_unreadable(record)


def _frames_fingerprint(sequence: Sequence) -> str:
    """A frame folder's frames as they are on disk: a hash of each one's name, size and modification
    time, so frames re-extracted under the same names are not taken for the old ones."""
    digest = hashlib.sha1()
    for name in sequence.frames:
        try:
            st = (sequence.path / name).stat()
        except OSError as exc:
            raise InputError(f"cannot read frame {sequence.path / name}: {exc}") from exc
        digest.update(f"{name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


def _identity(plans: list[SequencePlan], config: PreprocessConfig) -> dict[str, Any]:
    """What decides a dataset's content: the configuration, the input sequences and the format. A
    video is known by its content too (size, modification time, hash of its ends), not its path alone,
    and a frame folder by its frames' sizes and modification times."""
    return {
        "format_version": shards.VERSION,
        "weakrect_version": __version__,
        "config": config.identity(),
        "sequences": [
            {
                "name": p.sequence.name,
                "kind": p.sequence.kind,
                "path": str(p.sequence.path.resolve()),
                "frames": p.sequence.frames if p.sequence.kind == "frames" else None,
                "K": p.sequence.K.tolist(),
                "distortion": None if p.sequence.distortion is None else np.asarray(p.sequence.distortion).tolist(),
                **({"video": video.video_fingerprint(p.sequence.path)} if p.sequence.kind == "video" else {}),
                **({"frame_files": _frames_fingerprint(p.sequence)} if p.sequence.kind == "frames" else {}),
            }
            for p in plans
        ],
    }


def _noop_progress(event: str, **info: Any) -> None:
    pass


def _reusable(path: Path, fp: str) -> dict[str, Any] | None:
    """A finished shard's unit statistics when it was made by the run ``fp`` and every pair of it
    reads back (checksums included); anything else is deleted, to be made again."""
    if not path.is_file():
        return None
    try:
        attrs = shards.read_unit_attrs(path)
        count, _ = check_shard(path)  # inspect's own check of every pair
        if count != int(attrs.get("kept_pairs", count)):
            raise DatasetError(f"it holds {count} pairs, its unit says {attrs['kept_pairs']}")
    except Exception as exc:  # an unreadable or damaged shard is redone, never trusted
        log.warning("redoing %s: %s", path.name, exc)
        attrs = None
    if attrs and attrs.get("fingerprint") == fp:
        return attrs
    path.unlink()
    return None


def _plan_work(out: Path, plans: list[SequencePlan], config: PreprocessConfig, fp: str):
    """Split each sequence into units; returns the reused units' statistics, the work left, and each
    sequence's shards. A sequence too short to pair is marked skipped."""
    reused, work = [], []
    seq_units: dict[str, list[str]] = {}
    use_graph = config.pose.rotations == "graph"
    for plan in plans:
        name = plan.sequence.name
        seq_units[name] = []
        units = work_units(name, len(plan.key_names), config.sampling)
        if not units:
            plan.skipped = (
                f"too short to form a pair ({len(plan.key_names)} key frame(s) at --every {config.sampling.every})"
            )
            log.warning("sequence %r skipped: %s", name, plan.skipped)
            continue
        pending = []
        for unit in units:
            rel = output.shard_rel(name, unit)
            seq_units[name].append(rel)
            attrs = _reusable(out / rel, fp)
            if attrs is not None:
                reused.append({**attrs, "shard": rel, "timings": {}, "reused": True})
            else:
                pending.append(unit)
        if pending:
            cache = str(output.cache_dir(out, "features", name))
            w = SequenceWork(plan, cache, pending, [])
            posing = pending
            if use_graph:
                # the averaging needs the two-view results of every unit, finished ones included
                w.pose_cache = str(output.cache_dir(out, "poses", name))
                w.all_units = units
                w.pose_units = posing = [
                    u for u in units if graph.load_summary(graph.pose_cache_path(w.pose_cache, u.index), fp) is None
                ]
            # SIFT once per key frame, in chunks ahead of the sequence's units (resumed runs keep the cache)
            w.feature_keys = sorted({k for u in posing for k in u.keys if not feature_path(cache, k).is_file()})
            work.append(w)
    return reused, work, seq_units


def _unit_task(
    out: Path, w: SequenceWork, unit: Unit, config: PreprocessConfig, fp: str, matcher: str, phase: str, rotations=None
) -> UnitTask:
    plan = w.plan
    rel = output.shard_rel(plan.sequence.name, unit)
    return UnitTask(
        unit,
        {k: plan.key_names[k] for k in unit.keys},
        {k: str(plan.key_paths[k]) for k in unit.keys},
        plan.image_size or (0, 0),
        plan.sequence.K,
        plan.sequence.distortion,
        config,
        str(out / rel),
        rel,
        fp,
        w.feature_cache,
        matcher,
        phase,
        None if w.pose_cache is None else str(graph.pose_cache_path(w.pose_cache, unit.index)),
        rotations,
    )


def _task_stream(
    out: Path, work: list[SequenceWork], config: PreprocessConfig, fp: str, matcher: str
) -> Iterator[FeatureTask | UnitTask]:
    """Each sequence's feature tasks, then its unit tasks (pairwise) or its units' two-view tasks
    (graph runs), made one at a time as the backend asks."""
    for w in work:
        plan = w.plan
        name, size = plan.sequence.name, plan.image_size or (0, 0)
        for c in range(0, len(w.feature_keys), FEATURE_CHUNK):
            keys = w.feature_keys[c : c + FEATURE_CHUNK]
            yield FeatureTask(
                name, keys, [str(plan.key_paths[k]) for k in keys], size, config.matching, w.feature_cache, matcher
            )
        if w.pose_units is None:
            for unit in w.units:
                yield _unit_task(out, w, unit, config, fp, matcher, "all")
        else:
            for unit in w.pose_units:
                yield _unit_task(out, w, unit, config, fp, matcher, "poses")


def _keep_finished_graphs(out: Path, plans: list[SequencePlan], pending: set[str]) -> None:
    """The averaging's summary (``graph`` in the manifest) of each sequence whose shards are all reused,
    from the manifest the same configuration wrote before (OUTPUT held another one's is cleared
    first): nothing of the sequence runs again, and its pose caches are gone."""
    try:
        previous = load_manifest(out)
        graphs = {s["name"]: s.get("graph") for s in previous.get("sequences", [])}
    except (DatasetError, TypeError, KeyError, AttributeError):
        return  # no finished run before (or an unreadable manifest, rewritten at the end)
    for plan in plans:
        if plan.sequence.name not in pending and plan.graph is None:
            plan.graph = graphs.get(plan.sequence.name)


def _average(w: SequenceWork, config: PreprocessConfig, fp: str) -> dict[str, Any]:
    """Average a sequence's pair graph; returns each pending unit's pair rotations (None: unplaced)."""
    t0 = time.perf_counter()
    summaries = []
    for unit in w.all_units:
        summary = graph.load_summary(graph.pose_cache_path(w.pose_cache, unit.index), fp)
        if summary is None:  # written by this run a moment ago: only a damaged disk gets here
            raise WeakrectError(f"the two-view cache of {w.plan.sequence.name!r} unit {unit.index} is unreadable")
        summaries.append(summary)
    averaged = graph.average_sequence(len(w.plan.key_names), summaries, config)
    rotations = {unit.index: {(i, j): graph.pair_rotation(averaged, i, j) for i, j in unit.pairs} for unit in w.units}
    w.plan.graph = {**averaged["stats"], "key_frames": len(w.plan.key_names), "seconds": time.perf_counter() - t0}
    return rotations


def _choose_matcher(config: PreprocessConfig, pending_pairs: int) -> str:
    """The ratio-test engine of the whole run, decided here once, before any task runs; the manifest
    records it and every worker uses exactly it (a worker that cannot run it fails, never falls back).

    An explicit accelerated engine that this machine cannot run is a MatcherUnavailableError;
    ``auto`` takes bf16, else int8, only where the CPU runs that product natively (``NATIVE``: AMX or
    AVX-512 BF16 on an Intel CPU, MKL picking its kernels by vendor; AMX or VNNI: elsewhere it is
    emulated and slower than float32), only for runs long enough
    to repay loading it and only where it passes its self-test, else float32 (all give identical
    matches).
    """
    from .matching import engine, require_engine

    execution = config.execution
    if execution.matcher in AUTO_MIN_PAIRS_PER_WORKER:
        require_engine(execution.matcher)
        return execution.matcher
    if execution.matcher != "auto":
        return execution.matcher
    jobs = execution.jobs
    workers = hardware.usable_cores() if jobs == -1 else (1 if execution.backend == "dask" else jobs)
    for name, min_pairs in AUTO_MIN_PAIRS_PER_WORKER.items():
        if pending_pairs >= min_pairs * workers and NATIVE[name]() and engine(name) is not None:
            return name
    return "float32"


def preprocess(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike,
    config: PreprocessConfig | None = None,
    intrinsics: np.ndarray | None = None,
    distortion: np.ndarray | None = None,
    overwrite: bool = False,
    progress: Callable[..., None] = _noop_progress,
    preset: str | None = None,
    **execution: Any,
) -> dict[str, Any]:
    """Run the whole pipeline; returns the manifest (also written to OUTPUT/manifest.json).

    ``execution`` overrides settings of ``config.execution`` (``jobs=2``, ``backend="dask"``, ...);
    ``preset`` names the preset ``config`` was resolved from (recorded in the manifest); with no
    ``config`` the settings are that preset's (``resolve_config(preset)``), else the defaults.
    ``progress(event, **info)`` is called with events ``plan``, ``video``, ``features``, ``poses`` (a
    unit's two-view results, graph runs), ``graph`` (a sequence averaged), ``unit`` (a shard
    written) and ``done``. Raises InputError/ConfigError for bad input
    before anything is written.
    """
    if config is None:  # a preset named but not applied would be recorded for settings it never set
        config = resolve_config(preset) if preset else PreprocessConfig()
    if execution:
        values = to_dict(config)
        values["execution"].update(execution)
        config = PreprocessConfig.from_dict(values)
    config.validate()
    out = Path(output_path)
    plans = plan_sequences(discover_sequences(input_path, intrinsics, distortion), config.sampling.every)
    identity = _identity(plans, config)
    fp = fingerprint(identity)
    lock = output.prepare_output(out, fp, overwrite, __version__, identity)  # OUTPUT's lock, held until the run ends
    try:
        return _run(out, plans, config, fp, intrinsics, distortion, overwrite, progress, preset, input_path)
    finally:
        lock.release()


def _run(out, plans, config, fp, intrinsics, distortion, overwrite, progress, preset, input_path) -> dict[str, Any]:
    """The run proper, in OUTPUT claimed and locked by :func:`preprocess`."""
    for plan in plans:
        if plan.sequence.kind == "video":
            _cache_video(plan, config.sampling.every, out, progress)

    reused, work, seq_units = _plan_work(out, plans, config, fp)
    # no more workers than the run has tasks: a worker beyond them only costs its start (--jobs 64 for
    # 2 units: 9.5 s against 1 s); one size for every phase, so loky keeps its pool between them; at
    # least two where more than one was asked for, so the work stays in worker processes
    jobs = capped_jobs(config.execution.jobs, sum(w.num_tasks for w in work))
    _keep_finished_graphs(out, plans, {w.plan.sequence.name for w in work})
    in_flight = Counter({w.plan.sequence.name: w.num_tasks for w in work})
    pending_pairs = sum(u.num_pairs for w in work for u in w.units)
    reused_pairs = sum(r["candidate_pairs"] for r in reused)
    progress(
        "plan",
        units=sum(len(w.units) for w in work) + len(reused),
        reused_units=len(reused),
        pairs=pending_pairs + reused_pairs,
        reused_pairs=reused_pairs,
        reused_kept=sum(r["kept_pairs"] for r in reused),
        sequences=len(plans),
        feature_frames=sum(len(w.feature_keys) for w in work),
        workers=jobs,  # how many workers will run the tasks
    )
    matcher = _choose_matcher(config, pending_pairs)

    results = list(reused)
    execution_cfg = config.execution

    def run(tasks, count: int):
        yield from run_tasks(tasks, count, jobs, execution_cfg.backend, execution_cfg.scheduler)

    warned: set[tuple[str, str]] = set()  # a frame shared by several units is reported once

    def done(result: dict[str, Any]) -> None:
        if result["kind"] == "unit":
            for frame in result["corrupt_frames"]:
                if (result["sequence"], frame) not in warned:
                    warned.add((result["sequence"], frame))
                    log.warning("corrupt or unreadable frame skipped: %s/%s", result["sequence"], frame)
            results.append(result)
        progress(result["kind"], **result)
        in_flight[result["sequence"]] -= 1
        if not in_flight[result["sequence"]]:  # a finished sequence's caches are not needed again
            output.drop_caches(out, result["sequence"])

    first = _task_stream(out, work, config, fp, matcher)
    if config.pose.rotations == "pairwise":
        for result in run(first, sum(in_flight.values())):
            done(result)
    else:
        # two-view results of every unit, then each sequence's averaging, then the warps
        for result in run(first, sum(w.num_tasks - len(w.units) for w in work)):
            done(result)
        warps = []
        for w in work:
            rotations = _average(w, config, fp)
            progress("graph", sequence=w.plan.sequence.name, **w.plan.graph)
            warps += [_unit_task(out, w, u, config, fp, matcher, "warp", rotations[u.index]) for u in w.units]
        for result in run(iter(warps), len(warps)):
            done(result)

    options = {
        "intrinsics": None if intrinsics is None else np.asarray(intrinsics).tolist(),
        "distortion": None if distortion is None else np.asarray(distortion).tolist(),
        "overwrite": overwrite,
        "preset": preset,
        "matcher": matcher,
    }
    manifest = build_manifest(plans, results, seq_units, config, fp, str(input_path), options)
    write_manifest(out, manifest)
    output.drop_caches(out)  # caches of a finished run (features, video key frames)
    progress("done", manifest=manifest)
    return manifest
