"""`weakrect preprocess`: its options (derived from PreprocessConfig), progress bars and summary."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import click

from ..config import to_dict, to_toml
from ..errors import InputError, NothingKeptError
from ..hardware import usable_cores
from ..io.intrinsics import parse_distortion_option, parse_intrinsics_option
from ..preprocess import PreprocessConfig, preprocess, resolve_config
from ..preprocess.config import DEFAULT_PRESET, ExecutionConfig, presets
from ..preprocess.filters import REASONS
from . import ui
from .app import main
from .options import GroupedCommand, config_options, pop_config_layers

log = logging.getLogger("weakrect")

TITLES = {
    "sampling": "Input",
    "matching": "Matching",
    "pose": "Pose",
    "rectify": "Rectification",
    "filter": "Filter",
    "shards": "Output",
    "execution": "Execution",
}


def _size(value: str) -> dict[str, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError as exc:
        raise InputError(f"--size {value!r}: expected WxH, e.g. 320x256") from exc
    return {"width": w, "height": h}


@main.command(
    "preprocess",
    cls=GroupedCommand,
    groups={
        "size": TITLES["rectify"],
        "intrinsics": TITLES["sampling"],
        "distortion": TITLES["sampling"],
        "overwrite": TITLES["shards"],
        "quiet": TITLES["execution"],
        "print_config": "Configuration",
    },
)
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=str))
@click.argument("output", metavar="OUTPUT", type=click.Path(path_type=str))
@config_options(PreprocessConfig, presets(), DEFAULT_PRESET, TITLES)
@click.option("--size", default=None, metavar="WxH", help="Shorthand for --width W --height H.")
@click.option(
    "--intrinsics",
    help="fx,fy,cx,cy or a 3x3 file, for every sequence (default: each sequence's cam.txt / camera-intrinsics.txt).",
)
@click.option("--distortion", help="k1,k2,p1,p2[,k3] (OpenCV's model), removed inside the rectification warp.")
@click.option("--overwrite", is_flag=True, help="Replace an OUTPUT made with another configuration.")
@click.option("--print-config", is_flag=True, help="Print the resolved settings as TOML and exit.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars (the summary is still printed).")
@click.pass_context
def preprocess_command(
    ctx: click.Context,
    input_path: str,
    output: str,
    size: str | None,
    intrinsics: str | None,
    distortion: str | None,
    overwrite: bool,
    print_config: bool,
    quiet: bool,
    **settings: Any,
) -> None:
    """Turn raw sequences under INPUT into a dataset of weakly rectified pairs in OUTPUT."""
    preset, layers = pop_config_layers(settings, PreprocessConfig)
    if size:
        layers.insert(-1, {"rectify": _size(size)})  # explicit --width / --height still win
    config = resolve_config(preset, *layers)
    if print_config:
        click.echo(to_toml(to_dict(config), f"weakrect preprocess settings (preset {preset})"), nl=False)
        return
    _warn_ignored_execution(config.execution)
    K = parse_intrinsics_option(intrinsics) if intrinsics else None
    dist = parse_distortion_option(distortion) if distortion else None
    ctx.meta["interrupt_hint"] = "Finished units are kept; run the same command again to resume."
    ctx.meta["failure_hint"] = ctx.meta["interrupt_hint"]
    t0 = time.monotonic()
    with ui.ProgressDisplay(enabled=not quiet) as display:
        bar = PreprocessProgress(display)
        manifest = preprocess(
            input_path, output, config, intrinsics=K, distortion=dist, overwrite=overwrite, progress=bar, preset=preset
        )
    print_summary(
        manifest,
        elapsed=time.monotonic() - t0,
        processed=bar.processed,
        reused=bar.reused_pairs,
        workers=workers_text(config.execution, bar.workers),
    )
    check_kept(manifest, output)


def check_kept(manifest: dict[str, Any], output: str) -> None:
    """A run that kept no pair fails (exit 1; 2 when the input formed no candidate pair), after its
    summary has said why: a pipeline must not go on to train on an empty dataset. OUTPUT keeps the
    (complete, empty) dataset that says so."""
    totals = manifest["totals"]
    if totals["kept_pairs"]:
        return
    if not totals["candidate_pairs"]:
        raise InputError(
            f"no candidate pairs: every sequence was skipped (above), so {output} holds no pair; "
            "give longer sequences or take the key frames closer (--every)"
        )
    raise NothingKeptError(
        f"no pair was kept: all {totals['candidate_pairs']} candidate pairs were rejected (the reasons "
        f"above), so {output} holds an empty dataset"
    )


def workers_text(execution: ExecutionConfig, ran: int | None = None) -> str:
    """Where the units ran, for the summary: ``2 workers (all cores)``, ``in this process``, ...;
    ``ran``: the workers the run used (the plan's, fewer than asked when it had fewer tasks)."""
    if execution.backend == "dask":
        return f"on the Dask cluster {execution.scheduler}"
    if execution.backend == "sequential":
        return "in this process"
    asked = usable_cores() if execution.jobs == -1 else execution.jobs
    jobs = asked if ran is None else ran
    if jobs == 1:
        return "in this process" + (" (one task)" if asked > 1 else "")
    if jobs < asked:
        return f"{jobs} workers (one per task)"
    return f"{jobs} workers" + (" (all cores)" if execution.jobs == -1 else "")


def _warn_ignored_execution(execution: ExecutionConfig) -> None:
    """Say so when the backend chosen ignores a setting (a warning, not an error: a configuration fed
    back from a cluster run holds its scheduler, and a local rerun of it only changes the backend)."""
    if execution.scheduler and execution.backend != "dask":
        log.warning("--scheduler %s is ignored: it applies to --backend dask only", execution.scheduler)
    if execution.backend == "sequential" and execution.jobs not in (1, -1):
        log.warning("--jobs %d is ignored: --backend sequential runs one task at a time", execution.jobs)


class PreprocessProgress:
    """The ``progress(event, **info)`` callback of :func:`weakrect.preprocess.preprocess`, drawn on a
    :class:`ui.ProgressDisplay`: key frames decoded from videos, SIFT on key frames, pairs done with
    their rate and ETA. It also counts what the summary needs (pairs processed by this run and
    reused from an earlier one). Events it does not know are ignored, and so are missing fields."""

    def __init__(self, display: ui.ProgressDisplay) -> None:
        self.display = display
        self.processed = self.kept = self.reused_pairs = 0
        self.units = self.units_done = 0
        self._video: int | None = None
        self._features: int | None = None
        self._pairs: int | None = None
        self._poses: int | None = None
        self.display_total_pairs: int | None = None
        self.workers: int | None = None  # what the plan says will run the tasks
        self._handlers: dict[str, Callable[[dict[str, Any]], None]] = {
            "video": self._on_video,
            "plan": self._on_plan,
            "features": self._on_features,
            "poses": self._on_poses,
            "graph": self._on_graph,
            "unit": self._on_unit,
            "done": self._on_done,
        }

    def __call__(self, event: str, **info: Any) -> None:
        handler = self._handlers.get(event)
        if handler is not None:
            handler(info)

    def _on_video(self, info: dict[str, Any]) -> None:
        text = f"decoding {info.get('sequence', 'video')}"
        frames = int(info.get("frames", 0) or 0)
        if self._video is None:
            self._video = self.display.add_task(text, total=None, completed=frames)
        else:
            self.display.update(self._video, completed=frames, description=text)

    def _on_plan(self, info: dict[str, Any]) -> None:
        if self._video is not None:
            self.display.remove(self._video)
            self._video = None
        pairs, self.reused_pairs = int(info.get("pairs", 0)), int(info.get("reused_pairs", 0))
        self.display_total_pairs = pairs
        self.units, self.units_done = int(info.get("units", 0)), int(info.get("reused_units", 0))
        self.workers = info.get("workers")
        if self.units_done:
            log.info("resuming: %d of %d units already done", self.units_done, self.units)
        if not self.display.is_live:
            self.display.message(
                f"{info.get('sequences', '?')} sequence(s): {pairs} candidate pairs in {self.units} units"
                + (f", {self.reused_pairs} pairs done before" if self.reused_pairs else "")
            )
        frames = int(info.get("feature_frames", 0) or 0)
        if frames:
            self._features = self.display.add_task("SIFT key frames", total=frames)
        self.kept = int(info.get("reused_kept", 0) or 0)  # the summary's kept count includes them too
        # the pairs bar starts with its own work (the first warps: the first finished unit, or with
        # --rotations graph the first averaging), so its rate and ETA are not those of the SIFT and
        # two-view phases before it
        if self._pairs is not None:  # an event before the plan made it (not in a run: its events come after)
            self.display.update(self._pairs, total=pairs, completed=self.reused_pairs)

    def _pairs_task(self) -> int:
        if self._pairs is None:
            self._pairs = self.display.add_task(
                "pairs", total=self.display_total_pairs or 0, completed=self.reused_pairs, info=self._info()
            )
        return self._pairs

    def _on_features(self, info: dict[str, Any]) -> None:
        if self._features is not None:
            self.display.update(self._features, advance=int(info.get("frames", 0) or 0))

    def _on_poses(self, info: dict[str, Any]) -> None:
        # --rotations graph: two-view poses of every unit come first, then the warps (the pairs bar)
        if self._poses is None:
            total = self.display_total_pairs
            self._poses = self.display.add_task("two-view poses", total=total)
        self.display.update(self._poses, advance=int(info.get("candidate_pairs", 0) or 0))

    def _on_graph(self, info: dict[str, Any]) -> None:
        self._pairs_task()
        if not self.display.is_live:
            self.display.message(
                f"{info.get('sequence', '?')}: rotation averaging placed {info.get('frames', '?')} of "
                f"{info.get('key_frames', '?')} key frames in {float(info.get('seconds', 0.0)):.2f} s"
            )

    def _on_unit(self, info: dict[str, Any]) -> None:
        self.processed += int(info.get("candidate_pairs", 0) or 0)
        self.kept += int(info.get("kept_pairs", 0) or 0)
        self.units_done += 1
        self.display.update(self._pairs_task(), advance=int(info.get("candidate_pairs", 0) or 0), info=self._info())

    def _on_done(self, info: dict[str, Any]) -> None:
        self.display.stop()

    def _info(self) -> str:
        return f"kept {self.kept}, units {self.units_done}/{self.units}"


# reason: (column, what it means)
REASON_TEXT = {
    "corrupt_frame": ("corrupt", "a frame is corrupt or unreadable"),
    "too_few_matches": ("matches", "too few GMS matches"),
    "estimation_failed": ("failed", "estimation failed"),
    "too_few_inliers": ("inliers", "too few inliers"),
    "low_inlier_ratio": ("inl.ratio", "low inlier ratio"),
    "degenerate": (
        "ambiguous",
        "the rotation is ambiguous (a planar view, a second RANSAC finds another pose, or the inliers crowd a "
        "small patch of the frame)",
    ),
    "graph_inconsistent": ("graph", "the pair's matches contradict the rotation the sequence graph gives it"),
    "low_parallax": ("parallax", "too little translation (near-pure rotation or static)"),
    "crop_too_small": ("crop", "overlap crop too small"),
    "aspect_distorted": ("aspect", "crop too stretched"),
}
SHORT = {reason: column for reason, (column, _) in REASON_TEXT.items()}


def _shown_reasons(totals: dict[str, Any]) -> list[str]:
    """The reasons that dropped any pair: the known ones in the pipeline's order, then any other."""
    rejected = totals.get("rejected", {})
    ordered = list(REASONS) + [r for r in rejected if r not in REASONS]
    return [r for r in ordered if rejected.get(r, 0)]


def print_summary(
    manifest: dict[str, Any],
    elapsed: float | None = None,
    processed: int = 0,
    reused: int = 0,
    workers: str | None = None,
) -> None:
    """The end-of-run table: per sequence, what was kept, what was dropped and why (a column for each
    reason that dropped any pair); then the time and rate of the run, skipped sequences, corrupt
    frames and hints."""
    t = manifest.get("totals")
    if not isinstance(t, dict) or not isinstance(manifest.get("sequences"), list):
        # a manifest with only what CONVENTIONS.md requires (another tool's): no per-sequence counts
        pairs = sum(entry["num_pairs"] for entry in manifest["shards"])
        ui.echo(f"{pairs} pairs in {len(manifest['shards'])} shard(s); the manifest holds no per-sequence summary")
        return
    reasons = _shown_reasons(t)
    table = ui.table(
        ["sequence", "frames", "keys", "pairs", "kept", "dropped"] + [REASON_TEXT.get(r, (r, r))[0] for r in reasons]
    )

    def row(name: str, s: dict[str, Any]) -> list[Any]:
        rejected = s.get("rejected", {})
        return [
            name,
            s["frames"],
            s["key_frames"],
            s["candidate_pairs"],
            s["kept_pairs"],
            s["candidate_pairs"] - s["kept_pairs"],
        ] + [rejected.get(r, 0) for r in reasons]

    sequences = manifest["sequences"]
    for i, s in enumerate(sequences):
        ui.add_row(table, row(s["name"], s), end_section=i == len(sequences) - 1)
    ui.add_row(table, row("total", t), style="bold")
    ui.print_table(table)

    kept, candidates = t["kept_pairs"], t["candidate_pairs"]
    ui.echo(
        f"kept {kept} of {candidates} candidate pairs ({100.0 * kept / max(candidates, 1):.0f}%) "
        f"in {len(manifest['shards'])} shard(s)",
        style="bold green" if kept else "bold red",
    )
    if elapsed is not None:
        rate = processed / elapsed if elapsed > 0 else 0.0
        took = f"{elapsed:.1f} s" + (f" ({ui.hms(elapsed)})" if elapsed >= 60 else "")
        line = f"elapsed {took}: {processed} pairs processed, {rate:.1f} pairs/s"
        if reused:
            line += f"; {reused} reused from an earlier run"
        if workers:
            line += f"; {workers}"
        ui.echo(line)
    for s in sequences:
        if s["skipped"]:
            ui.echo(f"skipped {s['name']}: {s['skipped']}", style="yellow")
        if s["corrupt_frames"]:
            more = " ..." if len(s["corrupt_frames"]) > 5 else ""
            ui.echo(
                f"{s['name']}: {len(s['corrupt_frames'])} corrupt frame(s) skipped: "
                f"{', '.join(s['corrupt_frames'][:5])}{more}",
                style="yellow",
            )
    if reasons:
        ui.echo(
            "dropped because: "
            + ", ".join(f"{REASON_TEXT.get(r, (r, r))[0]} = {REASON_TEXT.get(r, (r, r))[1]}" for r in reasons),
            style="dim",
        )
    for hint in manifest.get("hints", []):
        ui.echo(f"hint: {hint}", style="yellow")
