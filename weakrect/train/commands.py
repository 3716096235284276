"""The click commands ``train``, ``eval`` and ``export``: they parse options and call the library.

Register them on the main group (``weakrect.cli``)::

    from weakrect.train.commands import eval_command, export_command, train_command
    main.add_command(train_command)    # weakrect train
    main.add_command(eval_command)     # weakrect eval
    main.add_command(export_command)   # weakrect export

Library errors (weakrect.errors) propagate for the main group to report.
"""

from __future__ import annotations

import click

_PATH = click.Path(exists=True, file_okay=False, dir_okay=True)


@click.command("train")
@click.argument("datasets", nargs=-1, required=True, type=_PATH)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Run folder (config.json, metrics.jsonl, checkpoints/).")
@click.option("--steps", type=click.IntRange(min=1), default=None, show_default="from --epochs", help="Total optimiser steps.")
@click.option("--epochs", type=click.IntRange(min=1), default=None, show_default="20, unless --steps is given", help="Passes over the training pairs.")
@click.option("--batch-size", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--lr", type=float, default=1e-4, show_default=True, help="Adam learning rate.")
@click.option("--width", type=click.IntRange(min=32), default=None, show_default="the stored images'", help="Training width in pixels.")
@click.option("--height", type=click.IntRange(min=32), default=None, show_default="the stored images'", help="Training height in pixels.")
@click.option("--num-workers", type=click.IntRange(min=0), default=4, show_default=True, help="Data-loading processes (0: load in the main process).")
@click.option("--worker-start-method", type=click.Choice(["fork", "spawn", "forkserver"]), default=None, show_default="the platform's", help="How data-loading workers start.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None, show_default="cuda when available, else cpu")
@click.option("--pretrained", type=click.Path(exists=True, dir_okay=False), default=None, show_default="none: random initialisation", help="torchvision ResNet-18 ImageNet state dict for the encoders.")
@click.option("--arn/--no-arn", default=False, show_default=True, help="Auto-Rectify Network: learn and remove the pair's rotation (for unrectified pairs).")
@click.option("--photo-weight", type=float, default=1.0, show_default=True)
@click.option("--smooth-weight", type=float, default=0.1, show_default=True)
@click.option("--geometry-weight", type=float, default=0.5, show_default=True)
@click.option("--rot-triplet-weight", type=float, default=0.5, show_default=True, help="ARN rotation-triplet loss weight.")
@click.option("--rot-triplet-margin", type=float, default=0.1, show_default=True, help="ARN rotation-triplet margin, radians.")
@click.option("--rot-consistency-weight", type=float, default=0.1, show_default=True, help="ARN rotation-consistency loss weight.")
@click.option("--num-scales", type=click.IntRange(1, 4), default=1, show_default=True, help="Disparity scales in the loss.")
@click.option("--ssim/--no-ssim", default=True, show_default=True, help="0.15 L1 + 0.85 SSIM (else L1) photometric error.")
@click.option("--auto-mask/--no-auto-mask", default=True, show_default=True, help="Drop pixels that match better unwarped.")
@click.option("--dynamic-mask/--no-dynamic-mask", default=True, show_default=True, help="Weight the photometric loss by the self-discovered mask.")
@click.option("--augment/--no-augment", default=True, show_default=True, help="Random flip, scale-and-crop and colour jitter.")
@click.option("--val-fraction", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.0, show_default=True, help="Share of sequences held out for validation losses.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--log-every", type=click.IntRange(min=1), default=10, show_default=True, help="Steps between metrics.jsonl lines.")
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=1000, show_default=True, help="Steps between checkpoints (last.pt).")
@click.option("--keep-checkpoints/--no-keep-checkpoints", default=False, show_default=True, help="Also keep checkpoints/step_XXXXXXX.pt at each checkpoint.")
@click.option("--resume", is_flag=True, default=False, show_default=True, help="Continue the run in --out from checkpoints/last.pt.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
@click.option("--threads", type=click.IntRange(min=1), default=None, show_default="torch's", help="torch CPU threads.")
def train_command(**options: object) -> None:
    """Train SC-Depth (Bian et al.) on one or more weakrect DATASETS."""
    from .trainer import build_config, train

    result = train(build_config(options, datasets=list(options["datasets"])))
    first = "n/a" if result.first_loss is None else f"{result.first_loss:.4f}"
    last = "n/a" if result.last_loss is None else f"{result.last_loss:.4f}"
    click.echo(
        f"steps {result.start_step} -> {result.step} in {result.seconds:.1f} s "
        f"({result.steps_per_s:.2f} steps/s, batch {result.batch_size}, {result.size[0]}x{result.size[1]}, "
        f"{result.num_pairs} training pairs); loss {first} -> {last}; checkpoint {result.checkpoint}"
    )


@click.command("eval")
@click.argument("run_or_checkpoint", type=click.Path(exists=True))
@click.argument("frames", type=_PATH)
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None, show_default="print only", help="Write the metrics to this JSON file.")
@click.option("--max-depth", type=click.FloatRange(min=0, min_open=True), default=10.0, show_default=True, help="Ground truth beyond this (m) is ignored; predictions are capped at it.")
@click.option("--min-depth", type=click.FloatRange(min=0), default=0.1, show_default=True, help="Ground truth below this (m) is ignored.")
@click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), default=1000.0, show_default=True, help="Depth PNG units per metre.")
@click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True, help="Evaluate every n-th frame.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None, show_default="cuda when available, else cpu")
def eval_command(run_or_checkpoint: str, frames: str, out: str | None, **options: object) -> None:
    """Depth accuracy (median-scaled, as SC-Depth) of a run on FRAMES with ground-truth depth."""
    from .evaluate import METRICS, evaluate

    result = evaluate(run_or_checkpoint, frames, out, **options)  # type: ignore[arg-type]
    base = result["constant_depth"]
    click.echo(f"{result['num_images']} images, checkpoint {result['checkpoint']} (step {result['step']})")
    click.echo("          " + " ".join(f"{k:>8}" for k in METRICS))
    click.echo("model     " + " ".join(f"{result[k]:8.4f}" for k in METRICS))
    click.echo("constant  " + " ".join(f"{base[k]:8.4f}" for k in METRICS))
    if out is not None:
        click.echo(f"written to {out}")


@click.command("export")
@click.argument("dataset", type=_PATH)
@click.argument("directory", type=click.Path(file_okay=False))
@click.option("--format", "format_", type=click.Choice(["sc-depth"]), default="sc-depth", show_default=True, help="Target layout.")
@click.option("--val-fraction", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.1, show_default=True, help="Share of sequences listed in val.txt.")
@click.option("--jpeg-quality", type=click.IntRange(0, 100), default=95, show_default=True)
def export_command(dataset: str, directory: str, format_: str, val_fraction: float, jpeg_quality: int) -> None:
    """Write DATASET to DIRECTORY in another trainer's layout (sc-depth: SC-SfMLearner's pair folders)."""
    from ..export import export

    summary = export(dataset, directory, format_, val_fraction=val_fraction, jpeg_quality=jpeg_quality)
    split = {"train": 0, "val": 0}
    for s in summary["sequences"]:
        split[s["split"]] += 1
    click.echo(
        f"exported {summary['num_pairs']} pairs of {len(summary['sequences'])} sequences to {directory} "
        f"({split['train']} train, {split['val']} val)"
    )
