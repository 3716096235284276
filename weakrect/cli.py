"""The `weakrect` command line: a thin layer over the library.

Only this module turns typed errors into one clear message and an exit code:
0 success, 1 failure during work, 2 bad input or usage.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import click

from . import __version__
from .errors import InputError, WeakrectError
from .filters import REASONS, FilterConfig
from .geometry import PoseConfig
from .matching import ENGINES, MatchingConfig
from .rectify import RectifyConfig
from .shards import COMPRESSION, ShardConfig
from .sampling import SamplingConfig

log = logging.getLogger("weakrect")


class WeakrectGroup(click.Group):
    """Runs a command and maps weakrect's errors (and Ctrl-C) to a message and an exit code."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except WeakrectError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except KeyboardInterrupt:
            hint = getattr(ctx, "interrupt_hint", None) or ctx.meta.get("interrupt_hint")
            click.echo("\ninterrupted." + (f" {hint}" if hint else ""), err=True)
            sys.exit(130)


@click.group(cls=WeakrectGroup, context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(__version__, prog_name="weakrect")
@click.option("-v", "--verbose", is_flag=True, help="Show debug messages.")
def main(verbose: bool) -> None:
    """Weak rectification of handheld video for self-supervised depth training.

    \b
    preprocess  raw video folders -> sharded HDF5 dataset of rectified pairs
    inspect     verify a dataset, draw a contact sheet
    stats       rotational vs translational flow, before and after rectification
    train/eval  a compact SC-Depth trainer on the shards, and depth evaluation
    export      write a dataset in the layout of the authors' SC-Depth trainer
    """
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s: %(message)s", stream=sys.stderr)
    logging.getLogger("distributed").setLevel(logging.WARNING)


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError as exc:
        raise InputError(f"--size {value!r}: expected WxH, e.g. 320x256") from exc
    return w, h


S, M, P, R, F = SamplingConfig(), MatchingConfig(), PoseConfig(), RectifyConfig(), FilterConfig()


@main.command()
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=str))
@click.argument("output", metavar="OUTPUT", type=click.Path(path_type=str))
@click.option("--intrinsics", help="fx,fy,cx,cy or a 3x3 file, for every sequence (default: each sequence's cam.txt / camera-intrinsics.txt).")
@click.option("--distortion", help="k1,k2,p1,p2[,k3] (OpenCV's model), removed inside the rectification warp.")
@click.option("--every", default=S.every, help="Key frame every N source frames.")
@click.option("--k", "k", default=S.k, help="Pair each key frame with its following K key frames.")
@click.option("--unit-size", default=S.unit_size, help="Anchor key frames per work unit (parallelism and resume granularity).")
@click.option("--max-keypoints", default=M.max_keypoints, help="Strongest SIFT keypoints per frame (0 = all).")
@click.option("--contrast-threshold", default=M.contrast_threshold, help="SIFT contrast threshold.")
@click.option("--ratio", default=M.ratio, help="2-NN ratio test threshold.")
@click.option("--gms/--no-gms", default=M.gms, help="GMS match filtering.")
@click.option("--gms-threshold", default=M.gms_threshold, help="GMS threshold factor (higher keeps fewer).")
@click.option("--max-error", default=P.max_error_px, help="RANSAC inlier threshold, px (Sampson).")
@click.option("--min-trials", default=P.min_num_trials, help="Minimum RANSAC trials.")
@click.option("--max-trials", default=P.max_num_trials, help="Maximum RANSAC trials.")
@click.option("--confidence", default=P.confidence, help="RANSAC confidence.")
@click.option("--ransac-max-points", default=P.ransac_max_points, help="RANSAC on a seeded subset of this many matches (0 = all).")
@click.option("--refine-max-points", default=P.refine_max_points, help="First refinement on a seeded subset of this many inliers (0 = all); the final one uses every tight match.")
@click.option("--seed", default=P.seed, help="RANSAC seed (reruns give identical output).")
@click.option("--size", default=f"{R.width}x{R.height}", help="Stored image size WxH.")
@click.option("--interpolation", type=click.Choice(["linear", "cubic"]), default=R.interpolation, help="Warp interpolation.")
@click.option("--compression", type=click.Choice(list(COMPRESSION)), default=ShardConfig().compression,
              help="Image compression in the shards (lzf: fast; gzip: level 1, smaller, readable by any HDF5 tool).")
