"""The comparison on the rendered walk with its images smoothed: is the rendered room's roughness
what keeps the pose networks from the pairs' sideways motion?

    python bench/blurred_walk.py EXPERIMENT_OUT OUT [--sigma 1.2] [--arms raw,rectified] [--seeds 0]

EXPERIMENT_OUT is a ``weakrect experiment`` output on the default rendered walk (its
``data/frames/room``, ``data/raw``, ``data/rectified`` and ``heldout``; the datasets are made by its
first run). This copies both datasets and the held-out frames into OUT, blurs every stored image by
a Gaussian of ``--sigma`` px (at the stored size; 1.2 brings the images' 1-px roughness,
``bench/roughness.py``, to the 7-Scenes excerpt's) and every held-out frame by as much at its own
size, and runs the experiment's comparison on them with its defaults. The pairs, their poses and
their rectification are those of the sharp frames (the copies are reused as the datasets of the
same input): SIFT on frames blurred as much keeps 8 of 145 pairs. Writes ``OUT/results.json``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import h5py

from weakrect.dataset import shards
from weakrect.train.experiment import ExperimentSettings, frame_sizes, run_comparison, training_size


def blur_dataset(path: Path, sigma: float) -> int:
    """Blur image0 and image1 of every pair of the dataset at ``path`` in place; returns the count."""
    count = 0
    for shard in sorted(path.rglob("*.h5")):
        with h5py.File(shard, "r+") as f:
            for group in shards.pair_groups(f):
                for name in ("image0", "image1"):
                    f[group][name][...] = cv2.GaussianBlur(f[group][name][()], (0, 0), sigma)
                    count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--sigma", type=float, default=1.2)
    ap.add_argument("--arms", default="raw,rectified")
    ap.add_argument("--seeds", default="0")
    args = ap.parse_args(argv)
    src = args.experiment
    frames = src / "data" / "frames" / "room"
    if not all(p.is_dir() for p in (frames, src / "data" / "raw", src / "data" / "rectified", src / "heldout")):
        ap.error(f"{src} is not a weakrect experiment output on the rendered walk (run weakrect experiment first)")
    settings = ExperimentSettings(arms=tuple(args.arms.split(",")), seeds=tuple(int(s) for s in args.seeds.split(",")))
    done = args.out / ".blurred"
    if not done.is_file():
        shutil.rmtree(args.out, ignore_errors=True)
        for name in ("raw", "rectified"):
            shutil.copytree(src / "data" / name, args.out / "data" / name)
            print(f"{name}: {blur_dataset(args.out / 'data' / name, args.sigma)} images blurred", flush=True)
        shutil.copytree(src / "heldout", args.out / "heldout")
        # the held-out frames are at the render size
        scale = settings.render_size[0] / training_size(frame_sizes(None, settings), settings)[0]
        for png in sorted((args.out / "heldout").glob("*.color.png")):
            cv2.imwrite(str(png), cv2.GaussianBlur(cv2.imread(str(png)), (0, 0), args.sigma * scale))
        done.write_text(f"{args.sigma}\n")
    results = run_comparison(
        args.out,
        settings,
        frames,
        args.out / "heldout",
        on_run=lambda i, n, arm, seed: print(f"run {i + 1}/{n}: {arm}, seed {seed}", flush=True),
    )
    for r in results["runs"]:
        t = r["motion"]["translation"]
        print(
            f"{r['arm']:10s} seed {r['seed']}: AbsRel {r['metrics']['abs_rel']:.4f} (constant "
            f"{r['constant_depth']['abs_rel']:.4f}), disparity corr {r['disparity_corr']:+.2f}, translation "
            f"concentration {t['concentration']:.2f} (pairs {t['target_concentration']:.2f}), sideways corr "
            f"{t['corr']['x']:+.2f}, vertical {t['corr']['y']:+.2f}"
        )
    print(f"wrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
