"""The training check of the issue, reproducible: SC-Depth on a rendered room, scored against its
exact depth and against a constant-depth prediction.

    python -m weakrect.train.experiment OUT [--steps 300] [--batch-size 8] [--width 128 --height 96]

Renders 120 frames of a handheld trajectory and preprocesses them with the real pipeline
(``synthdata``: a key frame every 5 frames, each paired with the next 5), trains on the pairs, then evaluates on those frames and on 30 frames of another
trajectory through the same room (``OUT/heldout``). Prints and writes ``OUT/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from .. import synthetic
from .evaluate import METRICS, evaluate
from .synthdata import synthetic_pair_dataset
from .trainer import build_config, train


def render_heldout(out: Path, width: int, height: int, scene_seed: int = 0, trajectory_seed: int = 7, frames: int = 30) -> Path:
    """Frames of another trajectory through the same room (7-Scenes layout, depth in mm)."""
    out.mkdir(parents=True, exist_ok=True)
    scene = synthetic.make_scene(scene_seed)
    K = synthetic.default_intrinsics(width, height)
    for i, T in enumerate(synthetic.handheld_trajectory(2 * frames, seed=trajectory_seed)[::2]):
        rgb, depth = synthetic.render_frame(scene, T, K, width, height)
        cv2.imwrite(str(out / f"frame-{i:06d}.color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / f"frame-{i:06d}.depth.png"), np.round(depth * 1000).astype(np.uint16))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m weakrect.train.experiment", description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=1)
    args = p.parse_args(argv)

    data = synthetic_pair_dataset(args.out / "data", num_frames=120, width=args.width, height=args.height, gap=5, k=5,
                                  trans_m_per_frame=0.01)
    heldout = render_heldout(args.out / "heldout", args.width, args.height)
    cfg = build_config(datasets=[str(data["dataset"])], out=str(args.out / "run"), steps=args.steps, batch_size=args.batch_size,
                       width=args.width, height=args.height, num_workers=args.num_workers, threads=args.threads)
    result = train(cfg)
    rows = [json.loads(line) for line in (args.out / "run" / "metrics.jsonl").read_text().splitlines()]
    summary = {
        "steps": result.step, "batch_size": result.batch_size, "size": list(result.size), "train_pairs": result.num_pairs,
        "seconds": round(result.seconds, 1), "steps_per_s": round(result.steps_per_s, 3),
        "loss_first": rows[0]["loss"], "loss_last": rows[-1]["loss"],
    }
    for name, frames in (("train_frames", data["frames"]), ("heldout_frames", heldout)):
        scores = evaluate(args.out / "run", frames, args.out / f"eval_{name}.json", stride=2)
        summary[name] = {"model": {k: round(scores[k], 4) for k in METRICS},
                         "constant_depth": {k: round(scores["constant_depth"][k], 4) for k in METRICS}}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