@click.option("--min-matches", default=F.min_matches, help="Reject pairs with fewer GMS matches.")
@click.option("--min-inliers", default=F.min_inliers, help="Reject pairs with fewer essential-matrix inliers.")
@click.option("--min-inlier-ratio", default=F.min_inlier_ratio, help="Reject pairs with inliers / matches below this.")
@click.option("--max-ambiguity", default=F.max_ambiguity_deg, help="Reject pairs whose rotation a planar rival contradicts by more than this, deg.")
@click.option("--rival-cost-ratio", default=F.rival_cost_ratio, help="A planar rival pose within this factor of the pose's MSAC cost counts.")
@click.option("--min-parallax", default=F.min_parallax_px, help="Reject pairs whose median flow without rotation is below this, px.")
@click.option("--min-crop", default=F.min_crop_fraction, help="Reject pairs whose overlap crop keeps less of the frame area.")
@click.option("--max-aspect-distortion", default=F.max_aspect_distortion, help="Reject pairs whose crop must be stretched more than this to fit --size.")
@click.option("--jobs", "-j", default=1, help="Parallel worker processes (-1: all cores).")
@click.option("--matcher", type=click.Choice(["auto", *ENGINES]), default="auto",
              help="Ratio-test engine, identical output: float32 BLAS, or oneDNN int8 through torch (AMX/VNNI); "
                   "auto takes int8 for runs long enough to repay loading torch.")
@click.option("--backend", type=click.Choice(["loky", "dask", "sequential"]), default="loky", help="Where units run.")
@click.option("--scheduler", help="Dask scheduler address for --backend dask (tcp://host:8786).")
@click.option("--overwrite", is_flag=True, help="Replace an OUTPUT made with another configuration.")
@click.option("--quiet", "-q", is_flag=True, help="No progress line.")
@click.pass_context
def preprocess(ctx: click.Context, input_path: str, output: str, intrinsics, distortion, every, k, unit_size,
               max_keypoints, contrast_threshold, ratio, gms, gms_threshold, max_error, min_trials, max_trials,
               confidence, ransac_max_points, refine_max_points, seed, size, interpolation, compression, min_matches, min_inliers, min_inlier_ratio, max_ambiguity,
               rival_cost_ratio, min_parallax, min_crop, max_aspect_distortion, jobs, matcher, backend, scheduler, overwrite, quiet) -> None:
    """Turn raw sequences under INPUT into a dataset of weakly rectified pairs in OUTPUT."""
    from . import sources
    from .pipeline import PreprocessConfig, preprocess as run

    width, height = _size(size)
    config = PreprocessConfig.from_dict({
        "sampling": {"every": every, "k": k, "unit_size": unit_size},
        "matching": {"max_keypoints": max_keypoints, "contrast_threshold": contrast_threshold, "ratio": ratio,
                     "gms": gms, "gms_threshold": gms_threshold},
        "pose": {"max_error_px": max_error, "min_num_trials": min_trials, "max_num_trials": max_trials,
                 "confidence": confidence, "ransac_max_points": ransac_max_points,
                 "refine_max_points": refine_max_points, "seed": seed},
        "rectify": {"width": width, "height": height, "interpolation": interpolation},
        "filter": {"min_matches": min_matches, "min_inliers": min_inliers, "min_inlier_ratio": min_inlier_ratio,
                   "max_ambiguity_deg": max_ambiguity, "rival_cost_ratio": rival_cost_ratio, "min_parallax_px": min_parallax,
                   "min_crop_fraction": min_crop, "max_aspect_distortion": max_aspect_distortion},
        "shards": {"compression": compression},
    })
    K = sources.parse_intrinsics_option(intrinsics) if intrinsics else None
    dist = sources.parse_distortion_option(distortion) if distortion else None
    ctx.meta["interrupt_hint"] = "Finished units are kept; run the same command again to resume."
    bar = _Progress(quiet)
    manifest = run(input_path, output, config, intrinsics=K, distortion=dist, jobs=jobs, backend=backend,
                   scheduler=scheduler, overwrite=overwrite, progress=bar, matcher=matcher)
    bar.close()
    print_summary(manifest)


