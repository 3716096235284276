"""`weakrect stats` on datasets (issue 11): lens distortion and the manifest's settings are honoured, and
every flow is in source pixels so that raw frames and stored pairs compare like with like."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from weakrect import stats
from weakrect.dataset.reader import iter_pair_refs
from weakrect.dataset.shards import read_pair
from weakrect.errors import InputError
from weakrect.preprocess import PreprocessConfig, preprocess
from weakrect.preprocess.matching import MatchingConfig
from weakrect.preprocess.pose import PoseConfig
from weakrect.stats import measure

DIST = np.array([-0.25, 0.05, 0.0, 0.0])  # barrel: about 20 px at the corners of a 320x240 frame
FAST = {
    "sampling": {"every": 1, "unit_size": 2},
    "rectify": {"width": 160, "height": 128},
    "filter": {"min_matches": 40, "min_inliers": 30},
}
SETTINGS = {"matching": {"max_keypoints": 1500, "ratio": 0.75}, "pose": {"max_error_px": 1.5}}


def _distort_sequence(src: Path, dst: Path, K: np.ndarray) -> Path:
    """The synthetic sequence as a lens with DIST would see it: each distorted pixel takes the ideal
    image's (and depth map's) value at its undistorted position."""
    dst.mkdir(parents=True)
    h, w = cv2.imread(str(next(src.glob("*.color.png")))).shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    grid = np.stack([u, v], -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(grid, K, DIST, P=K).reshape(h, w, 2).astype(np.float32)
    for p in src.iterdir():
        if p.name.endswith(".color.png"):
            img = cv2.imread(str(p))
            cv2.imwrite(str(dst / p.name), cv2.remap(img, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR))
        elif p.name.endswith(".depth.png"):
            depth = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            out = cv2.remap(depth, ideal[..., 0], ideal[..., 1], cv2.INTER_NEAREST, borderValue=0)
            cv2.imwrite(str(dst / p.name), out)
        else:
            shutil.copy(p, dst / p.name)
    return dst


@pytest.fixture(scope="module")
def distorted(small_synthetic, tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("distorted")
    raw = _distort_sequence(small_synthetic["dir"], base / "room", small_synthetic["K"])
    ds = base / "ds"
    preprocess(raw, ds, PreprocessConfig.from_dict({**FAST, **SETTINGS}), distortion=DIST)
    return {"raw": raw, "ds": ds, "K": small_synthetic["K"]}


def _pair(path, group) -> dict:
    with h5py.File(path, "r") as f:
        return read_pair(f, group)


def _poses(raw: Path, name: str) -> np.ndarray:
    return np.loadtxt(raw / name.replace(".color.png", ".pose.txt"))


def test_dataset_gt_undistorts_before_h0(distorted):
    """Every distorted source pixel with depth, undistorted, taken into the stored image by H0; the depth's
    3D point on the undistorted ray; flows in the rectified cameras, in source pixels (written out here)."""
    raw, K = distorted["raw"], distorted["K"]
    s = stats.compute_stats(distorted["ds"], gt_root=raw, num_samples=0, max_pairs=3)
    assert s["source"] == "dataset_gt" and s["num_pairs"] == 3 and s["flow_unit"] == "source_px"
    for (path, group), got in zip(list(iter_pair_refs(distorted["ds"]))[:3], s["pairs"]):
        p = _pair(path, group)
        assert got["frame0"] == p["frame0"]
        T = np.linalg.inv(_poses(raw, p["frame1"])) @ _poses(raw, p["frame0"])
        R, t = p["R1"] @ T[:3, :3] @ p["R0"].T, p["R1"] @ T[:3, 3]
        depth = cv2.imread(str(raw / p["frame0"].replace(".color.", ".depth.")), cv2.IMREAD_UNCHANGED) / 1000.0
        v, u = np.nonzero(depth > 0)
        und = cv2.undistortPoints(np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2), K, DIST, P=K)
        und = und.reshape(-1, 2)
        q = p["H0"] @ np.vstack([und.T, np.ones(len(und))])
        q = q[:2] / q[2]
        h, w = p["image0"].shape[:2]
        ok = (q[0] >= -0.5) & (q[0] <= w - 0.5) & (q[1] >= -0.5) & (q[1] <= h - 0.5)
        X0 = depth[v[ok], u[ok]] * (np.linalg.inv(K) @ np.vstack([und[ok].T, np.ones(ok.sum())]))
        Xr = p["R0"] @ X0  # the point in the rectified camera 0, seen at q in the stored image
        Ks, fx, fy, cx, cy = p["K"], p["K"][0, 0], p["K"][1, 1], p["K"][0, 2], p["K"][1, 2]
        Y = R @ Xr + t[:, None]
        ray = R @ np.vstack([(q[0, ok] - cx) / fx, (q[1, ok] - cy) / fy, np.ones(ok.sum())])
        full = np.stack([fx * Y[0] / Y[2] + cx, fy * Y[1] / Y[2] + cy])
        rotp = np.stack([fx * ray[0] / ray[2] + cx, fy * ray[1] / ray[2] + cy])
        scale = np.array([[Ks[0, 0] / K[0, 0]], [Ks[1, 1] / K[1, 1]]])
        rot = np.linalg.norm((rotp - q[:, ok]) / scale, axis=0).mean()
        trans = np.linalg.norm((full - rotp) / scale, axis=0).mean()
        assert got["num_points"] == ok.sum()
        assert got["rot_flow_px"] == pytest.approx(rot, rel=1e-6)
        assert got["trans_flow_px"] == pytest.approx(trans, rel=1e-6)
        assert got["rotation_deg"] < 0.5  # the rectification left little rotation


def test_dataset_matches_use_the_manifests_settings(distorted, monkeypatch):
    seen = []
    real_extract, real_pose = measure.extract_features, measure.estimate_pose

    def extract(gray, config):
        seen.append(config)
        return real_extract(gray, config)

    def pose(p0, p1, K, size, config, seed=0):
        seen.append(config)
        return real_pose(p0, p1, K, size, config, seed=seed)

    monkeypatch.setattr(measure, "extract_features", extract)
    monkeypatch.setattr(measure, "estimate_pose", pose)
    s = stats.compute_stats(distorted["ds"], max_pairs=2)
    assert s["source"] == "matches" and s["num_pairs"] == 2 and s["flow_unit"] == "source_px"
    made = json.loads((distorted["ds"] / "manifest.json").read_text())["config"]
    expected_m = MatchingConfig(**made["matching"])
    expected_p = PoseConfig(**made["pose"])
    assert expected_m.max_keypoints == 1500 and expected_p.max_error_px == 1.5
    matching = [c for c in seen if isinstance(c, MatchingConfig)]
    posing = [c for c in seen if isinstance(c, PoseConfig)]
    assert len(matching) >= 4 and len(posing) >= 2
    assert all(c == expected_m for c in matching) and all(c == expected_p for c in posing)


def test_raw_frames_and_stored_pairs_are_on_one_scale(small_synthetic, tmp_path):
    """The same pairs, raw (320x240 frames) and stored unrotated at 160x128 (--no-rectify): the same flows
    in source pixels, where stored-image pixels would be about half."""
    raw = stats.compute_stats(small_synthetic["dir"], every=1, num_samples=0)
    ds = tmp_path / "ds"
    preprocess(
        small_synthetic["dir"],
        ds,
        PreprocessConfig.from_dict({**FAST, "rectify": {**FAST["rectify"], "rectify": False}}),
    )
    stored = stats.compute_stats(ds, gt_root=small_synthetic["dir"], num_samples=0)
    assert raw["flow_unit"] == stored["flow_unit"] == "source_px"
    by_frames = {(p["frame0"], p["frame1"]): p for p in raw["pairs"]}
    same = [
        (by_frames[(p["frame0"], p["frame1"])], p) for p in stored["pairs"] if (p["frame0"], p["frame1"]) in by_frames
    ]
    assert len(same) >= 3
    for a, b in same:
        assert b["rotation_deg"] == pytest.approx(a["rotation_deg"], abs=1e-6)  # R0 = R1 = I
        assert b["rot_flow_px"] == pytest.approx(a["rot_flow_px"], rel=0.05)
        assert b["trans_flow_px"] == pytest.approx(a["trans_flow_px"], rel=0.05)


def test_compare_refuses_a_stats_json_in_other_units(small_synthetic, tmp_path):
    s = stats.run_stats(small_synthetic["dir"], tmp_path / "raw", every=2, num_samples=200)
    assert json.loads((tmp_path / "raw" / "stats.json").read_text())["flow_unit"] == "source_px"
    old = {k: v for k, v in s.items() if k not in ("_compare", "flow_unit", "flow_unit_note")}
    (tmp_path / "old_raw.json").write_text(json.dumps(old))  # an older raw run: source pixels already
    stats.run_stats(small_synthetic["dir"], tmp_path / "a", tmp_path / "old_raw.json", every=2, num_samples=200)
    (tmp_path / "old_ds.json").write_text(json.dumps({**old, "input": "dataset"}))  # stored-image pixels
    with pytest.raises(InputError, match="source_px"):
        stats.run_stats(small_synthetic["dir"], tmp_path / "b", tmp_path / "old_ds.json", every=2, num_samples=200)


def test_raw_matches_take_the_lens_distortion(distorted, small_synthetic, tmp_path):
    """``stats --distortion`` on raw frames without ground truth: the matches are undistorted as
    preprocess --distortion undistorts them, so the measured rotations are the ground truth's (they
    were the distorted image's, 10-20 % short, without it); a dataset's own comes from its manifest."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for p in distorted["raw"].iterdir():
        if p.name.endswith(".color.png") or p.name == "camera-intrinsics.txt":
            shutil.copy(p, frames / p.name)
    truth = stats.compute_stats(small_synthetic["dir"], every=1)
    plain = stats.compute_stats(frames, every=1)
    fixed = stats.compute_stats(frames, every=1, distortion=DIST)
    assert truth["source"] == "raw_gt" and plain["source"] == fixed["source"] == "matches"

    def rot(result):
        return {(p["frame0"], p["frame1"]): p["rotation_deg"] for p in result["pairs"]}

    truth_r, fixed_r, plain_r = rot(truth), rot(fixed), rot(plain)
    assert fixed_r.keys() == truth_r.keys() and len(truth_r) >= 4
    # the wrong camera model leaves a pose on fewer than MIN_POSE_INLIERS inliers (skipped) on one pair
    assert plain_r.keys() <= truth_r.keys() and len(plain_r) >= len(truth_r) - 1
    fixed_error = np.array([abs(fixed_r[k] - truth_r[k]) for k in truth_r])
    plain_error = np.array([abs(plain_r[k] - truth_r[k]) for k in plain_r])
    # measured: 0.005-0.022 deg on four pairs and 0.52 on the first (its matches on the small, blurred
    # corners), against 0.6-1.7 deg for every pair without --distortion with pycolmap's RANSAC; with
    # OpenCV's (the default since) the undistorted model's errors are the same and the distorted one
    # lands 0.78, 1.31, 0.08, 0.016 and 1.41 deg off: a wrong camera model leaves the rotation to the
    # basin a RANSAC falls into, off on most pairs and by far more than with the model
    assert np.median(fixed_error) < 0.03 and (fixed_error < 0.05).sum() >= len(fixed_error) - 1
    assert np.median(plain_error) > 0.3 and (plain_error > 0.3).sum() > len(plain_error) // 2
    with pytest.raises(InputError, match="--distortion applies to raw sequences"):
        stats.compute_stats(distorted["ds"], distortion=DIST)
