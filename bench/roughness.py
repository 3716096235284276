"""How fast a dataset's images change with a small shift: the width of the photometric loss's basin.

    python bench/roughness.py DATASET... [--pairs 40]

For each weakrect dataset (e.g. ``OUT/data/rectified`` of ``weakrect experiment OUT``) it reads
frame 0 of ``--pairs`` pairs spread evenly over it, as stored, in grey, and prints the mean absolute
difference between each image and itself shifted by d = 1, 2, 3, 4, 6, 8, 12 and 16 px sideways,
divided by the value at 16 px. An image whose value at 1-4 px is already near 1 changes as much
under a small shift as under a large one: a single-scale photometric loss then gives a pose
network little slope towards a motion several pixels away. Writes ``bench_out/roughness.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from weakrect import open_dataset
from weakrect.io import atomic

SHIFTS = (1, 2, 3, 4, 6, 8, 12, 16)
OUT = Path(__file__).resolve().parents[1] / "bench_out" / "roughness.json"


def structure_function(images: list[np.ndarray]) -> np.ndarray:
    """Mean |I(x + d) - I(x)| over images and pixels for each sideways shift d in SHIFTS."""
    return np.array([np.mean([np.abs(im[:, d:] - im[:, :-d]).mean() for im in images]) for d in SHIFTS])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+", type=Path)
    ap.add_argument("--pairs", type=int, default=40)
    args = ap.parse_args(argv)
    rows = []
    print("dataset | size | " + " | ".join(f"{d} px" for d in SHIFTS) + " | at 16 px (grey, 0-1)")
    for path in args.datasets:
        ds = open_dataset(path)
        chosen = np.unique(np.linspace(0, len(ds) - 1, min(args.pairs, len(ds))).round().astype(int))
        images = [np.asarray(ds[int(i)].image0, np.float32).mean(axis=2) / 255.0 for i in chosen]
        sf = structure_function(images)
        h, w = images[0].shape
        rows.append({"dataset": str(path), "size": [w, h], "shifts": list(SHIFTS), "mean_abs_diff": sf.tolist()})
        print(f"{path} | {w}x{h} | " + " | ".join(f"{v / sf[-1]:.2f}" for v in sf) + f" | {sf[-1]:.3f}")
    atomic.write_json(OUT, rows)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
