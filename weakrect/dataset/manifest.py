"""A dataset's manifest (CONVENTIONS.md): written last and atomically, read and checked first."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ..errors import DatasetError
from ..io import atomic
from ..io.lock import RUN_FILE, STATE_DIR, WORK_DIR
from .shards import FORMAT, SHARD_DIR, VERSION

MANIFEST = "manifest.json"


def write_manifest(out_dir: str | os.PathLike, manifest: dict[str, Any]) -> None:
    """Write ``manifest.json`` atomically (temporary file, fsync, rename)."""
    atomic.write_json(Path(out_dir) / MANIFEST, manifest)


def unfinished_output(folder: str | os.PathLike) -> bool:
    """Whether a folder without a manifest is a ``preprocess`` OUTPUT (its run file, state or work
    folder, or shards): a dataset being made, or whose run was interrupted."""
    folder = Path(folder)
    if not folder.is_dir():
        return False
    marks = [folder / RUN_FILE, folder / STATE_DIR, folder / WORK_DIR]
    return any(m.exists() for m in marks) or any((folder / SHARD_DIR).glob("*.h5"))


def not_a_dataset(folder: str | os.PathLike) -> str:
    """Why ``folder`` (which has no manifest) is not a dataset, and what to do, for a message."""
    if unfinished_output(folder):
        return (
            f"{folder} is not a finished weakrect dataset: no {MANIFEST} (a `weakrect preprocess` into it was "
            "interrupted or is still working; rerun the same command to finish it)"
        )
    return f"{folder} is not a weakrect dataset (no {MANIFEST}); make one with `weakrect preprocess INPUT {folder}`"


def load_manifest(dataset: str | os.PathLike) -> dict[str, Any]:
    """Read and check a dataset's manifest; raises DatasetError when it is missing or foreign."""
    path = Path(dataset) / MANIFEST
    if not path.is_file():
        raise DatasetError(not_a_dataset(dataset))
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is unreadable: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a weakrect-pairs manifest")
    version = manifest.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise DatasetError(f"{path}: 'version' must be a format version (an integer from 1), not {version!r}")
    if version > VERSION:
        raise DatasetError(f"{path} has format version {version}; this weakrect reads up to {VERSION}")
    _check_shards(path, manifest.get("shards"))
    n = manifest.get("num_pairs", 0)
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise DatasetError(f"{path}: 'num_pairs' must be a count of pairs, not {n!r}")
    return manifest


def _check_shards(path: Path, entries: Any) -> None:
    """DatasetError unless ``shards`` is CONVENTIONS.md's list of ``{"path": str, "num_pairs": int}``."""
    if not isinstance(entries, list):
        raise DatasetError(f"{path}: 'shards' must be a list of shard entries, not {type(entries).__name__}")
    for k, entry in enumerate(entries):
        n = entry.get("num_pairs") if isinstance(entry, dict) else None
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("path"), str)
            or not isinstance(n, int)
            or isinstance(n, bool)
            or n < 0
        ):
            raise DatasetError(
                f"{path}: shard entry {k} must hold a 'path' (a string) and 'num_pairs' (a count), not {entry!r}"
            )
