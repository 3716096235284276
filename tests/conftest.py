"""Shared fixtures: exact synthetic scenes rendered once per session, and the 7-Scenes sample; the
quick settings the robustness tests run with, and a dataset's pairs as comparable tuples."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from weakrect import synthetic
from weakrect.dataset import reader, shards
from weakrect.io import groundtruth

# small, quick runs on the small synthetic sequences, as a config and as preprocess flags
FAST = {
    "sampling": {"every": 1, "unit_size": 1},
    "rectify": {"width": 160, "height": 128},
    "filter": {"min_matches": 40, "min_inliers": 30},
}
FAST_ARGS = ["--every", "1", "--unit-size", "1", "--size", "160x128", "--min-matches", "40", "--min-inliers", "30"]
FAST_ARGS += ["-q"]


def pairs_of(dataset) -> list[tuple]:
    """Every stored pair of a dataset as (frame0, frame1, image0 bytes, R bytes), in manifest order."""
    out = []
    for path, group in reader.iter_pair_refs(dataset):
        with h5py.File(path, "r") as f:
            p = shards.read_pair(f, group)
        out.append((p["frame0"], p["frame1"], p["image0"].tobytes(), p["R"].tobytes()))
    return out


SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes-redkitchen" / "seq-01"


def render_key_frames(
    out: Path, num_frames: int, every: int, width: int = 640, height: int = 480, seed: int = 0
) -> dict:
    """Render only every ``every``-th frame of a handheld trajectory (7-Scenes layout, original indices).

    A preprocess run with ``--every 1`` on the result sees exactly the key frames a run with
    ``--every N`` would see on the full sequence, at a fraction of the rendering time.
    """
    info = synthetic.render_sequence(out, num_frames=num_frames, width=width, height=height, seed=seed, every=every)
    return {"K": info["K"], "poses": info["poses"], "dir": out}


@pytest.fixture(scope="session")
def synthetic_keys(tmp_path_factory) -> dict:
    """12 key frames (every 10th of 120) of a 640x480 synthetic handheld sequence with exact poses."""
    return render_key_frames(tmp_path_factory.mktemp("synthetic") / "room", num_frames=120, every=10)


@pytest.fixture(scope="session")
def small_synthetic(tmp_path_factory) -> dict:
    """A quick 320x240 sequence of 6 key frames, for CLI and determinism tests."""
    return render_key_frames(
        tmp_path_factory.mktemp("small") / "room", num_frames=60, every=10, width=320, height=240, seed=1
    )


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    if not (SEVEN_SCENES / "camera-intrinsics.txt").is_file():
        pytest.skip(f"real data not available: {SEVEN_SCENES} is absent (CI always has ../shared/data)")
    return SEVEN_SCENES


def gt_relative(dir_: Path, frame0: str, frame1: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth (R, t) of a pair from 7-Scenes-style pose files: X1 = R X0 + t."""
    return groundtruth.frame_relative_pose(dir_, frame0, frame1)
