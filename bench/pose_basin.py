"""Does the photometric loss lead the pose network to each pair's motion? One fixed batch, fitted.

    python bench/pose_basin.py DATASET [--pairs 8] [--steps 200] [--scales 1,4] [--precision fp32] [--blur 0]

DATASET is a weakrect dataset, e.g. ``OUT/data/rectified`` of ``weakrect experiment OUT``. The
batch is ``--pairs`` pairs spread evenly over it, as stored (no augmentation). For each loss scale
count, the script trains fresh networks (seed 0, random initialisation, the ``sc-pairs`` recipe,
Adam 1e-4) on that batch alone. Then it prints each pair's parallax and the cosine between the
pose network's translation and the pair's estimated one (``R1 t``). A cosine near -1 is the
reversed-translation fit: the networks explain the flow by another motion and depth.

This needs no held-out data. It separates "the loss has the right minimum within reach" from
"there is too little training". Writes ``bench_out/pose_basin.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from weakrect.io import atomic
from weakrect.train.config import PAIR_RECIPE, resolve_train_config
from weakrect.train.data import PairDataset
from weakrect.train.geometry import pose_vec2mat
from weakrect.train.precision import autocast, resolve_precision
from weakrect.train.trainer import SCDepth, training_losses

OUT = Path(__file__).resolve().parents[1] / "bench_out" / "pose_basin.json"


def blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur of (B, C, H, W) images by ``sigma`` px (reflected borders); ``sigma`` 0: as given."""
    if sigma <= 0:
        return images
    radius = max(1, int(np.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=images.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    c = images.shape[1]
    out = torch.nn.functional.pad(images, (radius, radius, radius, radius), mode="reflect")
    out = torch.nn.functional.conv2d(out, k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return torch.nn.functional.conv2d(out, k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def fit(dataset: str, items: list[int], scales: int, steps: int, precision: str, sigma: float = 0.0) -> dict:
    cfg = resolve_train_config(
        PAIR_RECIPE,
        {"datasets": [dataset], "out": "unused", "optim": {"steps": steps}},
        {"loss": {"num_scales": scales}},
    )
    pairs = PairDataset([dataset])
    stored = [pairs.read(i) for i in items]
    batch = [pairs.sample(p) for p in stored]
    img0, img1, K = (torch.stack([b[k] for b in batch]) for k in ("img0", "img1", "K"))
    img0, img1 = blur(img0, sigma), blur(img1, sigma)
    torch.manual_seed(0)
    model = SCDepth(False)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    device = torch.device("cpu")
    precision = resolve_precision(precision, device)
    t0 = time.perf_counter()
    for _ in range(steps):
        with autocast(device, precision):
            loss = training_losses(model, img0, img1, K, cfg)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    with torch.no_grad():
        t = pose_vec2mat(model.pose_net(img0, img1).float())[:, :, 3].numpy().astype(np.float64)
    rows = []
    for i, p, tj in zip(items, stored, t):
        target = np.asarray(p["R1"]) @ np.asarray(p["t"]).reshape(3)
        cos = float(tj @ target / max(np.linalg.norm(tj) * np.linalg.norm(target), 1e-12))
        rows.append({"pair": i, "frames": [p["frame0"], p["frame1"]], "parallax_px": p["parallax_px"], "cos": cos})
    pairs.close()
    return {
        "scales": scales,
        "blur_px": sigma,
        "precision": precision,
        "final_loss": float(loss.detach()),
        "seconds": time.perf_counter() - t0,
        "pairs": rows,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--scales", default="1,4", help="loss scale counts to compare, comma-separated")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"))
    ap.add_argument(
        "--blur",
        type=float,
        default=0.0,
        help="Gaussian blur of the batch's images, px at the stored size (a smoother image, a wider basin?)",
    )
    args = ap.parse_args()
    n = len(PairDataset([args.dataset]))
    items = sorted({int(round(v)) for v in np.linspace(0, n - 1, min(args.pairs, n))})
    results = []
    for scales in (int(v) for v in args.scales.split(",")):
        r = fit(args.dataset, items, scales, args.steps, args.precision, args.blur)
        results.append(r)
        wrong = sum(row["cos"] < 0 for row in r["pairs"])
        print(
            f"{scales} scale(s), {r['precision']}, blur {args.blur:g} px: reversed translation on {wrong} of "
            f"{len(items)} pairs "
            f"(final loss {r['final_loss']:.4f}, {r['seconds']:.0f} s)"
        )
        for row in r["pairs"]:
            print(
                f"  pair {row['pair']:4d} {row['frames'][0]} -> {row['frames'][1]}"
                f"  parallax {row['parallax_px']:5.1f} px  cos {row['cos']:+.2f}"
            )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(OUT, {"dataset": args.dataset, "steps": args.steps, "blur_px": args.blur, "results": results})
    print(f"wrote {OUT}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
