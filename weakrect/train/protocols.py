"""Depth benchmarks' evaluation protocols, as plain data (no torch: the CLI reads the names)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Protocol:
    """How a benchmark's ground truth is read and which of it counts."""

    depth_scale: float  # depth PNG units per metre
    min_depth: float  # m
    max_depth: float  # m
    crop: tuple[float, float, float, float] | None = None  # (top, bottom, left, right) as fractions of H, W


PROTOCOLS = {
    "7scenes": Protocol(1000.0, 0.1, 10.0),  # the default
    "nyu": Protocol(5000.0, 0.1, 10.0, (45 / 480, 471 / 480, 41 / 640, 601 / 640)),
    # KITTI's Eigen split as SC-SfMLearner's eval_depth.py and monodepth2 score it: projected LiDAR
    # depth (PNGs at 256 per metre, KITTI's depth format; 0 where no point fell), 0.001-80 m, Garg's
    # crop (sc_depth_pl's compute_errors clamps at 0.1 m instead)
    "kitti": Protocol(256.0, 1e-3, 80.0, (0.40810811, 0.99189189, 0.03594771, 0.96405229)),
}
