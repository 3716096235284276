"""Shared fixtures: exact synthetic scenes rendered once per session, and the 7-Scenes sample."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from weakrect import synthetic

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes-redkitchen" / "seq-01"


def render_key_frames(out: Path, num_frames: int, every: int, width: int = 640, height: int = 480, seed: int = 0) -> dict:
    """Render only every ``every``-th frame of a handheld trajectory (7-Scenes layout, original indices).

    A preprocess run with ``--every 1`` on the result sees exactly the key frames a run with
    ``--every N`` would see on the full sequence, at a fraction of the rendering time.
    """
    out.mkdir(parents=True, exist_ok=True)
    scene = synthetic.make_scene(seed)
    poses = synthetic.handheld_trajectory(num_frames, seed=seed)
    K = synthetic.default_intrinsics(width, height)
    for i in range(0, num_frames, every):
        rgb, depth = synthetic.render_frame(scene, poses[i], K, width, height)
        cv2.imwrite(str(out / f"frame-{i:06d}.color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / f"frame-{i:06d}.depth.png"), np.round(depth * 1000).astype(np.uint16))
        np.savetxt(out / f"frame-{i:06d}.pose.txt", poses[i], fmt="%.12e")
    np.savetxt(out / "camera-intrinsics.txt", K, fmt="%.12e")
    return {"K": K, "poses": poses, "dir": out}


@pytest.fixture(scope="session")
def synthetic_keys(tmp_path_factory) -> dict:
    """12 key frames (every 10th of 120) of a 640x480 synthetic handheld sequence with exact poses."""
    return render_key_frames(tmp_path_factory.mktemp("synthetic") / "room", num_frames=120, every=10)


@pytest.fixture(scope="session")
def small_synthetic(tmp_path_factory) -> dict:
    """A quick 320x240 sequence of 6 key frames, for CLI and determinism tests."""
    return render_key_frames(tmp_path_factory.mktemp("small") / "room", num_frames=60, every=10, width=320, height=240, seed=1)


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    if not (SEVEN_SCENES / "camera-intrinsics.txt").is_file():
        pytest.skip(f"real data not available: {SEVEN_SCENES} is absent (CI always has ../shared/data)")
    return SEVEN_SCENES


def gt_relative(dir_: Path, frame0: str, frame1: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth (R, t) of a pair from 7-Scenes-style pose files: X1 = R X0 + t."""
    def pose(name: str) -> np.ndarray:
        return np.loadtxt(dir_ / (name.rsplit(".color", 1)[0] + ".pose.txt"))
    T = np.linalg.inv(pose(frame1)) @ pose(frame0)
    return T[:3, :3], T[:3, 3]
