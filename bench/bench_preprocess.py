"""`make bench`: weakrect preprocess against a naive one-process baseline on the same input.

Inputs: 640x480 synthetic handheld sequences (default 200 and 600 frames), --every 10 --k 10.
Prints candidate pairs per second, time per stage and peak memory for both, the accuracy of both
on the exact ground truth, and a table of every input side by side with weakrect's speed-up over
both naive variants. weakrect runs with its defaults (`--rotations graph`), each run printing the
averaging's share of its time, and beside it the same runs with `--matcher float32` (the
accelerated engine's effect; identical output); a `--rotations pairwise` run on the first input is
shown too, and the averaging alone is timed on a synthetic band graph (`--graph-keys`).
`--long 2000` also measures peak memory on a long sequence (rendered at key frames only, which is
all the pipeline reads at --every 10).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import h5py
import numpy as np

from weakrect import geometry, synthetic
from weakrect.dataset import reader, shards
from weakrect.io import groundtruth
from weakrect.preprocess import rectify
from weakrect.preprocess.driver import STAGES

ROOT = Path(__file__).resolve().parents[1] / "bench_out"


def render(out: Path, frames: int, every: int, all_frames: bool) -> Path:
    done = out / ".done"
    if done.is_file():
        return out
    synthetic.render_sequence(
        out,
        num_frames=frames,
        every=1 if all_frames else every,
        progress=lambda i, n: print(f"\r  rendered frame {i + 1}/{n}", end="", file=sys.stderr, flush=True),
    )
    print(file=sys.stderr)
    done.write_text("ok")
    return out


def gt_R(raw: Path, f0: str, f1: str) -> np.ndarray:
    return groundtruth.frame_relative_pose(raw, f0, f1)[0]


def naive(raw: Path, out: Path, every: int, k: int, threads: int, limit: int = 0) -> dict:
    """The obvious per-pair pipeline: decode, SIFT both, BFMatcher knn, ratio, GMS, findEssentialMat, recoverPose.

    ``threads`` 0 leaves OpenCV's own threading as the obvious script would (every core). ``limit``
    > 0 runs only the first ``limit`` candidate pairs (its work per pair does not depend on the
    input's length, so its rate is that of the whole input).
    """
    cv2.setNumThreads(threads if threads > 0 else -1)
    names = sorted(p.name for p in raw.glob("*.color.png"))
    keys = names[::every]
    K = np.loadtxt(raw / "camera-intrinsics.txt")
    timings = Counter()
    sift = cv2.SIFT_create()
    errors, n = [], 0
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with h5py.File(out / "naive.h5", "w") as h5:
        pairs = [(i, j) for i in range(len(keys)) for j in range(i + 1, min(i + k + 1, len(keys)))]
        for i, j in pairs[:limit] if limit > 0 else pairs:
            n += 1
            t = time.perf_counter()
            a = cv2.imread(str(raw / keys[i]))
            b = cv2.imread(str(raw / keys[j]))
            timings["decode"] += time.perf_counter() - t
            t = time.perf_counter()
            ka, da = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), None)
            kb, db = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_BGR2GRAY), None)
            timings["sift"] += time.perf_counter() - t
            t = time.perf_counter()
            knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
            good = [m for m, s in knn if m.distance < 0.8 * s.distance]
            timings["match"] += time.perf_counter() - t
            t = time.perf_counter()
            good = cv2.xfeatures2d.matchGMS((640, 480), (640, 480), ka, kb, good)
            timings["gms"] += time.perf_counter() - t
            if len(good) < 8:
                continue
            t = time.perf_counter()
            p0 = np.float64([ka[m.queryIdx].pt for m in good])
            p1 = np.float64([kb[m.trainIdx].pt for m in good])
            try:
                E, mask = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.999, 1.0)
                _, R, tvec, _ = cv2.recoverPose(E[:3], p0, p1, K, mask=mask)
            except cv2.error:
                timings["pose"] += time.perf_counter() - t
                continue
            timings["pose"] += time.perf_counter() - t
            t = time.perf_counter()
            R0, R1 = geometry.rectifying_rotations(R)
            cfg = rectify.RectifyConfig()
            plan = rectify.plan_crop(K, None, R0, R1, (640, 480), cfg)
            if plan.rect is None:
                continue
            pair = rectify.rectify_pair(
                cv2.cvtColor(a, cv2.COLOR_BGR2RGB), cv2.cvtColor(b, cv2.COLOR_BGR2RGB), K, None, R0, R1, plan, cfg
            )
            timings["warp"] += time.perf_counter() - t
            t = time.perf_counter()
            g = h5.create_group(f"pairs/{n:06d}")
            g["image0"], g["image1"] = pair.image0, pair.image1
            timings["write"] += time.perf_counter() - t
            errors.append(geometry.rotation_angle_deg(R1 @ gt_R(raw, keys[i], keys[j]) @ R0.T))
    wall = time.perf_counter() - start
    return {
        "pairs": n,
        "kept": len(errors),
        "wall_s": wall,
        "pairs_per_s": n / wall,
        "timings": dict(timings),
        "residual_deg_mean": float(np.mean(errors)) if errors else None,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def weakrect_run(
    raw: Path, out: Path, jobs: int, every: int, matcher: str = "auto", rotations: str = "graph", ransac: str = ""
) -> dict:
    """Run `weakrect preprocess` in a child process (its own peak memory) and read back its timings.

    The output is cleared first: a finished dataset of the same configuration would be reused.
    """
    shutil.rmtree(out, ignore_errors=True)
    pose = {"rotations": rotations, **({"ransac": ransac} if ransac else {})}
    code = (
        "import json, resource, sys, time; from collections import Counter\n"
        "from weakrect.preprocess import PreprocessConfig, preprocess\n"
        "t = Counter(); n = [0]\n"
        "def prog(e, **i):\n"
        "    if e in ('unit', 'features', 'poses'): t.update(i['timings'])\n"
        f"s = time.perf_counter(); m = preprocess({str(raw)!r}, {str(out)!r}, "
        f"PreprocessConfig.from_dict({{'sampling': {{'every': {every}}}, 'pose': {pose!r}}}), "
        f"jobs={jobs}, overwrite=True, "
        f"progress=prog, matcher={matcher!r})\n"
        "w = time.perf_counter() - s\n"
        "from joblib.externals.loky import get_reusable_executor\n"
        "get_reusable_executor().shutdown(wait=True)  # reap the workers: their peak counts\n"
        "peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,\n"
        "           resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024\n"
        "print(json.dumps({'pairs': m['totals']['candidate_pairs'], 'kept': m['num_pairs'], 'wall_s': w,\n"
        "                  'pairs_per_s': m['totals']['candidate_pairs'] / w, 'timings': dict(t),\n"
        "                  'peak_rss_mb': peak, 'matcher': m['options']['matcher'],\n"
        "                  'graph_s': sum((q.get('graph') or {}).get('seconds', 0.0) for q in m['sequences'])}))\n"
    )
    result = json.loads(subprocess.check_output([sys.executable, "-c", code]).decode().strip().splitlines()[-1])
    errors = []
    for path, group in reader.iter_pair_refs(out):
        with h5py.File(path) as f:
            p = shards.read_pair(f, group)
        errors.append(geometry.rotation_angle_deg(p["R1"] @ gt_R(raw, p["frame0"], p["frame1"]) @ p["R0"].T))
    result["residual_deg_mean"] = float(np.mean(errors)) if errors else None
    return result


def show(name: str, r: dict) -> None:
    stages = "  ".join(f"{s} {r['timings'].get(s, 0):.1f}s" for s in STAGES)
    acc = "n/a" if r["residual_deg_mean"] is None else f"{r['residual_deg_mean']:.3f} deg"
    print(
        f"{name:<22} {r['pairs']:>5} pairs  kept {r['kept']:>4}  {r['wall_s']:7.1f} s  "
        f"{r['pairs_per_s']:6.2f} pairs/s  "
        f"peak {r['peak_rss_mb']:6.0f} MB  residual {acc}"
    )
    print(
        f"{'':<22} stage time (summed over workers): {stages}"
        + (f"  [matcher {r['matcher']}]" if "matcher" in r else "")
    )


NAIVE = {1: "1 OpenCV thread", 0: "OpenCV threads"}


def table(rows: list[dict]) -> None:
    """Every input side by side: rates, speed-ups over both naive variants, accuracy."""
    cells = {}

    def cell(label: str, fn) -> None:
        cells[label] = [fn(r) for r in rows]

    def rate(r: dict | None) -> str:
        return "-" if r is None else f"{r['pairs_per_s']:.2f}"

    def residual(r: dict | None) -> str:
        return "-" if r is None or r["residual_deg_mean"] is None else f"{r['residual_deg_mean']:.4f}"

    cell("candidate pairs", lambda r: str(r["ours"]["pairs"]))
    cell(f"weakrect --jobs {rows[0]['jobs']}, pairs/s", lambda r: rate(r["ours"]))
    cell("  matcher", lambda r: r["ours"]["matcher"])
    cell("  same, --matcher float32", lambda r: rate(r["float32"]))
    # what the measured stage CPU would allow, spread perfectly over the cores with no start-up, no
    # idle core and no main-process work: an upper bound on the default's speed at today's stages
    cell(
        "  ceiling: stage CPU / cores",
        lambda r: f"{r['ours']['pairs'] * r['jobs'] / sum(r['ours']['timings'].values()):.2f}",
    )
    if any(r["ransac"] for r in rows):
        cell("  same, the other --ransac", lambda r: rate(r["ransac"]))
    for threads, label in NAIVE.items():
        cell(f"naive, {label}, pairs/s", lambda r, t=threads: rate(r["naive"].get(t)))
    for threads, label in NAIVE.items():
        cell(
            f"speed-up over naive ({label})",
            lambda r, t=threads: (
                f"{r['ours']['pairs_per_s'] / r['naive'][t]['pairs_per_s']:.1f}x" if t in r["naive"] else "-"
            ),
        )
    cell(
        "10x naive (OpenCV threads) needs",
        lambda r: f"{10 * r['naive'][0]['pairs_per_s']:.2f}" if 0 in r["naive"] else "-",
    )
    cell("residual weakrect, deg", lambda r: residual(r["ours"]))
    cell("residual float32 matcher, deg", lambda r: residual(r["float32"]))
    if any(r["ransac"] for r in rows):
        cell("residual, the other --ransac, deg", lambda r: residual(r["ransac"]))
    cell("residual naive (1 thread), deg", lambda r: residual(r["naive"].get(1)))
    width = max(len(k) for k in cells) + 2
    print()
    print(f"{'summary':<{width}}" + "".join(f"{str(r['frames']) + ' frames':>14}" for r in rows))
    for label, values in cells.items():
        print(f"{label:<{width}}" + "".join(f"{v:>14}" for v in values))
    print()


def graph_share(run: dict) -> None:
    print(
        f"{'':<22} graph stage (averaging, main process): {run['graph_s']:.2f} s of {run['wall_s']:.1f} s wall "
        f"({run['graph_s'] / run['wall_s']:.1%})"
    )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 600], help="inputs' lengths, side by side")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--long", type=int, default=2000, help="frames of the long sequence for the memory check (0: skip)")
    ap.add_argument("--skip-naive", action="store_true")
    ap.add_argument(
        "--skip-threaded-naive", action="store_true", help="run the naive baseline on one OpenCV thread only"
    )
    ap.add_argument(
        "--naive-pairs",
        type=int,
        default=0,
        help="run the naive baseline on only the first N candidate pairs of each input (0: all; its rate per "
        "pair does not depend on the input's length)",
    )
    ap.add_argument("--repeat", type=int, default=3, help="weakrect runs; the median one is reported")
    ap.add_argument("--skip-pairwise", action="store_true", help="no --rotations pairwise run")
    ap.add_argument("--skip-float32", action="store_true", help="no --matcher float32 runs beside the default's engine")
    ap.add_argument(
        "--compare-ransac",
        default="",
        metavar="ENGINE",
        help="also run weakrect with --ransac ENGINE, alternating with the default's runs (colmap or opencv)",
    )
    ap.add_argument(
        "--graph-keys", type=int, default=10000, help="key frames of the synthetic graph to average (0: skip)"
    )
    args = ap.parse_args()
    every = 10
    rows = []
    for frames in args.frames:
        # Both pipelines read only the key frames, so only those are rendered; both then run at
        # --every 1 on them, which is the same work as --every 10 on the full sequence.
        raw = render(ROOT / f"keys{frames}", frames, every, all_frames=False)
        print(f"input: key frames of a {frames}-frame synthetic 640x480 sequence, --every {every} --k 10")
        # this machine's speed drifts from run to run: weakrect (seconds) runs --repeat times and
        # its median run is compared; the naive baseline runs once (minutes, so it averages itself).
        # The --matcher float32 runs (the accelerated engine's effect) alternate with the default's,
        # so a drift of the machine's speed does not fall on one of them.
        compare = not args.skip_float32
        runs, f32, other = [], [], []
        for _ in range(args.repeat):
            runs.append(weakrect_run(raw, ROOT / "weakrect", args.jobs, 1))
            if compare and runs[0]["matcher"] != "float32":
                f32.append(weakrect_run(raw, ROOT / "weakrect", args.jobs, 1, "float32"))
            if args.compare_ransac:
                other.append(weakrect_run(raw, ROOT / "weakrect", args.jobs, 1, ransac=args.compare_ransac))
        runs.sort(key=lambda r: r["wall_s"])
        f32.sort(key=lambda r: r["wall_s"])
        other.sort(key=lambda r: r["wall_s"])
        ours = runs[len(runs) // 2]
        show(f"weakrect --jobs {args.jobs}", ours)
        graph_share(ours)
        if len(runs) > 1:
            rates = ", ".join(f"{r['pairs_per_s']:.1f}" for r in runs)
            print(f"{'':<22} {len(runs)} runs: {rates} pairs/s (median shown)")
        row = {
            "frames": frames,
            "jobs": args.jobs,
            "raw": raw,
            "ours": ours,
            "naive": {},
            "float32": None,
            "ransac": None,
        }
        if f32:
            row["float32"] = f32[len(f32) // 2]
            show("--matcher float32", row["float32"])
            rates = ", ".join(f"{r['pairs_per_s']:.1f}" for r in f32)
            print(
                f"{'':<22} {len(f32)} runs: {rates} pairs/s; {ours['matcher']} is "
                f"{ours['pairs_per_s'] / row['float32']['pairs_per_s']:.2f}x float32 (medians)"
            )
        if other:
            alt = row["ransac"] = other[len(other) // 2]
            show(f"--ransac {args.compare_ransac}", alt)
            rates = ", ".join(f"{r['pairs_per_s']:.1f}" for r in other)
            print(
                f"{'':<22} {len(other)} runs: {rates} pairs/s; the default is "
                f"{ours['pairs_per_s'] / alt['pairs_per_s']:.2f}x --ransac {args.compare_ransac} (medians)"
            )
        if not args.skip_naive:
            # The baseline runs "in one process": one OpenCV thread, as weakrect's workers.
            # The same script left to OpenCV's own threading (every core) is shown beside it.
            for threads in (1,) if args.skip_threaded_naive else (1, 0):
                base = naive(raw, ROOT / "naive", 1, 10, threads, args.naive_pairs)
                label = NAIVE[threads]
                show(f"naive, {label}", base)
                print(f"speed-up over naive ({label}): {ours['pairs_per_s'] / base['pairs_per_s']:.1f}x")
                row["naive"][threads] = base
        rows.append(row)
    table(rows)
    if not args.skip_pairwise:
        first = rows[0]
        pw = weakrect_run(first["raw"], ROOT / "weakrect_pairwise", args.jobs, 1, rotations="pairwise")
        show(f"--rotations pairwise {first['frames']}", pw)
    if args.graph_keys:
        from graph_scale import time_averaging  # bench/ is this script's folder, first on sys.path

        r = time_averaging(args.graph_keys, 10)
        print(
            f"graph averaging alone, synthetic band graph of {r['keys']} key frames ({r['edges']} edges, k=10): "
            f"{r['seconds']:.1f} s ({r['cpu_s']:.1f} s CPU), pair error {r['pair_error_deg_mean']:.4f} deg"
        )
    if args.long:
        keys = render(ROOT / f"keys{args.long}", args.long, every, all_frames=False)
        long = weakrect_run(keys, ROOT / "weakrect_long", args.jobs, 1)
        show(f"weakrect {args.long} frames", long)
        # memory against length with the same matcher (an accelerated one loads torch's library: a fixed cost)
        first = rows[0]
        same = (
            first["ours"]
            if long["matcher"] == first["ours"]["matcher"]
            else weakrect_run(first["raw"], ROOT / "weakrect", args.jobs, 1, long["matcher"])
        )
        print(
            f"peak memory, matcher {long['matcher']}: {same['peak_rss_mb']:.0f} MB at {first['frames']} frames, "
            f"{long['peak_rss_mb']:.0f} MB at {args.long} frames"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
