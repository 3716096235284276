"""The OUTPUT folder's policy: what may be reused, what is refused, where shards and caches go, and the
lock that keeps a second run out of a folder a run is working in.

Layout besides the dataset itself (``manifest.json``, ``shards/``)::

    OUT/.weakrect-run.json            the fingerprint of the run that owns the folder
    OUT/.weakrect/run.lock            flock()ed by the run working in OUT; says which run that is
    OUT/.weakrect/videos/<seq>.json   per video: its fingerprint, key frames and frame count (kept)
    OUT/.work/features/<seq>/         SIFT cache of a run in progress (dropped when done)
    OUT/.work/frames/<seq>/           decoded video key frames of a run in progress (dropped when done)
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

from ..dataset import shards
from ..dataset.manifest import MANIFEST
from ..errors import InputError, OutputMismatchError
from ..io import atomic
from ..io.frames import safe_name
from ..io.lock import LOCK_FILE, RUN_FILE, STATE_DIR, WORK_DIR, RunLock, acquire_lock  # noqa: F401 (OUTPUT's lock)
from .sampling import Unit

log = logging.getLogger("weakrect")

CACHE_KINDS = ("features", "frames", "poses")


def prepare_output(
    out: Path, fp: str, overwrite: bool, version: str, identity: dict[str, Any] | None = None
) -> RunLock:
    """Claim OUTPUT for the run with fingerprint ``fp`` and return its lock, held until the run ends
    (OutputBusyError while another run holds it): refuse another configuration's dataset unless
    ``overwrite`` (then clear it), refuse a foreign non-empty folder, and drop partial files.
    ``identity`` (what ``fp`` is the fingerprint of) is kept in the run file, so that a later
    refusal can say what changed (:func:`identity_changes`)."""
    run_file = out / RUN_FILE
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    ours = {out / RUN_FILE, out / MANIFEST, out / shards.SHARD_DIR, out / WORK_DIR, out / STATE_DIR}
    entries = list(out.iterdir()) if out.is_dir() else []
    # a folder holding only weakrect's own entries is ours (a run stopped before it claimed the
    # folder leaves only the lock; an older --overwrite stopped half-way, its shards without a run file)
    if entries and not run_file.is_file() and not (out / MANIFEST).is_file() and not set(entries) <= ours:
        raise InputError(
            f"output {out} is a non-empty folder that is not a weakrect dataset; choose an empty or new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    lock = acquire_lock(out)
    try:
        recorded = json.loads(run_file.read_text()) if run_file.is_file() else {}
        previous = recorded.get("fingerprint")
        if previous != fp and (run_file.is_file() or (out / MANIFEST).is_file()) and not overwrite:
            changes = identity_changes(recorded.get("identity"), identity) if identity is not None else []
            what = f" ({'; '.join(changes[:6])}{' ...' if len(changes) > 6 else ''})" if changes else ""
            raise OutputMismatchError(
                f"output {out} holds a dataset made with a different configuration or input (or by another "
                f"weakrect version){what}; pass --overwrite to replace it, or choose another OUTPUT"
            )
        if previous != fp:
            # the manifest first (no dataset may look complete), the run file last: an --overwrite
            # killed half-way leaves a folder that is still recognised as weakrect's, and cleared again
            for path in [out / MANIFEST, out / shards.SHARD_DIR, out / WORK_DIR, out / STATE_DIR / "videos", run_file]:
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        shard_dir = out / shards.SHARD_DIR
        for partial in shard_dir.glob("*" + shards.PARTIAL_SUFFIX) if shard_dir.is_dir() else []:
            partial.unlink()
        if not run_file.is_file() or (identity is not None and "identity" not in recorded):
            atomic.write_json(
                run_file, {"fingerprint": fp, "weakrect": version, **({"identity": identity} if identity else {})}
            )
    except BaseException:
        lock.release()
        raise
    return lock


def identity_changes(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """What differs between a run's recorded identity and this one's, in words (empty when the old
    one was not recorded): the format or version, each changed setting, and each sequence added,
    gone or changed (its frames, K, distortion, path, or its video: content, or only its
    modification time)."""
    if not isinstance(old, dict):
        return []
    changes = [
        f"{key} {old.get(key)} -> {new.get(key)}"
        for key in ("format_version", "weakrect_version")
        if old.get(key) != new.get(key)
    ]

    def flat(values: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(values, dict):
            return {prefix.rstrip("."): values}
        return {k: v for key, value in values.items() for k, v in flat(value, f"{prefix}{key}.").items()}

    before, after = flat(old.get("config") or {}), flat(new.get("config") or {})
    changes += [
        f"{k} {before.get(k)!r} -> {after.get(k)!r}"
        for k in sorted(set(before) | set(after))
        if before.get(k) != after.get(k)
    ]
    was = {s["name"]: s for s in old.get("sequences") or [] if isinstance(s, dict) and "name" in s}
    now = {s["name"]: s for s in new.get("sequences") or []}
    changes += [f"sequence {n} is new" for n in now if n not in was]
    changes += [f"sequence {n} is gone" for n in was if n not in now]
    for name in (n for n in now if n in was):
        a, b = was[name], now[name]
        if a.get("video") != b.get("video"):
            va, vb = a.get("video") or {}, b.get("video") or {}
            same_content = {k: v for k, v in va.items() if k != "mtime_ns"} == {
                k: v for k, v in vb.items() if k != "mtime_ns"
            }
            changes.append(
                f"sequence {name}: its video's modification time only (same size and content hash)"
                if same_content
                else f"sequence {name}: its video changed"
            )
        fields = [k for k in ("path", "kind", "frames", "frame_files", "K", "distortion") if a.get(k) != b.get(k)]
        if fields:
            changes.append(
                f"sequence {name}: its {', '.join('frames on disk' if f == 'frame_files' else f for f in fields)}"
            )
    return changes


def _shard_stem(sequence: str) -> str:
    return f"{shards.SHARD_DIR}/{safe_name(sequence)}"


def shard_rel(sequence: str, unit: Unit) -> str:
    """A unit's shard, relative to OUTPUT."""
    return f"{_shard_stem(sequence)}.u{unit.index:05d}.h5"


