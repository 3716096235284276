"""`weakrect synth`: render a synthetic handheld sequence with exact poses and depth."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ..io import atomic
from . import ui
from .app import main


@main.command("synth")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--frames", type=click.IntRange(min=1), default=60, show_default=True)
@click.option("--width", type=click.IntRange(min=16), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=480, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Scene and trajectory seed.")
@click.option(
    "--supersample", type=click.IntRange(min=1), default=2, show_default=True, help="Sub-pixel samples per side."
)
@click.option("--grayscale", is_flag=True, help="Write one-channel frames.")
def synth_command(
    out_dir: str, frames: int, width: int, height: int, seed: int, supersample: int, grayscale: bool
) -> None:
    """Render a textured room along a handheld trajectory into OUT_DIR (7-Scenes layout: colour, depth
    in mm, camera-to-world poses, camera-intrinsics.txt). OUT_DIR must be new or empty; the sequence
    appears there only when every frame is written."""
    from .. import synthetic

    t0 = time.monotonic()
    with ui.ProgressDisplay() as display, atomic.atomic_folder(Path(out_dir)) as tmp:
        task = display.add_task("rendering", total=frames)

        def progress(i: int, n: int) -> None:
            display.update(task, completed=i + 1, total=n)

        synthetic.render_sequence(
            tmp, frames, width, height, seed, grayscale=grayscale, supersample=supersample, progress=progress
        )
    elapsed = time.monotonic() - t0
    ui.echo(f"wrote {frames} frames to {out_dir} in {elapsed:.1f} s ({frames / max(elapsed, 1e-9):.1f} frames/s)")
