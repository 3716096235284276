"""What the auto-mask keeps of each order of a trained run's pairs: does it hide the order its pose
network gets wrong?

    python bench/order_mask.py RUN DATASET

RUN is a trained run (``OUT/runs/rectified-seed0`` of ``weakrect experiment OUT``), DATASET the
dataset it trained on. Every pair is fed as stored (no augmentation, fp32, the run's training size)
in both orders, as the trainer feeds it: frame 1 warped into frame 0 by the predicted depth of frame
0 and pose 0 -> 1, and frame 0 into frame 1 by those of frame 1 and pose 1 -> 0. For each order it
takes the share of the validly projected pixels that the auto-mask keeps (the warped frame matches
better than the unwarped one), and sorts the orders by whether the predicted sideways (x)
translation has the sign of the pair's estimated translation in that order. A network that gives
the same translation in either order gets one order of every pair right and the other wrong.
Writes ``bench_out/order_mask.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from weakrect.io import atomic
from weakrect.train import losses
from weakrect.train.data import PairDataset
from weakrect.train.evaluate import checkpoint_config, load_model
from weakrect.train.geometry import inverse_warp, pose_vec2mat

OUT = Path(__file__).resolve().parents[1] / "bench_out" / "order_mask.json"


@torch.no_grad()
def order_shares(run: Path, dataset: Path) -> list[tuple[bool, float]]:
    """(predicted sideways sign right, share of valid pixels the auto-mask keeps) for each order of
    each pair."""
    model, ckpt = load_model(run)
    if model.rotation_net is not None:
        raise SystemExit(f"{run} trained with the ARN: its pose network sees warped frames; pick another run")
    cfg = checkpoint_config(ckpt)
    pairs = PairDataset([dataset], size=tuple(int(v) for v in ckpt["size"]))
    rows = []
    for i in range(len(pairs)):
        p = pairs.read(i)
        sample = pairs.sample(p)
        img0, img1, K = (sample[k].unsqueeze(0) for k in ("img0", "img1", "K"))
        t_x = float((np.asarray(p["R1"]) @ np.asarray(p["t"]).reshape(3))[0])  # in the stored cameras
        depth0, depth1 = (1.0 / model.depth_net(torch.cat([img0, img1]))[0].float()).split(1)
        poses = model.pose_net(torch.cat([img0, img1]), torch.cat([img1, img0])).float()
        orders = ((img0, img1, depth0, depth1, poses[:1], t_x), (img1, img0, depth1, depth0, poses[1:], -t_x))
        for tgt, src, d_tgt, d_src, pose_vec, true_x in orders:
            pose = pose_vec2mat(pose_vec)
            warp = inverse_warp(src, d_tgt, pose, K, d_src)
            kept = losses.auto_mask(tgt, src, warp.image, clamp=cfg.loss.auto_mask_clamp) * warp.valid
            share = float(kept.sum() / warp.valid.sum().clamp(min=1))
            rows.append((bool(np.sign(float(pose[0, 0, 3])) == np.sign(true_x)), share))
    pairs.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("dataset", type=Path)
    args = ap.parse_args(argv)
    rows = order_shares(args.run, args.dataset)
    result = {"run": str(args.run), "dataset": str(args.dataset)}
    for right, name in ((True, "right"), (False, "wrong")):
        shares = [share for r, share in rows if r == right]
        result[name] = {"orders": len(shares), "kept": float(np.mean(shares)) if shares else None}
        kept = "-" if not shares else f"{np.mean(shares):.0%} (median {np.median(shares):.0%})"
        print(f"sideways direction {name}: {len(shares)} orders, auto-mask keeps {kept} of the valid pixels")
    atomic.write_json(OUT, result)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
