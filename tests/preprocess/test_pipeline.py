"""End-to-end preprocess: accuracy on exact ground truth, the CLI, errors, determinism, 7-Scenes."""

import json
import shutil

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import gt_relative

from weakrect import geometry
from weakrect.cli import main
from weakrect.dataset import reader, shards
from weakrect.preprocess import PreprocessConfig, preprocess


def residual_rotations_deg(dataset, raw_dir):
    """Angle of R1 @ R_gt @ R0.T over the stored pairs: the ground-truth rotation left after rectification."""
    out = []
    for path, group in reader.iter_pair_refs(dataset):
        with h5py.File(path, "r") as f:
            p = shards.read_pair(f, group)
        R_gt, _ = gt_relative(raw_dir, p["frame0"], p["frame1"])
        out.append(geometry.rotation_angle_deg(p["R1"] @ R_gt @ p["R0"].T))
    return np.array(out)


@pytest.fixture(scope="module")
def synthetic_run(synthetic_keys, tmp_path_factory):
    out = tmp_path_factory.mktemp("prep") / "ds"
    config = PreprocessConfig.from_dict({"sampling": {"every": 1}})
    manifest = preprocess(synthetic_keys["dir"], out, config, jobs=2)
    return out, manifest


def test_accuracy_on_exact_ground_truth(synthetic_run, synthetic_keys):
    out, manifest = synthetic_run
    totals = manifest["totals"]
    assert totals["candidate_pairs"] == 65  # 12 key frames, k = 10
    assert totals["kept_pairs"] >= 0.7 * totals["candidate_pairs"]
    residual = residual_rotations_deg(out, synthetic_keys["dir"])
    assert len(residual) == totals["kept_pairs"]
    assert residual.mean() <= 0.05
    # the rotation before rectification was real: about 2.3 deg per key-frame step
    R_gt, _ = gt_relative(synthetic_keys["dir"], "frame-000000.color.png", "frame-000010.color.png")
    assert geometry.rotation_angle_deg(R_gt) > 1.0


def test_no_rectify_stores_the_same_pairs_unrotated(synthetic_run, synthetic_keys, tmp_path):
    """The raw baseline: the rectified run's pairs and estimates, with R0 = R1 = I and the frames
    cropped and resized alike, so the two datasets differ only in the rectification."""
    rectified, manifest = synthetic_run
    raw = tmp_path / "raw"
    raw_manifest = preprocess(
        synthetic_keys["dir"],
        raw,
        PreprocessConfig.from_dict({"sampling": {"every": 1}, "rectify": {"rectify": False}}),
        jobs=2,
    )
    assert raw_manifest["config"]["rectify"]["rectify"] is False
    assert raw_manifest["totals"] == manifest["totals"] and raw_manifest["fingerprint"] != manifest["fingerprint"]

    def pairs(dataset):
        out = {}
        for path, group in reader.iter_pair_refs(dataset):
            with h5py.File(path, "r") as f:
                p = shards.read_pair(f, group)
            out[(p["frame0"], p["frame1"])] = p
        return out

    a, b = pairs(rectified), pairs(raw)
    assert a.keys() == b.keys() and len(a) == manifest["num_pairs"]
    for key, p in b.items():
        R_gt, _ = gt_relative(synthetic_keys["dir"], *key)
        np.testing.assert_array_equal(p["R0"], np.eye(3))
        np.testing.assert_array_equal(p["R1"], np.eye(3))
        np.testing.assert_allclose(p["R"], a[key]["R"], atol=1e-12)  # the same estimate
        assert p["image0"].shape == a[key]["image0"].shape
        # the stored cameras keep the pair's whole rotation; the stored map is a crop and a resize
        assert abs(geometry.rotation_angle_deg(p["R1"] @ R_gt @ p["R0"].T) - geometry.rotation_angle_deg(R_gt)) < 1e-9
        H = p["H0"] / p["H0"][2, 2]
        np.testing.assert_allclose(H[2], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose([H[0, 1], H[1, 0]], 0, atol=1e-12)
        np.testing.assert_allclose(p["K"], H @ p["K_source"], rtol=1e-9)
        assert p["crop_fraction"] > 0.97  # the whole frame but the one-pixel border


def test_output_follows_the_schema(synthetic_run):
    out, manifest = synthetic_run
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["format"] == "weakrect-pairs" and isinstance(on_disk["version"], int)
    assert on_disk["config"]["sampling"]["every"] == 1 and on_disk["config"]["rectify"]["width"] == 320
    assert sum(s["num_pairs"] for s in on_disk["shards"]) == on_disk["num_pairs"]
    seq = on_disk["sequences"][0]
    assert seq["candidate_pairs"] == seq["kept_pairs"] + sum(seq["rejected"].values())
    path, group = next(reader.iter_pair_refs(out))
    with h5py.File(path, "r") as f:
        g = f[group]
        assert (
            g["image0"].dtype == np.uint8 and g["image0"].shape == (256, 320, 3) and g["image1"].shape == (256, 320, 3)
        )
        assert g["image0"].chunks == (256, 320, 3)
        for name, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,)), ("R0", (3, 3)), ("R1", (3, 3))):
            assert g[name].dtype == np.float64 and g[name].shape == shape
        assert isinstance(g.attrs["sequence"], str) and g.attrs["frame0"].endswith(".color.png")
        assert int(g.attrs["num_inliers"]) >= 60
        np.testing.assert_allclose(np.linalg.norm(g["t"][()]), 1.0, atol=1e-9)
        np.testing.assert_allclose(g["R1"][()] @ g["R"][()] @ g["R0"][()].T, np.eye(3), atol=1e-9)
    assert not list(out.rglob("*.partial"))