def sequence_finished(out: Path, sequence: str, num_keys: int) -> bool:
    """Whether every candidate pair of a sequence with ``num_keys`` key frames is in a finished shard of
    the run that owns OUTPUT (its fingerprint in the run file): every anchor key frame that has a
    partner is covered by a shard's anchors. Reads only the shards' unit attributes."""
    try:
        fp = json.loads((out / RUN_FILE).read_text())["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    covered: set[int] = set()
    for path in out.glob(f"{_shard_stem(sequence)}.u*.h5"):
        try:
            attrs = shards.read_unit_attrs(path)
        except Exception:  # an unreadable shard is redone, never trusted
            return False
        if attrs.get("fingerprint") != fp or attrs.get("sequence") != sequence:
            return False
        start, stop = attrs["anchors"]
        covered.update(range(start, stop))
    return covered.issuperset(range(num_keys - 1))


def video_record_path(out: Path, sequence: str) -> Path:
    """``OUTPUT/.weakrect/videos/<sequence>.json``: a video's key frames and frame count, kept across runs
    (see :func:`weakrect.io.video.read_key_frame_record`)."""
    return out / STATE_DIR / "videos" / f"{safe_name(sequence)}.json"


def cache_dir(out: Path, kind: str, sequence: str | None = None) -> Path:
    """``OUTPUT/.work/<kind>/<sequence>``: the ``features`` or video ``frames`` cache of a sequence."""
    base = out / WORK_DIR / kind
    return base if sequence is None else base / safe_name(sequence)


def drop_caches(out: Path, sequence: str | None = None) -> None:
    """Delete a finished sequence's caches, or (``sequence`` None) every cache of a finished run. The run
    lock and the video records (``OUTPUT/.weakrect``) are kept."""
    if sequence is None:
        shutil.rmtree(out / WORK_DIR, ignore_errors=True)
        return
    for kind in CACHE_KINDS:
        shutil.rmtree(cache_dir(out, kind, sequence), ignore_errors=True)
