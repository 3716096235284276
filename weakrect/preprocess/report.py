"""What a run did: the manifest (per-sequence counts, rejections and the configuration) and, when
most pairs fall to one reason that a setting would fix, a hint naming that setting."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..config import to_dict
from ..dataset import shards
from ..io.frames import natural_key
from . import filters, rectify
from .config import PreprocessConfig

# A reason "dominates" a run when it rejects at least this share of the candidate pairs.
DOMINANT_SHARE = 0.5
# A key-frame gap "works" when at least this share of its candidate pairs is kept.
GOOD_GAP_SHARE = 0.5
# Stored sizes are suggested in multiples of this (what depth networks' encoders divide by).
SIZE_STEP = 32


def build_manifest(
    plans: list,
    results: list[dict[str, Any]],
    seq_units: dict[str, list[str]],
    config: PreprocessConfig,
    fp: str,
    input_path: str,
    options: dict[str, Any],
) -> dict[str, Any]:
    """The manifest of a finished run from its sequence plans and every unit's statistics."""
    by_shard = {r["shard"]: r for r in results}
    sequences, shard_list = [], []
    totals: Counter = Counter()
    by_gap: dict[int, Counter] = {}
    for plan in plans:
        name = plan.sequence.name
        rejected, corrupt = Counter(), set(getattr(plan, "unreadable", []))
        cand = kept = 0
        for rel in seq_units[name]:
            r = by_shard[rel]
            cand += r["candidate_pairs"]
            kept += r["kept_pairs"]
            rejected.update(r["rejected"])
            corrupt.update(r["corrupt_frames"])
            for gap, counts in r.get("by_gap", {}).items():  # absent in shards of weakrect 0.1's first layout
                by_gap.setdefault(int(gap), Counter()).update(counts)
            shard_list.append({"path": rel, "num_pairs": r["kept_pairs"], "sequence": name, "unit": r["unit"]})
        entry = {
            "name": name,
            "kind": plan.sequence.kind,
            "path": str(plan.sequence.path),
            "intrinsics": plan.sequence.intrinsics_source,
            "image_size": list(plan.image_size) if plan.image_size else None,
            "frames": plan.num_frames,
            "key_frames": len(plan.key_names),
            "candidate_pairs": cand,
            "kept_pairs": kept,
            "rejected": {reason: int(rejected.get(reason, 0)) for reason in filters.REASONS},
            "corrupt_frames": sorted(corrupt, key=natural_key),
            "skipped": plan.skipped,
            "graph": getattr(plan, "graph", None),
        }
        sequences.append(entry)
        for key in ("frames", "key_frames", "candidate_pairs", "kept_pairs"):
            totals[key] += entry[key]
        for reason, n in entry["rejected"].items():
            totals["rejected." + reason] += n
        totals["corrupt_frames"] += len(corrupt)
        totals["skipped_sequences"] += plan.skipped is not None
    keys = ("frames", "key_frames", "candidate_pairs", "kept_pairs", "corrupt_frames", "skipped_sequences")
    summary = {
        **{k: int(totals[k]) for k in keys},
        "rejected": {reason: int(totals["rejected." + reason]) for reason in filters.REASONS},
        "by_gap": {str(g): {k: int(v) for k, v in sorted(c.items())} for g, c in sorted(by_gap.items())},
    }
    # the frames of the sequences that lost the most pairs to a stretched crop first: the size hint's
    worst = sorted(sequences, key=lambda s: -s["rejected"].get(filters.ASPECT_DISTORTED, 0))
    sizes = [tuple(s["image_size"]) for s in worst if s["image_size"]]
    return {
        "format": shards.FORMAT,
        "version": shards.VERSION,
        "weakrect_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "fingerprint": fp,
        "num_pairs": int(totals["kept_pairs"]),
        "config": to_dict(config),
        "input": str(Path(input_path).resolve()),
        "options": options,
        "shards": shard_list,
        "sequences": sequences,
        "totals": summary,
        "hints": hints(summary, config, sizes),
    }


def hints(totals: dict[str, Any], config: PreprocessConfig, image_sizes: list[tuple[int, int]]) -> list[str]:
    """Advice when one rejection reason takes most candidate pairs and a setting would fix it."""
    candidates = totals["candidate_pairs"]
    if not candidates:
        return []
    reason, count = max(totals["rejected"].items(), key=lambda item: item[1])
    if count < DOMINANT_SHARE * candidates:
        return []
    share = f"{count} of {candidates} candidate pairs ({100 * count / candidates:.0f} %)"
    wide = bool(image_sizes) and float(np.median([w / h for w, h in image_sizes])) > 2.0
    kitti = " (or --preset kitti, for driving video)" if wide else ""
    if reason == filters.ASPECT_DISTORTED and image_sizes:
        w, h = image_sizes[0]  # the frames that lost the most pairs to it
        height = config.rectify.height
        width = rectify.width_at_aspect((w, h), height, SIZE_STEP)
        others = sorted({(ow, oh) for ow, oh in image_sizes if abs(np.log((ow / oh) / (w / h))) > 0.1})
        apart = (
            f"; the other sequences' frames ({', '.join(f'{ow}x{oh}' for ow, oh in others)}) have another "
            "aspect, and one run stores one size: run each aspect apart"
            if others
            else ""
        )
        return [
            f"{share} were rejected because their crop is stretched too far to fit the stored size "
            f"{config.rectify.width}x{height} (frames are {w}x{h}): store them at the frames' aspect, "
            f"--width {width} --height {height}{kitti}{apart}"
        ]
    if reason in (filters.TOO_FEW_MATCHES, filters.TOO_FEW_INLIERS, filters.LOW_INLIER_RATIO, filters.CROP_TOO_SMALL):
        good = [
            int(g)
            for g, c in totals.get("by_gap", {}).items()
            if c.get("candidates") and c.get("kept", 0) >= GOOD_GAP_SHARE * c["candidates"]
        ]
        every, k = config.sampling.every, config.sampling.k
        what = reason.replace("_", " ")
        if good and max(good) < k:
            return [
                f"{share} were rejected for {what}; pairs up to {max(good)} key frames apart keep most of "
                f"theirs: the key frames are too far apart for the motion, pair fewer of them, "
                f"--k {max(good)}"
                + (f", or take them closer together, --every {max(1, every // 2)}" if every > 1 else "")
                + kitti
            ]
        if not good and every > 1:
            return [
                f"{share} were rejected for {what}, even pairs of neighbouring key frames: the key frames "
                f"are too far apart for the motion, take them closer, --every {max(1, every // 3)}{kitti}"
            ]
    if reason == filters.LOW_PARALLAX:
        return [
            f"{share} were rejected for too little translation: the key frames are too close for the "
            f"motion, take them further apart, --every {2 * config.sampling.every} (unless the camera stood "
            f"still: a tripod, or frames repeated when a clip was extracted at a higher frame rate)"
        ]
    return []