def test_cli_end_to_end_and_determinism(small_synthetic, tmp_path):
    runner = CliRunner()
    args = [
        str(small_synthetic["dir"]),
        "--every",
        "1",
        "--size",
        "160x128",
        "--min-matches",
        "40",
        "--min-inliers",
        "30",
    ]
    r1 = runner.invoke(main, ["preprocess", args[0], str(tmp_path / "a"), *args[1:], "-q", "--jobs", "1"])
    assert r1.exit_code == 0, r1.output
    assert "total" in r1.output and "kept" in r1.output
    r2 = runner.invoke(main, ["preprocess", args[0], str(tmp_path / "b"), *args[1:], "-q", "--jobs", "2"])
    assert r2.exit_code == 0, r2.output
    a = [_pair(p, g) for p, g in reader.iter_pair_refs(tmp_path / "a")]
    b = [_pair(p, g) for p, g in reader.iter_pair_refs(tmp_path / "b")]
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert (x["frame0"], x["frame1"]) == (y["frame0"], y["frame1"])
        for key in ("image0", "image1", "K", "R", "t", "R0", "R1"):
            np.testing.assert_array_equal(x[key], y[key])


def _pair(path, group):
    with h5py.File(path, "r") as f:
        return shards.read_pair(f, group)


def test_missing_intrinsics_exit_code_2_and_nothing_written(small_synthetic, tmp_path):
    raw = tmp_path / "raw"
    for name in ("s1", "nested/s2"):
        shutil.copytree(small_synthetic["dir"], raw / name)
        (raw / name / "camera-intrinsics.txt").unlink()
    result = CliRunner().invoke(main, ["preprocess", str(raw), str(tmp_path / "out")])
    assert result.exit_code == 2
    assert str(raw / "s1") in result.output and str(raw / "nested" / "s2") in result.output
    assert "--intrinsics" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


def test_bad_options_are_usage_errors(small_synthetic, tmp_path):
    r = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "o"), "--size", "abc"])
    assert r.exit_code == 2 and "--size" in r.output
    r = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "o"), "--ratio", "1.5"])
    assert r.exit_code == 2 and "ratio" in r.output
    r = CliRunner().invoke(main, ["preprocess", str(tmp_path / "nope"), str(tmp_path / "o")])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_seven_scenes_end_to_end(seven_scenes, tmp_path):
    manifest = preprocess(seven_scenes, tmp_path / "ds", jobs=2)
    assert manifest["num_pairs"] >= 10
    residual = residual_rotations_deg(tmp_path / "ds", seven_scenes)
    # the data's README: colour-image rotations agree with its depth-camera poses to about 1 deg; 1.5 deg median
    assert np.median(residual) <= 1.5


