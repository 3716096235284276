"""Presets make a kind of video a one-word choice: --preset kitti on wide, forward-moving frames."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from weakrect import geometry, synthetic
from weakrect.dataset.reader import iter_pair_refs
from weakrect.dataset.shards import read_pair
from weakrect.io.groundtruth import frame_relative_pose
from weakrect.preprocess import PreprocessConfig, preprocess, resolve_config
from weakrect.preprocess.config import DEFAULT_PRESET, preset, presets


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """45 frames of a KITTI-like drive at KITTI's 1226x370: 0.1 m forward per frame (KITTI at a tenth of
    the scale), a street of boxes on both sides, under half a degree of rotation per frame."""
    out = tmp_path_factory.mktemp("kitti") / "drive"
    synthetic.render_sequence(out, 45, 1226, 370, 0, trajectory="driving")
    return out


def rotations_deg(dataset, raw):
    """(ground-truth rotation, rotation left after rectification) of every stored pair, deg."""
    before, after = [], []
    for path, group in iter_pair_refs(dataset):
        with h5py.File(path, "r") as f:
            p = read_pair(f, group)
        R, _ = frame_relative_pose(raw, p["frame0"], p["frame1"])
        before.append(geometry.rotation_angle_deg(R))
        after.append(geometry.rotation_angle_deg(p["R1"] @ R @ p["R0"].T))
    return np.array(before), np.array(after)


def test_every_shipped_preset_resolves():
    names = presets()
    assert {"nyu", "kitti", "7scenes", "scannet"} <= set(names) and DEFAULT_PRESET == "nyu"
    for name in names:
        config = resolve_config(name)
        assert isinstance(config, PreprocessConfig)
        for section, values in preset(name).items():  # what a preset sets is what the config holds
            for key, value in values.items():
                assert getattr(getattr(config, section), key) == value, (name, section, key)
    assert resolve_config("nyu") == PreprocessConfig()  # the default preset is the defaults


def test_kitti_preset_keeps_a_drive_accurately(drive, tmp_path):
    manifest = preprocess(drive, tmp_path / "kitti", resolve_config("kitti"), jobs=2, preset="kitti")
    totals = manifest["totals"]
    assert totals["candidate_pairs"] == 63  # 23 key frames, each with its next 3
    assert totals["kept_pairs"] >= 0.9 * totals["candidate_pairs"], totals["rejected"]
    before, after = rotations_deg(tmp_path / "kitti", drive)
    assert after.mean() < 0.05 and after.mean() < 0.2 * before.mean(), (before.mean(), after.mean())
    path, group = next(iter_pair_refs(tmp_path / "kitti"))
    with h5py.File(path, "r") as f:
        assert f[group]["image0"].shape == (256, 832, 3)
    assert manifest["options"]["preset"] == "kitti" and manifest["hints"] == []


def test_the_default_preset_fails_the_drive_and_the_summary_says_what_to_change(drive, tmp_path):
    manifest = preprocess(drive, tmp_path / "nyu", PreprocessConfig(), jobs=2)
    totals = manifest["totals"]
    assert totals["kept_pairs"] <= 0.2 * totals["candidate_pairs"]
    assert totals["rejected"]["aspect_distorted"] >= 0.5 * totals["candidate_pairs"]
    (hint,) = manifest["hints"]
    assert "--width" in hint and "--height 256" in hint and "--preset kitti" in hint


def _totals(candidates, rejected, by_gap):
    reasons = dict.fromkeys(
        (
            "corrupt_frame",
            "too_few_matches",
            "estimation_failed",
            "too_few_inliers",
            "low_inlier_ratio",
            "degenerate",
            "low_parallax",
            "crop_too_small",
            "aspect_distorted",
        ),
        0,
    )
    return {"candidate_pairs": candidates, "rejected": {**reasons, **rejected}, "by_gap": by_gap}


def test_hints_name_the_setting_that_fixes_the_dominant_reason():
    from weakrect.preprocess.report import hints

    config = PreprocessConfig()  # every 10, k 10
    # near key frames keep their pairs, far ones lose them to matching: pair fewer (--k)
    by_gap = {
        str(g): {"candidates": 10, "kept": 9 if g <= 3 else 1, "too_few_matches": 1 if g <= 3 else 9}
        for g in range(1, 11)
    }
    (hint,) = hints(_totals(100, {"too_few_matches": 66}, by_gap), config, [(640, 480)])
    assert "--k 3" in hint and "too few matches" in hint and "--preset kitti" not in hint
    # even neighbouring key frames fail, on wide frames: take key frames closer (--every), or the kitti preset
    by_gap = {str(g): {"candidates": 10, "kept": 1, "too_few_matches": 9} for g in range(1, 11)}
    (hint,) = hints(_totals(100, {"too_few_matches": 90}, by_gap), config, [(1226, 370)])
    assert "--every 3" in hint and "--preset kitti" in hint
    # too little translation: key frames further apart
    (hint,) = hints(_totals(100, {"low_parallax": 70}, {}), config, [(640, 480)])
    assert "--every 20" in hint
    # portrait and landscape clips at one stored size: the size of the frames that lost their pairs,
    # and that one run stores one size
    (hint,) = hints(
        _totals(60, {"aspect_distorted": 30}, {}),
        PreprocessConfig.from_dict({"rectify": {"width": 448}}),
        [(360, 640), (426, 240)],
    )
    assert "(frames are 360x640)" in hint and "--width 128 --height 256" in hint
    assert "the other sequences' frames (426x240) have another aspect" in hint and "run each aspect apart" in hint
    # no dominant reason, or one no setting fixes: no hint
    assert hints(_totals(100, {"too_few_matches": 30, "aspect_distorted": 30}, {}), config, [(640, 480)]) == []
    assert hints(_totals(100, {"degenerate": 80}, {}), config, [(640, 480)]) == []
