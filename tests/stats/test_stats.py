"""`weakrect stats`: rotational vs translational flow (paper Fig. 3), all three sources."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import pairs_of

from weakrect import stats
from weakrect.cli import main
from weakrect.errors import InputError
from weakrect.io import groundtruth
from weakrect.stats import measure

# ---------------------------------------------------------------------------------------------
# An independent implementation of the paper's definitions (no code from weakrect.stats)


def _angle_deg(R: np.ndarray) -> float:
    """Angle of the nearest rotation (7-Scenes' poses are orthonormal only to ~1e-6, which moves arccos)."""
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _flow_means(K, R, t, u, v, d, scale=(1.0, 1.0)):
    """Mean |rotational| and |translational| flow of pixels (u, v) with depth d, written out by hand; each
    flow component divided by ``scale`` (x, y) first (stored-to-source focal ratios: source pixels)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    X = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d])
    Y = R @ X + t[:, None]
    fu, fv = fx * Y[0] / Y[2] + cx, fy * Y[1] / Y[2] + cy
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)])
    Z = R @ ray
    ru, rv = fx * Z[0] / Z[2] + cx, fy * Z[1] / Z[2] + cy
    sx, sy = scale
    return (
        float(np.mean(np.hypot((ru - u) / sx, (rv - v) / sy))),
        float(np.mean(np.hypot((fu - ru) / sx, (fv - rv) / sy))),
    )


def _independent_original(seq: Path, every: int = 10):
    K = np.loadtxt(seq / "camera-intrinsics.txt")
    names = sorted(p.name.split(".")[0] for p in seq.glob("frame-*.color.*"))[::every]
    rows = []
    for a, b in zip(names[:-1], names[1:]):
        T = np.linalg.inv(np.loadtxt(seq / f"{b}.pose.txt")) @ np.loadtxt(seq / f"{a}.pose.txt")
        raw = cv2.imread(str(seq / f"{a}.depth.png"), cv2.IMREAD_UNCHANGED)
        v, u = np.nonzero((raw > 0) & (raw < 65535))
        d = raw[v, u] / 1000.0
        rot, trans = _flow_means(K, T[:3, :3], T[:3, 3], u.astype(float), v.astype(float), d)
        rows.append((_angle_deg(T[:3, :3]), np.linalg.norm(T[:3, 3]), rot, trans))
    return np.array(rows)


# ---------------------------------------------------------------------------------------------
# 7-Scenes


@pytest.fixture(scope="module")
def original_7s(seven_scenes):
    return stats.compute_stats(seven_scenes, num_samples=0)


@pytest.fixture(scope="module")
def dataset_7s(seven_scenes, tmp_path_factory):
    from weakrect.preprocess import preprocess

    out = tmp_path_factory.mktemp("ds7") / "ds"
    preprocess(seven_scenes, out)
    return out


def test_7scenes_original_equals_independent_computation(seven_scenes, original_7s):
    s = original_7s
    ref = _independent_original(seven_scenes)
    assert s["source"] == "raw_gt" and s["num_pairs"] == 14 == len(ref)
    got = np.array([[p["rotation_deg"], p["translation_m"], p["rot_flow_px"], p["trans_flow_px"]] for p in s["pairs"]])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(
        [s["rotation_deg_mean"], s["translation_m_mean"], s["rot_flow_px_mean"], s["trans_flow_px_mean"]],
        ref.mean(axis=0),
        rtol=1e-6,
    )
    # the paper's finding for handheld indoor video
    assert s["rot_flow_px_mean"] > s["trans_flow_px_mean"]
    h = s["histogram"]
    assert len(h["rot_flow"]) == len(h["trans_flow"]) == len(h["bin_edges_px"]) - 1
    assert sum(h["rot_flow"]) == sum(h["trans_flow"]) == 14
    assert list(s["sequences"]) == ["seq-01"] and s["sequences"]["seq-01"]["num_pairs"] == 14


def test_7scenes_sampling_is_seeded_and_close_to_all_pixels(seven_scenes, original_7s):
    a = stats.compute_stats(seven_scenes, num_samples=2000, seed=3)
    b = stats.compute_stats(seven_scenes, num_samples=2000, seed=3)
    assert a["pairs"] == b["pairs"]
    assert all(p["num_points"] == 2000 for p in a["pairs"])
    np.testing.assert_allclose(a["rot_flow_px_mean"], original_7s["rot_flow_px_mean"], rtol=0.03)
    np.testing.assert_allclose(a["trans_flow_px_mean"], original_7s["trans_flow_px_mean"], rtol=0.05)


def test_7scenes_rectified_with_gt_root(seven_scenes, dataset_7s, original_7s):
    import h5py

    from weakrect.dataset.reader import iter_pair_refs
    from weakrect.dataset.shards import read_pair

    s = stats.compute_stats(dataset_7s, gt_root=seven_scenes, num_samples=20000)
    assert s["source"] == "dataset_gt" and s["num_pairs"] > 0
    assert s["rotation_deg_mean"] < 0.5 * original_7s["rotation_deg_mean"]
    assert s["rot_flow_px_mean"] < s["trans_flow_px_mean"]
    # independently: sample the stored image, map back to the source with inv(H0), read the depth there
    K7 = np.loadtxt(seven_scenes / "camera-intrinsics.txt")
    for (path, group), got in zip(list(iter_pair_refs(dataset_7s))[:4], s["pairs"]):
        with h5py.File(path, "r") as f:
            p = read_pair(f, group)
        a, b = p["frame0"].split(".")[0], p["frame1"].split(".")[0]
        T = np.linalg.inv(np.loadtxt(seven_scenes / f"{b}.pose.txt")) @ np.loadtxt(seven_scenes / f"{a}.pose.txt")
        R, t = p["R1"] @ T[:3, :3] @ p["R0"].T, p["R1"] @ T[:3, 3]
        assert got["frame0"] == p["frame0"]
        assert got["rotation_deg"] == pytest.approx(_angle_deg(R), abs=1e-4)
        h, w = p["image0"].shape[:2]
        v, u = np.mgrid[0:h:2, 0:w:2].reshape(2, -1).astype(float)
        src = np.linalg.inv(p["H0"]) @ np.stack([u, v, np.ones_like(u)])
        su, sv = np.rint(src[0] / src[2]).astype(int), np.rint(src[1] / src[2]).astype(int)
        raw = cv2.imread(str(seven_scenes / f"{a}.depth.png"), cv2.IMREAD_UNCHANGED)
        ok = (su >= 0) & (su < raw.shape[1]) & (sv >= 0) & (sv < raw.shape[0])
        u, v, su, sv = u[ok], v[ok], su[ok], sv[ok]
        dz = raw[sv, su].astype(float)
        ok = (dz > 0) & (dz < 65535)
        u, v, su, sv, dz = u[ok], v[ok], su[ok], sv[ok], dz[ok] / 1000.0
        X0 = dz * (np.linalg.inv(K7) @ np.stack([su, sv, np.ones_like(su)]).astype(float))
        z = (p["R0"] @ X0)[2]
        # measured in the stored image, reported in source pixels (stats.json's flow_unit)
        scale = (p["K"][0, 0] / K7[0, 0], p["K"][1, 1] / K7[1, 1])
        rot, trans = _flow_means(p["K"], R, t, u, v, z, scale)
        assert s["flow_unit"] == "source_px"
        assert got["rot_flow_px"] == pytest.approx(rot, rel=0.05, abs=0.2)
        assert got["trans_flow_px"] == pytest.approx(trans, rel=0.05, abs=0.2)


def test_7scenes_dataset_without_gt_uses_matches(dataset_7s):
    s = stats.compute_stats(dataset_7s, max_pairs=3)
    assert s["source"] == "matches" and s["input"] == "dataset"
    assert s["num_pairs"] == 3 and s["translation_m_mean"] is None
    assert all(p["num_points"] >= 20 for p in s["pairs"])
    assert s["rotation_deg_mean"] < 5.0


def test_a_pose_from_a_dozen_inliers_never_rules_a_datasets_means(seven_scenes, tmp_path):
    """The `7scenes` preset's dataset of the excerpt (110 pairs, stored at 320x256): one pair's
    re-estimated pose came from 11 inliers, 133 deg off, its depth parallax 6e14 px, and the table's
    mean parallax read 5.6e12 px. A pose on fewer than MIN_POSE_INLIERS inliers is now skipped and
    counted; the rest measure as before (the ground truth leaves 0.64 deg on these pairs)."""
    from weakrect.preprocess import preprocess
    from weakrect.stats.pairs import MIN_POSE_INLIERS

    out = tmp_path / "ds"
    preprocess(seven_scenes, out, preset="7scenes")
    s = stats.compute_stats(out)
    assert s["num_pairs"] + s["num_skipped"] == len(pairs_of(out)) and s["num_pairs"] >= 100
    assert set(s["skipped"]) <= {"unmatched"} and s["num_skipped"] <= 5
    assert all(p["num_points"] >= MIN_POSE_INLIERS for p in s["pairs"])
    assert max(p["rotation_deg"] for p in s["pairs"]) < 5 and s["rotation_deg_mean"] < 1.0
    assert max(p["depth_parallax_px"] for p in s["pairs"]) < 50 and s["depth_parallax_px_mean"] < 15


def test_the_command_says_a_datasets_reestimated_rotation_is_only_an_estimate(dataset_7s, tmp_path):
    out = CliRunner().invoke(main, ["stats", str(dataset_7s), "--out", str(tmp_path / "o"), "--max-pairs", "3"]).output
    assert "rotation re-estimated from the stored images' own matches (median" in out and "--gt-root" in out


# ---------------------------------------------------------------------------------------------
# Pose formats, on the synthetic sequence (exact poses)


def _copy_7scenes_frames(src: Path, dst: Path, with_gt: bool) -> Path:
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if with_gt or not (p.name.endswith(".pose.txt") or p.name.endswith(".depth.png")):
            shutil.copy(p, dst / p.name)
    return dst


def _stems(d: Path) -> list[str]:
    return sorted(p.name.split(".")[0] for p in d.glob("frame-*.pose.txt"))


def _make_tum(src: Path, dst: Path) -> Path:
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").mkdir()
    rgb, dep, gt = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for k, s in enumerate(_stems(src)):
        ts = 1305031100.0 + 0.5 * k
        shutil.copy(src / f"{s}.color.png", dst / "rgb" / f"{ts:.6f}.png")
        mm = cv2.imread(str(src / f"{s}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.uint32)
        cv2.imwrite(str(dst / "depth" / f"{ts + 0.004:.6f}.png"), (mm * 5).astype(np.uint16))  # scale 5000
        rgb.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        dep.append(f"{ts + 0.004:.6f} depth/{ts + 0.004:.6f}.png")
        T = np.loadtxt(src / f"{s}.pose.txt")
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        gt.append(f"{ts - 0.003:.4f} " + " ".join(f"{x:.12f}" for x in (*T[:3, 3], *q)))
        gt.append(f"{ts + 0.2:.4f} 9 9 9 0 0 0 1")  # a far-off pose that must not be associated
    (dst / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (dst / "depth.txt").write_text("\n".join(dep) + "\n")
    (dst / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    shutil.copy(src / "camera-intrinsics.txt", dst / "cam.txt")
    return dst


def _make_kitti(src: Path, dst: Path) -> Path:
    (dst / "image_2").mkdir(parents=True)
    (dst / "depth").mkdir()
    lines = []
    for k, s in enumerate(_stems(src)):
        shutil.copy(src / f"{s}.color.png", dst / "image_2" / f"{k:06d}.png")
        shutil.copy(src / f"{s}.depth.png", dst / "depth" / f"{k:06d}.png")  # mm: needs --depth-scale 1000
        T = np.loadtxt(src / f"{s}.pose.txt")
        lines.append(" ".join(f"{x:.12e}" for x in T[:3].ravel()))
    (dst / "poses.txt").write_text("\n".join(lines) + "\n")
    K = np.loadtxt(src / "camera-intrinsics.txt")
    P = np.hstack([K, np.zeros((3, 1))])
    (dst / "calib.txt").write_text(
        "P0: " + " ".join(map(str, P.ravel())) + "\nP2: " + " ".join(map(str, P.ravel())) + "\n"
    )
    return dst


def _key(s):
    return [
        (
            round(p["rotation_deg"], 9),
            round(p["translation_m"], 9),
            round(p["rot_flow_px"], 6),
            round(p["trans_flow_px"], 6),
        )
        for p in s["pairs"]
    ]


def test_raw_gt_tum_and_kitti_layouts_agree(small_synthetic, tmp_path):
    src = small_synthetic["dir"]
    base = stats.compute_stats(src, every=1, num_samples=500)
    assert base["source"] == "raw_gt" and base["num_pairs"] == 5
    poses = small_synthetic["poses"]
    R_gt = (np.linalg.inv(poses[10]) @ poses[0])[:3, :3]
    assert base["pairs"][0]["rotation_deg"] == pytest.approx(_angle_deg(R_gt), abs=1e-5)

    tum = _make_tum(src, tmp_path / "tum" / "fr1_room")
    s_tum = stats.compute_stats(tmp_path / "tum", every=1, num_samples=500)
    assert list(s_tum["sequences"]) == ["fr1_room/rgb"]  # the frame folder, as preprocess names it
    assert groundtruth.load_gt_sequence(tum, "x").layout == "tum"
    assert _key(s_tum) == _key(base)

    _make_kitti(src, tmp_path / "kitti" / "00")
    s_k = stats.compute_stats(tmp_path / "kitti", every=1, num_samples=500, depth_scale=1000)
    assert s_k["pairs"][0]["sequence"] == "00/image_2" and s_k["pairs"][0]["frame0"] == "000000.png"
    assert _key(s_k) == _key(base)


def test_tum_parsing(tmp_path):
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    x, y, z, w = q.as_quat()
    (tmp_path / "groundtruth.txt").write_text(f"# comment\n1.0 1 2 3 {x} {y} {z} {w}\n2.0 0 0 0 0 0 0 1\n")
    ts, T = groundtruth.read_tum_trajectory(tmp_path / "groundtruth.txt")
    np.testing.assert_allclose(ts, [1.0, 2.0])
    np.testing.assert_allclose(T[0, :3, :3], q.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[1], np.eye(4))
    np.testing.assert_array_equal(groundtruth.associate(np.array([0.99, 1.5, 2.015, 3.0]), ts), [0, -1, 1, -1])
    (tmp_path / "bad.txt").write_text("1.0 1 2 3\n")
    with pytest.raises(InputError):
        groundtruth.read_tum_trajectory(tmp_path / "bad.txt")


def test_kitti_parsing(tmp_path):
    rows = np.arange(24, dtype=float).reshape(2, 12)
    (tmp_path / "poses.txt").write_text("\n".join(" ".join(map(str, r)) for r in rows) + "\n")
    T = groundtruth.read_kitti_poses(tmp_path / "poses.txt")
    assert T.shape == (2, 4, 4)
    np.testing.assert_array_equal(T[1, :3, :4], rows[1].reshape(3, 4))
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1]] * 2)
    (tmp_path / "bad.txt").write_text("1 2 3 4 5 6 7 8 9 10 11\n")
    with pytest.raises(InputError):
        groundtruth.read_kitti_poses(tmp_path / "bad.txt")
    (tmp_path / "calib.txt").write_text("P0: 1 0 2 0 0 3 4 0 0 0 1 0\nP2: 7 0 5 1 0 7 6 2 0 0 1 3\n")
    np.testing.assert_array_equal(
        groundtruth.read_kitti_calib(tmp_path / "calib.txt"), [[7, 0, 5], [0, 7, 6], [0, 0, 1]]
    )


def test_raw_without_gt_uses_matches(small_synthetic, tmp_path):
    d = _copy_7scenes_frames(small_synthetic["dir"], tmp_path / "room", with_gt=False)
    s = stats.compute_stats(d, every=1, max_pairs=2)
    assert s["source"] == "matches" and s["input"] == "raw" and s["num_pairs"] == 2
    assert s["translation_m_mean"] is None
    gt = stats.compute_stats(small_synthetic["dir"], every=1)
    for got, ref in zip(s["pairs"], gt["pairs"]):
        assert got["rotation_deg"] == pytest.approx(ref["rotation_deg"], abs=0.3)


def test_a_root_of_sequences_with_and_without_ground_truth_is_refused(small_synthetic, tmp_path):
    """One run measures one source; it used to measure the ground-truth sequences and drop the rest
    without a word."""
    root = tmp_path / "root"
    _copy_7scenes_frames(small_synthetic["dir"], root / "with", with_gt=True)
    _copy_7scenes_frames(small_synthetic["dir"], root / "phone" / "walk", with_gt=False)
    with pytest.raises(InputError, match=r"1 sequence\(s\) have ground truth and 1 do not \(phone/walk\)"):
        stats.compute_stats(root, every=1)
    assert stats.compute_stats(root / "phone", every=1)["source"] == "matches"
    assert stats.compute_stats(root / "with", every=1)["source"] == "raw_gt"


def test_raw_video_without_gt_uses_matches(small_synthetic, tmp_path):
    """A video (as ``preprocess`` reads it, intrinsics in ``<stem>.cam.txt``) is measured as its
    frames are, pairs named by frame index; ``weakrect experiment --frames`` on a video needs it."""
    src = small_synthetic["dir"]
    frames = sorted(src.glob("frame-*.color.png"))
    (tmp_path / "v").mkdir()
    video = tmp_path / "v" / "walk.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30, (320, 240))
    for f in frames:
        writer.write(cv2.imread(str(f)))
    writer.release()
    shutil.copy(src / "camera-intrinsics.txt", tmp_path / "v" / "walk.cam.txt")
    s = stats.compute_stats(tmp_path / "v", every=1)
    assert s["source"] == "matches" and s["input"] == "raw" and s["num_pairs"] == len(frames) - 1
    assert [(p["frame0"], p["frame1"]) for p in s["pairs"][:2]] == [("000000", "000001"), ("000001", "000002")]
    gt = stats.compute_stats(src, every=1)
    for got, ref in zip(s["pairs"], gt["pairs"]):
        assert got["rotation_deg"] == pytest.approx(ref["rotation_deg"], abs=0.3)
    assert stats.compute_stats(tmp_path / "v", every=2)["num_pairs"] == (len(frames) + 1) // 2 - 1


def test_gt_flow_definitions_pure_rotation_and_translation():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pts = np.array([[100.0, 50.0], [320, 240], [600, 400]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.03]))[0]
    rot, trans, _ = measure.gt_flows(K, R, np.zeros(3), pts, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(trans, 0, atol=1e-9)
    rot, trans, _ = measure.gt_flows(K, np.eye(3), np.array([0.1, 0, 0]), pts, np.array([1.0, 2.0, 4.0]))
    np.testing.assert_allclose(rot, 0, atol=1e-12)
    np.testing.assert_allclose(trans[:, 0], 500 * 0.1 / np.array([1, 2, 4]))


def test_depth_parallax_is_the_flow_no_single_depth_explains():
    """``constant_depth_residual``: zero for a scene at one depth (any rotation and translation) and for
    a pair that only turns; for points at two depths, what the best single depth leaves of their
    translational flow; and the same whatever unit the translation is in."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [640, 480], (400, 2))
    R = cv2.Rodrigues(np.array([0.01, -0.03, 0.005]))[0]
    t = np.array([0.08, -0.02, 0.05])
    _, trans, _ = measure.gt_flows(K, R, t, pts, np.full(len(pts), 2.5))
    assert np.abs(trans).mean() > 5  # a real translational flow, all of it explained by one depth
    assert np.abs(measure.constant_depth_residual(K, R, t, pts, trans)).max() < 1e-3
    _, turn, _ = measure.gt_flows(K, R, np.zeros(3), pts, rng.uniform(1, 5, len(pts)))
    np.testing.assert_allclose(measure.constant_depth_residual(K, R, np.zeros(3), pts, turn), 0, atol=1e-9)
    # sideways motion, half the points at 1 m and half at 2 m: flows of 50 and 25 px along x; the best
    # single depth gives every point 37.5 px (first order), leaving 12.5 px each
    sideways = np.array([0.1, 0.0, 0.0])
    depth = np.where(np.arange(len(pts)) % 2 == 0, 1.0, 2.0)
    _, trans, _ = measure.gt_flows(K, np.eye(3), sideways, pts, depth)
    left = measure.constant_depth_residual(K, np.eye(3), sideways, pts, trans)
    assert np.linalg.norm(left, axis=1).mean() == pytest.approx(12.5, rel=1e-6)
    unit = measure.constant_depth_residual(K, np.eye(3), sideways * 7.0, pts, trans)  # t in other units
    np.testing.assert_allclose(unit, left, atol=1e-6)
    # a constant depth explains a smooth part of a real depth map's flow, never more than all of it
    _, trans, _ = measure.gt_flows(K, R, t, pts, rng.uniform(1, 5, len(pts)))
    left = np.linalg.norm(measure.constant_depth_residual(K, R, t, pts, trans), axis=1).mean()
    assert 0.1 * np.linalg.norm(trans, axis=1).mean() < left < np.linalg.norm(trans, axis=1).mean()


# ---------------------------------------------------------------------------------------------
# The command and its figure


def test_cli_writes_json_figure_and_compares(small_synthetic, tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["stats", str(small_synthetic["dir"]), "--out", str(tmp_path / "a"), "--every", "1"])
    assert r.exit_code == 0, r.output
    assert "raw_gt" in r.output and "rot flow px" in r.output and "depth parallax px" in r.output
    s = json.loads((tmp_path / "a" / "stats.json").read_text())
    for key in (
        "source",
        "num_pairs",
        "rotation_deg_mean",
        "translation_m_mean",
        "rot_flow_px_mean",
        "trans_flow_px_mean",
        "depth_parallax_px_mean",
        "histogram",
        "sequences",
    ):
        assert key in s
    assert 0 < s["depth_parallax_px_mean"] < s["trans_flow_px_mean"]
    png = cv2.imread(str(tmp_path / "a" / "stats.png"))
    assert png is not None and png.shape[:2] == (500, 800)

    r = runner.invoke(
        main,
        [
            "stats",
            str(small_synthetic["dir"]),
            "--out",
            str(tmp_path / "b"),
            "--every",
            "2",
            "--compare",
            str(tmp_path / "a" / "stats.json"),
            "--label",
            "every 2",
            "--bins",
            "5",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "compare (raw_gt)" in r.output
    s2 = json.loads((tmp_path / "b" / "stats.json").read_text())
    assert s2["label"] == "every 2" and len(s2["histogram"]["bin_edges_px"]) == 6
    png = cv2.imread(str(tmp_path / "b" / "stats.png"))
    assert png.shape[:2] == (500, 800)


def test_cli_errors(tmp_path, small_synthetic):
    runner = CliRunner()
    r = runner.invoke(main, ["stats", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(
        main, ["stats", str(small_synthetic["dir"]), "--out", str(tmp_path / "o"), "--gt-root", str(tmp_path)]
    )
    assert r.exit_code == 2 and "--gt-root" in r.output
    (tmp_path / "junk.json").write_text("{}")
    r = runner.invoke(
        main,
        ["stats", str(small_synthetic["dir"]), "--out", str(tmp_path / "o"), "--compare", str(tmp_path / "junk.json")],
    )
    assert r.exit_code == 2 and "--compare" in r.output
    (tmp_path / "file.png").write_bytes(b"")
    for bad in (["--max-flow", "-5"], ["--depth-scale", "0"], ["--every", "0"], ["--out", str(tmp_path / "file.png")]):
        args = ["stats", str(small_synthetic["dir"]), "--out", str(tmp_path / "o"), *bad]
        r = runner.invoke(main, args)
        assert r.exit_code == 2 and "Invalid value" in r.output, bad
    with pytest.raises(InputError, match="--depth-scale and --max-flow must be > 0"):
        stats.compute_stats(small_synthetic["dir"], depth_scale=0.0)


def test_dataset_gt_on_synthetic(small_synthetic, tmp_path):
    from weakrect.preprocess import PreprocessConfig, preprocess

    ds = tmp_path / "ds"
    preprocess(small_synthetic["dir"], ds, PreprocessConfig.from_dict({"sampling": {"every": 1}}))
    r = CliRunner().invoke(
        main, ["stats", str(ds), "--gt-root", str(small_synthetic["dir"]), "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "o" / "stats.json").read_text())
    assert s["source"] == "dataset_gt" and s["num_pairs"] > 0 and s["translation_m_mean"] > 0
    raw = stats.compute_stats(small_synthetic["dir"], every=1)
    assert s["rotation_deg_mean"] < 0.25 * raw["rotation_deg_mean"]
    poses = small_synthetic["poses"]
    import h5py

    from weakrect.dataset.reader import iter_pair_refs
    from weakrect.dataset.shards import read_pair

    for (path, group), got in zip(iter_pair_refs(ds), s["pairs"]):
        with h5py.File(path, "r") as f:
            p = read_pair(f, group)
        i, j = (int(p[k].split("-")[1].split(".")[0]) for k in ("frame0", "frame1"))
        T = np.linalg.inv(poses[j]) @ poses[i]
        assert got["rotation_deg"] == pytest.approx(_angle_deg(p["R1"] @ T[:3, :3] @ p["R0"].T), abs=1e-6)
        assert got["translation_m"] == pytest.approx(np.linalg.norm(T[:3, 3]), abs=1e-9)
    # a root above the sequence finds it by name
    s2 = stats.compute_stats(ds, gt_root=small_synthetic["dir"].parent, max_pairs=1)
    assert s2["pairs"][0] == s["pairs"][0]
