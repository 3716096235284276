"""Time ``--rotations graph``'s per-sequence averaging on a synthetic band graph (no images).

A random rotational walk of N key frames, each paired with its next k (the pipeline's graph), every
edge's rotation with 0.1 deg of noise and a share of outliers several degrees off (planar rivals),
averaged by :func:`weakrect.preprocess.graph.average_sequence` as a graph run does in its main
process. ``python bench/graph_scale.py --keys 10000`` prints the seconds and the accuracy.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from weakrect import geometry
from weakrect.preprocess import PreprocessConfig, graph


def band_summary(num_keys: int, k: int, seed: int = 0, noise_deg: float = 0.1, outlier_share: float = 0.05):
    """A two-view cache summary of a band graph, and the true world-to-camera orientations."""
    rng = np.random.default_rng(seed)
    steps = Rotation.from_rotvec(rng.normal(size=(num_keys - 1, 3)) * 0.04)
    truth = [Rotation.identity()]
    for s in steps:
        truth.append(s * truth[-1])
    truth = Rotation.concatenate(truth)
    i = np.concatenate([np.full(min(k, num_keys - 1 - a), a) for a in range(num_keys - 1)])
    j = np.concatenate([np.arange(a + 1, min(a + k + 1, num_keys)) for a in range(num_keys - 1)])
    noise = Rotation.from_rotvec(rng.normal(size=(len(i), 3)) * np.deg2rad(noise_deg) / np.sqrt(3))
    outlier = rng.random(len(i)) < outlier_share
    rival = Rotation.from_rotvec(rng.normal(size=(int(outlier.sum()), 3)) * 0.1)
    rotvec = noise.as_rotvec()
    rotvec[outlier] = rival.as_rotvec()
    R = (Rotation.from_rotvec(rotvec) * truth[j] * truth[i].inv()).as_matrix()
    n = len(i)
    summary = {
        "pairs": np.column_stack([i, j]),
        "reason": np.array([""] * n),
        "num_matches": np.full(n, 500),
        "num_inliers": np.full(n, 400),
        "ambiguity_deg": np.zeros(n),
        "R": R,
        "rivals": np.full((n, graph.MAX_RIVALS, 3, 3), np.nan),
    }
    return summary, truth.as_matrix()


def time_averaging(num_keys: int, k: int = 10, seed: int = 0) -> dict:
    summary, truth = band_summary(num_keys, k, seed)
    t0 = time.perf_counter()
    c0 = time.process_time()
    averaged = graph.average_sequence(num_keys, [summary], PreprocessConfig())
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    orient = averaged["orientations"]
    pairs = summary["pairs"][:: max(1, len(summary["pairs"]) // 2000)]
    err = [
        geometry.rotation_angle_deg((orient[b] @ orient[a].T) @ (truth[b] @ truth[a].T).T)
        for a, b in pairs
        if np.isfinite(orient[a]).all() and np.isfinite(orient[b]).all()
    ]
    return {
        "keys": num_keys,
        "edges": len(summary["pairs"]),
        "seconds": seconds,
        "cpu_s": cpu,
        "placed": averaged["stats"]["frames"],
        "pair_error_deg_mean": float(np.mean(err)) if err else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keys", type=int, default=10000)
    ap.add_argument("--k", type=int, default=10)
    args = ap.parse_args()
    r = time_averaging(args.keys, args.k)
    print(
        f"graph averaging, {r['keys']} key frames, {r['edges']} edges (k={args.k}): {r['seconds']:.1f} s "
        f"({r['cpu_s']:.1f} s CPU), {r['placed']} placed, pair error {r['pair_error_deg_mean']:.4f} deg"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
