"""`make bench-train`: training speed in fp32 and under bf16 autocast, and how closely bf16 follows
fp32's loss curve, in one run on this machine.

Both runs start from the same weights (seed 0, random initialisation) and see the same batches
(samples are fixed by seed and position), so their per-step losses differ only by precision. Input:
a synthetic handheld sequence preprocessed by the real pipeline (pairs stored at 320x256, the size
SC-Depth trains on for NYUv2). Prints steps/s of each and the per-step relative loss difference
(mean and largest), and writes bench_out/train/bench_train.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from weakrect.hardware import cpu_has_native_bf16
from weakrect.io import atomic
from weakrect.train.config import build_config
from weakrect.train.synthdata import synthetic_pair_dataset
from weakrect.train.trainer import train

ROOT = Path(__file__).resolve().parents[1] / "bench_out" / "train"


def run(data: Path, out: Path, precision: str, steps: int, batch: int) -> dict:
    cfg = build_config(
        datasets=[str(data)],
        out=str(out),
        steps=steps,
        batch_size=batch,
        num_workers=0,
        log_every=1,
        pretrained="none",
        precision=precision,
        progress=False,
        checkpoint_every=10**6,
    )
    result = train(cfg)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if r["split"] == "train"]
    # steps/s without the first step (allocations, oneDNN kernel selection)
    times = [r["time"] for r in rows if r["split"] == "train"]
    return {
        "precision": precision,
        "steps_per_s": (len(times) - 1) / (times[-1] - times[0]),
        "steps_per_s_all": result.steps_per_s,
        "losses": losses,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=4)
    args = p.parse_args(argv)
    ROOT.mkdir(parents=True, exist_ok=True)
    data_dir = ROOT / "data"
    if not (data_dir / "dataset" / "manifest.json").is_file():
        synthetic_pair_dataset(data_dir, num_frames=48, width=320, height=256, gap=4, k=3, render_size=(640, 480))
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, native bf16 on this CPU: "
        f"{cpu_has_native_bf16()}",
        file=sys.stderr,
    )
    results = {}
    for precision in ("fp32", "bf16"):
        out = ROOT / f"run-{precision}"
        if out.exists():
            shutil.rmtree(out)
        results[precision] = run(data_dir / "dataset", out, precision, args.steps, args.batch_size)
    a, b = np.array(results["fp32"]["losses"]), np.array(results["bf16"]["losses"])
    rel = np.abs(b - a) / a
    # after the first step the two runs' weights differ (Adam's early steps amplify rounding), so
    # also compare means over windows of 10 steps
    w = 10
    n = len(a) // w * w
    win_a, win_b = a[:n].reshape(-1, w).mean(1), b[:n].reshape(-1, w).mean(1)
    win_rel = np.abs(win_b - win_a) / win_a
    summary = {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "size": [320, 256],
        "fp32_steps_per_s": results["fp32"]["steps_per_s"],
        "bf16_steps_per_s": results["bf16"]["steps_per_s"],
        "speedup": results["bf16"]["steps_per_s"] / results["fp32"]["steps_per_s"],
        "loss_rel_diff_first_step": float(rel[0]),
        "window_means_fp32": win_a.tolist(),
        "window_means_bf16": win_b.tolist(),
        "window_rel_diff_max": float(win_rel.max()) if len(win_rel) else None,
        "loss_rel_diff_mean": float(rel.mean()),
        "loss_rel_diff_max": float(rel.max()),
        "loss_first_last_fp32": [float(a[0]), float(a[-1])],
        "loss_first_last_bf16": [float(b[0]), float(b[-1])],
        "runs": results,
    }
    atomic.write_json(ROOT / "bench_train.json", summary)
    print(f"fp32  {summary['fp32_steps_per_s']:.3f} steps/s   loss {a[0]:.4f} -> {a[-1]:.4f}")
    print(
        f"bf16  {summary['bf16_steps_per_s']:.3f} steps/s   loss {b[0]:.4f} -> {b[-1]:.4f}   "
        f"({summary['speedup']:.2f}x)"
    )
    print(
        f"bf16 against fp32 (batch {args.batch_size}, 320x256): first step, the same weights and batch: "
        f"{100 * rel[0]:.2f} % apart; per step over {len(rel)} steps: mean {100 * rel.mean():.2f} %, "
        f"largest {100 * rel.max():.2f} %"
    )
    if len(win_rel):
        print(
            f"means over {w}-step windows: fp32 {np.round(win_a, 4).tolist()}, "
            f"bf16 {np.round(win_b, 4).tolist()}, at most {100 * win_rel.max():.2f} % apart"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
