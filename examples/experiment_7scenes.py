"""The raw-against-rectified comparison on real handheld video: the 7-Scenes excerpt.

    .venv/bin/python examples/experiment_7scenes.py OUT [weakrect experiment options ...]

Frames 0-119 of ``../shared/data/7scenes-redkitchen/seq-01`` are the training sequence, frames
120-149 the held-out frames the arms are scored on (their Kinect depth, in millimetres). The split is
made of symbolic links under ``OUT/split/`` (the frames are not copied), then ``weakrect experiment
OUT --frames OUT/split/train --eval OUT/split/heldout`` runs with any further options given. Run it
again to continue an interrupted comparison.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen" / "seq-01"
TRAIN, HELDOUT = range(0, 120), range(120, 150)


def link_split(out: Path) -> tuple[Path, Path]:
    """``OUT/split/train/seq-01`` and ``OUT/split/heldout``: links to the excerpt's files."""
    train, heldout = out / "split" / "train" / "seq-01", out / "split" / "heldout"
    for folder, frames in ((train, TRAIN), (heldout, HELDOUT)):
        folder.mkdir(parents=True, exist_ok=True)
        names = ["camera-intrinsics.txt"] + [
            f"frame-{i:06d}.{kind}" for i in frames for kind in ("color.jpg", "depth.png", "pose.txt")
        ]
        for name in names:
            link = folder / name
            if not link.is_symlink():
                link.symlink_to(DATA / name)
    return train.parent, heldout


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    if not (DATA / "frame-000149.pose.txt").is_file():
        print(f"error: the 7-Scenes excerpt is not at {DATA}", file=sys.stderr)
        return 2
    out = Path(argv[0])
    train, heldout = link_split(out)
    cmd = [sys.executable, "-m", "weakrect.cli", "experiment", str(out), "--frames", str(train), "--eval", str(heldout)]
    print("$ weakrect " + " ".join(cmd[3:] + argv[1:]), flush=True)
    return subprocess.call(cmd + argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