class _Progress:
    """One self-updating progress line on stderr."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.start = time.monotonic()
        self.total = self.done = self.kept = self.units = self.units_done = 0
        self.frames = self.frames_done = 0
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, event: str, **info: Any) -> None:
        if event == "plan":
            self.total, self.done, self.units = info["pairs"], info["reused_pairs"], info["units"]
            self.units_done = info["reused_units"]
            self.frames = info.get("feature_frames", 0)
            if info["reused_units"]:
                log.info("resuming: %d of %d units already done", info["reused_units"], info["units"])
            self.start = time.monotonic()
            self.base = self.done
        elif event == "video":
            self._line(f"decoding video {info['sequence']}: {info['frames']} frames", force=False)
        elif event == "features":
            self.frames_done += info["frames"]
            self._line(f"SIFT on key frames {self.frames_done}/{self.frames}  (pairs {self.done}/{self.total})", force=False)
        elif event == "unit":
            self.done += info["candidate_pairs"]
            self.kept += info["kept_pairs"]
            self.units_done += 1
            rate = (self.done - self.base) / max(time.monotonic() - self.start, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else 0
            pct = 100.0 * self.done / max(self.total, 1)
            self._line(f"pairs {self.done}/{self.total} ({pct:.0f}%)  units {self.units_done}/{self.units}  "
                       f"kept {self.kept}  {rate:.1f} pairs/s  eta {eta:.0f}s", force=self.units_done == self.units)

    def _line(self, text: str, force: bool) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if self.tty:
            click.echo("\r" + text.ljust(100), nl=False, err=True)
        elif force or now - self.last > 5:
            click.echo(text, err=True)
            self.last = now

    def close(self) -> None:
        if self.tty and not self.quiet:
            click.echo("", err=True)


def print_summary(manifest: dict[str, Any]) -> None:
    """The end-of-run table: per sequence, what was kept, what was dropped and why."""
    short = {"corrupt_frame": "corrupt", "too_few_matches": "matches", "estimation_failed": "failed",
             "too_few_inliers": "inliers", "low_inlier_ratio": "inl.ratio", "degenerate": "planar",
             "low_parallax": "parallax", "crop_too_small": "crop", "aspect_distorted": "aspect"}
    cols = ["sequence", "frames", "keys", "pairs", "kept"] + [short[r] for r in REASONS]
    rows = []
    for s in manifest["sequences"]:
        rows.append([s["name"], s["frames"], s["key_frames"], s["candidate_pairs"], s["kept_pairs"]]
                    + [s["rejected"][r] for r in REASONS])
    t = manifest["totals"]
    rows.append(["total", t["frames"], t["key_frames"], t["candidate_pairs"], t["kept_pairs"]] + [t["rejected"][r] for r in REASONS])
    widths = [max(len(str(c)), *(len(str(r[i])) for r in rows)) for i, c in enumerate(cols)]
    fmt = lambda r: "  ".join(str(v).ljust(w) if i == 0 else str(v).rjust(w) for i, (v, w) in enumerate(zip(r, widths)))  # noqa: E731
    click.echo(fmt(cols))
    for r in rows[:-1]:
        click.echo(fmt(r))
    click.echo("-" * len(fmt(cols)))
    click.echo(fmt(rows[-1]))
    kept = t["kept_pairs"]
    click.echo(f"kept {kept} of {t['candidate_pairs']} candidate pairs "
               f"({100.0 * kept / max(t['candidate_pairs'], 1):.0f}%) in {len(manifest['shards'])} shard(s)")
    for s in manifest["sequences"]:
        if s["skipped"]:
            click.echo(f"skipped {s['name']}: {s['skipped']}")
        if s["corrupt_frames"]:
            click.echo(f"{s['name']}: {len(s['corrupt_frames'])} corrupt frame(s) skipped: {', '.join(s['corrupt_frames'][:5])}"
                       + (" ..." if len(s["corrupt_frames"]) > 5 else ""))
    click.echo("rejection reasons: matches = too few GMS matches, failed = estimation failed, inliers = too few inliers, "
               "inl.ratio = low inlier ratio, planar = planar scene makes the rotation ambiguous, parallax = too little "
               "translation (near-pure rotation or static), crop = overlap crop too small, aspect = crop too stretched")


def _register_optional() -> None:
    """Commands that live in their own modules register here, so `weakrect --help` lists them all."""
    import importlib

    for module, names in (("weakrect.train.commands", ("train_command", "eval_command", "export_command")),
                          ("weakrect.inspect", ("inspect_command",)), ("weakrect.stats", ("stats_command",))):
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            if exc.name and exc.name.startswith("weakrect"):
                continue
            raise
        for name in names:
            if hasattr(mod, name):
                main.add_command(getattr(mod, name))


_register_optional()

if __name__ == "__main__":
    main()
