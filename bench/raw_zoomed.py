"""Is it the rotation? The raw arm of ``weakrect experiment`` trained on raw pairs seen through the
rectified pairs' cameras.

    python bench/raw_zoomed.py OUT [--seeds 0,1]

OUT is a finished rendered-walk experiment (``weakrect experiment OUT``). Its rectified pairs differ
from its raw ones in two ways: each frame is turned half-way towards the other, and, to keep only
pixels that both turned frames see, each is cropped and so zoomed in (on the default walk the stored
focal length is 131 px at the median against the raw pairs' 117). This makes a third dataset,
``OUT/raw-zoomed/data``: each rectified pair with its frames re-rendered from the source frames
through the same intrinsics but without the turn (``R0 = R1 = I``, the pipeline's own
``rectify.warp_image``, anti-aliasing included), so it has the rectified pairs' zoom and the raw
pairs' rotation. It trains the raw arm (recipe ``sc-pairs``, the experiment's settings and seeds)
on it into ``OUT/raw-zoomed/runs/`` and prints the held-out AbsRel beside the experiment's raw and
rectified runs, with the disparity correlation, the yaw the pose network reproduces and the
reversal. Writes ``OUT/raw-zoomed/results.json``.

``--turned`` makes ``OUT/rendered-turn`` instead: each rectified pair with its frames rendered
again through the turned cameras (the source pose turned by the stored R0 / R1, at the source size,
then the same ``warp_image`` without rotation), so they hold the rectified pairs' geometry, turn
included, but none of the resampling of the rotation. Where it trains like the rectified arm, the
turn's geometry is what sets that arm apart from ``raw-zoomed``; where it trains like
``raw-zoomed``, the resampling of the turned frames is.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np

from weakrect import synthetic
from weakrect.dataset.manifest import load_manifest, write_manifest
from weakrect.dataset.shards import pair_groups
from weakrect.io import atomic
from weakrect.io.frames import image_size_from_header, read_frame_strict
from weakrect.preprocess import PreprocessConfig
from weakrect.preprocess.rectify import warp_image
from weakrect.train.experiment import SCENES, ExperimentSettings, rendered_scene, run_one


def _turned_frame(
    scene: synthetic.Scene, frames: Path, name: str, R_i: np.ndarray, K_source: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    """The rendered frame ``name`` of ``frames`` rendered again in ``scene`` with its camera turned by
    R_i (X' = R_i X, the pipeline's convention), at the source size and intrinsics."""
    T_wc = np.loadtxt(frames / name.replace(".color.png", ".pose.txt"))
    T_wc[:3, :3] = T_wc[:3, :3] @ R_i.T
    return synthetic.render_frame(scene, T_wc, K_source, *size)[0]


def zoomed_raw_dataset(rectified: Path, frames: Path, out: Path, turned: bool = False) -> Path:
    """Copy of the ``rectified`` dataset whose pairs are re-rendered from ``frames`` with their stored
    intrinsics and no rotation (``turned``: rendered through the turned cameras, their rotation
    kept; written beside ``out`` and renamed when complete)."""
    if (out / "manifest.json").is_file():
        return out
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(rectified, partial)
    manifest = load_manifest(partial)
    config = PreprocessConfig.from_dict(manifest["config"]).rectify
    if turned:  # the room the walk was rendered in, and its frames' size
        scene = synthetic.make_scene(0, **SCENES[rendered_scene(frames)])
        source_size = image_size_from_header(next(iter(sorted(frames.glob("frame-*.color.png")))))
    for shard in sorted((partial / "shards").glob("*.h5")):
        with h5py.File(shard, "r+") as h5:
            for name in pair_groups(h5):
                g = h5[name]
                K, K_source = g["K"][()], g["K_source"][()]
                height, width = g["image0"].shape[:2]
                for i in (0, 1):
                    name = g.attrs[f"frame{i}"]
                    if turned:
                        source = _turned_frame(scene, frames, name, g[f"R{i}"][()], K_source, source_size)
                        stored = ()  # R_i and H_i stay the rectified pair's
                    else:
                        source = read_frame_strict(frames / name)
                        stored = ((f"R{i}", np.eye(3)), (f"H{i}", K @ np.linalg.inv(K_source)))
                    image = warp_image(source, K_source, None, np.eye(3), K, (width, height), config)
                    for key, value in ((f"image{i}", image), *stored):
                        chunks = value.shape if key.startswith("image") else None
                        compression = g[key].compression
                        del g[key]
                        g.create_dataset(key, data=value, chunks=chunks, compression=compression)
    how = "through their turned cameras" if turned else "with their stored K and no rotation"
    manifest["derived"] = f"bench/raw_zoomed.py: the pairs of {rectified} re-rendered {how}"
    write_manifest(partial, manifest)
    shutil.rmtree(out, ignore_errors=True)
    partial.rename(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a finished `weakrect experiment OUT` on the rendered walk")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--turned", action="store_true", help="render the pairs through the turned cameras")
    args = ap.parse_args(argv)
    results = json.loads((args.out / "results.json").read_text())
    saved = results["settings"]
    if Path(results["data"]["frames"]).name != "room":
        ap.error("raw_zoomed needs an experiment on one rendered walk (its frames in OUT/data/frames/room)")
    seeds = tuple(int(s) for s in args.seeds.split(","))
    settings = ExperimentSettings(
        **{**saved, "arms": ("raw",), "seeds": seeds, "render_size": tuple(saved["render_size"])}
    )
    data = results["data"]
    name = "rendered-turn" if args.turned else "raw-zoomed"
    zoomed = zoomed_raw_dataset(Path(data["rectified"]), Path(data["frames"]), args.out / name / "data", args.turned)
    rows = []
    for seed in settings.seeds:
        run = run_one(args.out / name, "raw", seed, {"raw": zoomed, "eval": Path(data["eval"])}, settings, None)
        run["arm"] = name
        rows.append(run)
        atomic.write_json(args.out / name / "results.json", rows)
    print("arm | seed | AbsRel | constant | disp corr | yaw gain | t rev")
    for r in [r for r in results["runs"] if r["arm"] in ("raw", "rectified")] + rows:
        if r["seed"] not in settings.seeds:
            continue
        m = r["motion"]
        gain = m["pose_rotation"]["y"]["gain"]
        print(
            f"{r['arm']} | {r['seed']} | {r['metrics']['abs_rel']:.4f} | {r['constant_depth']['abs_rel']:.4f} | "
            f"{r['disparity_corr']:+.3f} | {'-' if gain is None else format(gain, '.2f')} | "
            f"{m['translation']['reversal']:+.2f}"
        )
    print(f"wrote {args.out / name / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
