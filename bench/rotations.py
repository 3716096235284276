"""`make rotations`: `--rotations pairwise` against `--rotations graph` on data with ground truth.

Inputs (rendered once into bench_out/rotations/, key frames only, run at --every 1, i.e. the key
frames of --every 10 on the full sequence, --k 10):
* `room` - the synthetic furnished room along handheld walks (seeds 0-2, 200 and 600 frames);
* `bare` - a room without furniture (its walls, floor and ceiling textured planes) along handheld
  walks (seeds 0-2, 200 and 600 frames): views of one wall alone are planar-ambiguous;
* `wall` - a room without furniture along `wall_trajectory` (seeds 0-2, 300 and 600 frames): the
  camera walks towards and away from a wall, most views hold the wall alone (planar-ambiguous);
* `7scenes` - the real redkitchen seq-01 (150 frames, defaults: --every 10).

For each, both modes: candidate pairs, pairs kept, the share of the pairs that the crop and aspect
checks accept that is kept, the mean / median / 90th percentile residual rotation (angle of
R1 R_gt R0^T; for 7-Scenes the error of R against the depth camera's poses, angle of R R_gt^T) and
the averaging's own time against the run's. Writes bench_out/rotations/results.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from weakrect import geometry, synthetic
from weakrect.dataset import reader, shards
from weakrect.io import groundtruth
from weakrect.preprocess import PreprocessConfig, preprocess

ROOT = Path(__file__).resolve().parents[1] / "bench_out" / "rotations"
BARE = {"clear_path": (0.0, 0.0, 6.0, 7.0)}  # no furniture box anywhere in the 6 x 7 m room
SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen" / "seq-01"


def render(name: str, frames: int, seed: int, trajectory: str, scene_options: dict | None = None) -> Path:
    out = ROOT / name
    if not (out / ".done").is_file():
        synthetic.render_sequence(
            out, num_frames=frames, seed=seed, every=10, trajectory=trajectory, scene_options=scene_options
        )
        (out / ".done").write_text("ok")
    return out


def run(raw: Path, mode: str, every: int, real: bool, ransac: str) -> dict:
    out = ROOT / "out" / f"{raw.name}_{mode}_{ransac}"
    shutil.rmtree(out, ignore_errors=True)  # a finished dataset of the same settings would be reused
    cfg = PreprocessConfig.from_dict({"sampling": {"every": every}, "pose": {"rotations": mode, "ransac": ransac}})
    start = time.perf_counter()
    manifest = preprocess(raw, out, cfg, jobs=2)
    wall = time.perf_counter() - start
    errors = []
    for path, group in reader.iter_pair_refs(out):
        with h5py.File(path) as f:
            p = shards.read_pair(f, group)
        R = groundtruth.frame_relative_pose(raw, p["frame0"], p["frame1"])[0]
        errors.append(geometry.rotation_angle_deg(p["R"] @ R.T if real else p["R1"] @ R @ p["R0"].T))
    totals, rejected = manifest["totals"], manifest["totals"]["rejected"]
    accepted = totals["candidate_pairs"] - rejected["crop_too_small"] - rejected["aspect_distorted"]
    graph = [s["graph"] for s in manifest["sequences"] if s.get("graph")]
    e = np.array(errors)
    return {
        "candidates": totals["candidate_pairs"],
        "kept": manifest["num_pairs"],
        "crop_accepted": accepted,
        "kept_share": manifest["num_pairs"] / max(accepted, 1),
        "mean_deg": float(e.mean()) if len(e) else None,
        "median_deg": float(np.median(e)) if len(e) else None,
        "p90_deg": float(np.percentile(e, 90)) if len(e) else None,
        "rejected": {k: v for k, v in rejected.items() if v},
        "wall_s": wall,
        "graph_s": sum(g["seconds"] for g in graph),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="one seed of each kind")
    ap.add_argument("--modes", default="pairwise,graph", help="--rotations modes to run, comma-separated")
    ap.add_argument(
        "--ransac",
        default=PreprocessConfig().pose.ransac,
        help="--ransac engines to run side by side, comma-separated (default: preprocess's)",
    )
    args = ap.parse_args()
    modes, engines = args.modes.split(","), args.ransac.split(",")
    seeds = (1,) if args.quick else (0, 1, 2)
    inputs = []
    for seed in seeds:
        for frames in (200, 600):
            inputs.append(("room", render(f"s{seed}_{frames}", frames, seed, "handheld"), 1, False))
        for frames in (200, 600):
            inputs.append(("bare", render(f"bare_s{seed}_{frames}", frames, seed, "handheld", BARE), 1, False))
        for frames in (300, 600):
            inputs.append(("wall", render(f"wall_s{seed}_{frames}", frames, seed, "wall"), 1, False))
    if (SEVEN_SCENES / "camera-intrinsics.txt").is_file():
        inputs.append(("7scenes", SEVEN_SCENES, 10, True))
    results = []
    print(f"{'input':<16} {'mode':<16} {'kept':>9} {'of crop-ok':>10} {'mean':>7} {'median':>7} {'p90':>7}  graph/run")
    for kind, raw, every, real in inputs:
        for mode, ransac in [(m, e) for m in modes for e in engines]:
            r = {"kind": kind, "input": raw.name, "mode": mode, "ransac": ransac, **run(raw, mode, every, real, ransac)}
            results.append(r)
            fmt = lambda v: "   n/a" if v is None else f"{v:7.3f}"  # noqa: E731
            share = f"{100 * r['kept_share']:.0f} %"
            print(
                f"{raw.name:<16} {mode + ' ' + ransac:<16} {r['kept']:>4}/{r['candidates']:<4} {share:>10} "
                f"{fmt(r['mean_deg'])} {fmt(r['median_deg'])} {fmt(r['p90_deg'])}  "
                f"{r['graph_s']:.2f}/{r['wall_s']:.0f} s",
                flush=True,
            )
    (ROOT / "results.json").write_text(json.dumps(results, indent=1))
    print(f"wrote {ROOT / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