@pytest.mark.parametrize("ransac", ["colmap", "opencv"])
def test_a_second_ransac_flags_a_pair_whose_matches_leave_the_rotation_loose(seven_scenes, ransac):
    """7-Scenes frames 70 and 80: about 100 matches on a narrow, blurred view, where one LO-RANSAC
    lands 0.4 to 7 deg from the ground truth depending on its seed, each pose about as well supported.
    The second opinion (``pose.second_opinion``, a RANSAC from another seed) makes most of those pairs
    ambiguous (rejected here; the graph settles them otherwise), and leaves a well-conditioned pair
    (frames 20 and 30) as it was, seed for seed."""
    import cv2

    from weakrect.preprocess import matching, pair

    K = np.loadtxt(seven_scenes / "camera-intrinsics.txt")
    on = PreprocessConfig.from_dict({"pose": {"ransac": ransac}})
    off = PreprocessConfig.from_dict({"pose": {"second_opinion": False, "ransac": ransac}})
    feats = {
        i: matching.extract_features(
            cv2.imread(str(seven_scenes / f"frame-{i:06d}.color.jpg"), cv2.IMREAD_GRAYSCALE), on.matching
        )
        for i in (20, 30, 70, 80)
    }

    def errors(i, j, cfg):
        R_gt, _ = gt_relative(seven_scenes, f"frame-{i:06d}.color.jpg", f"frame-{j:06d}.color.jpg")
        views = [pair.two_view(feats[i], feats[j], K, None, (640, 480), cfg, seed=s) for s in range(16)]
        return [None if v.reason else geometry.rotation_angle_deg(v.R @ R_gt.T) for v in views]

    loose_off, loose_on = errors(70, 80, off), errors(70, 80, on)
    far_off = sum(e is not None and e > 2 for e in loose_off)
    far_on = sum(e is not None and e > 2 for e in loose_on)
    assert sum(e is not None for e in loose_off) >= 14 and far_off >= 6  # one RANSAC: kept, often far off
    assert sum(e is not None for e in loose_on) <= 8 and far_on <= far_off // 2
    firm_off, firm_on = errors(20, 30, off), errors(20, 30, on)
    assert None not in firm_on and firm_on == firm_off and max(firm_on) < 0.5


def test_matches_crowded_into_a_patch_of_the_view_make_the_pose_ambiguous(seven_scenes):
    """7-Scenes frames 55 and 70 at the 7scenes preset: 95 inliers, all in a tenth of the frame, and
    a pose 8.9 deg from the ground truth that no rival contradicts (the rotation trades off against the
    translation when the matches cover so little of the view). The coverage check rejects it as
    ambiguous; a pair of the same frames 10 apart, its matches spread over the view, is kept."""
    import cv2

    from weakrect.preprocess import matching, pair
    from weakrect.preprocess.sampling import pair_seed

    K = np.loadtxt(seven_scenes / "camera-intrinsics.txt")
    preset = {"sampling": {"every": 5}, "matching": {"gms_threshold": 5.0}}
    on = PreprocessConfig.from_dict(preset)
    off = PreprocessConfig.from_dict({**preset, "filter": {"min_inlier_coverage": 0.0}})
    names = {i: f"frame-{i:06d}.color.jpg" for i in (55, 65, 70)}
    feats = {
        i: matching.extract_features(cv2.imread(str(seven_scenes / n), cv2.IMREAD_GRAYSCALE), on.matching)
        for i, n in names.items()
    }

    def view(i, j, cfg):
        v = pair.two_view(feats[i], feats[j], K, None, (640, 480), cfg, pair_seed("seq-01", names[i], names[j]))
        R_gt, _ = gt_relative(seven_scenes, names[i], names[j])
        return v, geometry.rotation_angle_deg(v.R @ R_gt.T)

    loose, err = view(55, 70, off)
    assert loose.reason is None and err > 5 and loose.coverage < 0.15  # kept without the check, far off
    assert view(55, 70, on)[0].reason == "degenerate"
    firm, err = view(55, 65, on)
    assert firm.reason is None and err < 1.5 and firm.coverage > 0.3
    assert geometry.hull_coverage(np.array([[0, 0], [320, 0], [320, 240], [0, 240], [100, 100.0]]), (640, 480)) == 0.25
