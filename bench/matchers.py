"""The ratio-test engines against each other: `weakrect preprocess --matcher E` on the bench inputs.

    python bench/matchers.py [--frames 200 600] [--matchers bf16,int8,float32] [--repeat 5]

Each engine runs --repeat times on each input (the inputs `make bench` renders into bench_out/),
the engines taking turns, so a drift of the machine's speed falls on all of them alike; the median
run of each is reported, with its CPU time per pair in the matching stage, its peak memory and the
residual rotation (identical for all: the engines give the same matches).
"""

from __future__ import annotations

import argparse
import sys

from bench_preprocess import ROOT, render, weakrect_run  # bench/ is this script's folder


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 600])
    ap.add_argument("--matchers", default="bf16,int8,float32")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    engines = [m.strip() for m in args.matchers.split(",")]
    print(
        f"{'input':<12}{'engine':<10}{'pairs/s (median)':>18}{'runs':>26}"
        f"{'match ms/pair':>15}{'peak MB':>9}{'residual deg':>14}"
    )
    for frames in args.frames:
        raw = render(ROOT / f"keys{frames}", frames, 10, all_frames=False)
        runs = {e: [] for e in engines}
        for _ in range(args.repeat):
            for e in engines:
                runs[e].append(weakrect_run(raw, ROOT / "weakrect", args.jobs, 1, e))
        for e in engines:
            rs = sorted(runs[e], key=lambda r: r["wall_s"])
            m = rs[len(rs) // 2]
            rates = ", ".join(f"{r['pairs_per_s']:.1f}" for r in runs[e])
            match_ms = 1000 * m["timings"].get("match", 0.0) / m["pairs"]
            print(
                f"{frames:<12}{m['matcher']:<10}{m['pairs_per_s']:>18.2f}{rates:>26}{match_ms:>15.1f}"
                f"{m['peak_rss_mb']:>9.0f}{m['residual_deg_mean']:>14.4f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
