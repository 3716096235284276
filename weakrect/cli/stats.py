"""`weakrect stats`: rotational versus translational flow of a source's pairs (the paper's Fig. 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from ..io.intrinsics import parse_distortion_option, parse_intrinsics_option
from ..stats import run_stats
from ..stats.measure import skip_note
from .app import main


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)


def table(stats: dict[str, Any], compare: dict[str, Any] | None = None) -> str:
    """Per-sequence and total figures of a stats.json (and another run's total) as a text table."""
    rows = [("", "pairs", "rot deg", "trans m", "rot flow px", "trans flow px", "depth parallax px")]

    def row(label: str, s: dict[str, Any]) -> tuple:
        return (
            label,
            str(s["num_pairs"]),
            _fmt(s["rotation_deg_mean"]),
            _fmt(s["translation_m_mean"], ".4f"),
            _fmt(s["rot_flow_px_mean"]),
            _fmt(s["trans_flow_px_mean"]),
            _fmt(s.get("depth_parallax_px_mean")),  # absent from older stats.json
        )

    for name, s in stats["sequences"].items():
        rows.append(row(name, s))
    rows.append(row(f"total ({stats['source']})", stats))
    if compare:
        rows.append(row(f"compare ({compare['source']})", compare))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) if c == 0 else v.rjust(w) for c, (v, w) in enumerate(zip(r, widths))) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


@main.command("stats", context_settings={"show_default": True})
@click.argument("source", type=click.Path(path_type=str))
@click.option(
    "--out", required=True, type=click.Path(path_type=str, file_okay=False), help="Folder for stats.json and stats.png."
)
@click.option(
    "--gt-root",
    type=click.Path(path_type=str),
    default=None,
    help="Raw sequences with ground truth of a weakrect dataset SOURCE: measure the rectified ground truth.",
)
@click.option(
    "--every",
    type=click.IntRange(min=1),
    default=10,
    help="Raw sources: key frame every N frames (by frame index, as preprocess --every); pairs are adjacent key "
    "frames, those whose frame lacks ground truth skipped and counted.",
)
@click.option(
    "--depth-scale",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Depth PNG units per metre (default: 1000 for 7-Scenes, 5000 for TUM, 256 for KITTI).",
)
@click.option(
    "--num-samples", type=click.IntRange(min=0), default=2000, help="Random valid-depth pixels per pair (0 = all)."
)
@click.option("--seed", default=0, help="Seed of the pixel sampling.")
@click.option("--bins", type=click.IntRange(min=1), default=30, help="Histogram bins.")
@click.option(
    "--max-flow",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Histogram upper edge in source px (default: from the data).",
)
@click.option("--max-pairs", type=click.IntRange(min=0), default=0, help="Measure at most N pairs (0 = all).")
@click.option(
    "--intrinsics",
    default=None,
    help="fx,fy,cx,cy or a 3x3 file for raw sequences (default: each sequence's file, as preprocess reads it); "
    "with --gt-root only needed for pairs that store no K_source.",
)
@click.option(
    "--distortion",
    default=None,
    help="k1,k2,p1,p2[,k3] (OpenCV's model) of raw sequences, removed from their matches as preprocess "
    "--distortion removes it (a dataset's comes from its manifest).",
)
@click.option(
    "--compare",
    type=click.Path(path_type=str),
    default=None,
    help="Another run's stats.json to overlay in the figure and the table (both in source px).",
)
@click.option("--label", default=None, help="Name of this run in the figure (default: from the source kind).")
def stats_command(
    source: str,
    out: str,
    gt_root: str | None,
    every: int,
    depth_scale: float | None,
    num_samples: int,
    seed: int,
    bins: int,
    max_flow: float | None,
    max_pairs: int,
    intrinsics: str | None,
    distortion: str | None,
    compare: str | None,
    label: str | None,
) -> None:
    """Rotational vs translational flow of SOURCE's pairs (the paper's Fig. 3), into OUT.

    \b
    SOURCE is detected:
      raw sequences with ground truth (7-Scenes, TUM RGB-D, KITTI poses.txt): adjacent key frames
      a weakrect dataset with --gt-root: the ground truth left in the rectified cameras
      a dataset or raw sequences without ground truth: matched inliers, re-estimated rotation

    Flows are in source-frame pixels whatever the source: a dataset's pairs are measured in the stored
    images and scaled by the source/stored focal-length ratio, so a run over raw 640x480 frames and one
    over the 320x256 pairs made from them (--compare) are on one scale; stats.json says so
    ("flow_unit": "source_px"). A dataset is measured with the matching, pose and --distortion settings
    of its manifest.

    Writes OUT/stats.json, OUT/stats.png and prints a table.
    """
    K = parse_intrinsics_option(intrinsics) if intrinsics else None
    result = run_stats(
        source,
        out,
        compare_path=compare,
        label=label,
        gt_root=gt_root,
        every=every,
        num_samples=num_samples,
        seed=seed,
        depth_scale=depth_scale,
        bins=bins,
        max_flow=max_flow,
        max_pairs=max_pairs,
        intrinsics=K,
        distortion=parse_distortion_option(distortion) if distortion else None,
    )
    cmp = result.pop("_compare")
    click.echo(table(result, cmp))
    click.echo("flows in source-frame pixels")
    if result.get("num_skipped"):
        click.echo(f"{skip_note(result['skipped_pairs'])}; each is listed in stats.json's skipped_pairs")
    if result["input"] == "dataset" and result["source"] == "matches":
        points = [p["num_points"] for p in result["pairs"] if p.get("num_points")]
        click.echo(
            "rotation re-estimated from the stored images' own matches (median "
            f"{int(np.median(points)) if points else 0} inliers a pair): that estimate's error can exceed the "
            "rotation rectification left, the more so the smaller the images; --gt-root RAW_ROOT measures "
            "the ground truth left instead"
        )
    click.echo(f"wrote {Path(out) / 'stats.json'} and {Path(out) / 'stats.png'}")
