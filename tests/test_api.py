"""The Python API (weakrect.api): estimate_relative_pose against exact synthetic geometry and real
7-Scenes frames, open_dataset against the dataset reader, PairDataset in a DataLoader with workers,
and a light ``import weakrect``."""

from __future__ import annotations

import multiprocessing
import pickle
import shutil
import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest
from conftest import gt_relative

import weakrect
from weakrect.dataset import shards
from weakrect.dataset.manifest import load_manifest
from weakrect.dataset.reader import iter_pair_refs, list_pairs, walk_pairs
from weakrect.errors import ConfigError, DatasetError, InputError
from weakrect.geometry import rotation_angle_deg, so3_exp
from weakrect.io.frames import read_frame_strict
from weakrect.io.intrinsics import load_intrinsics_file
from weakrect.preprocess import PreprocessConfig
from weakrect.preprocess.driver import preprocess
from weakrect.preprocess.matching import MatchingConfig, extract_features, match_pair
from weakrect.preprocess.pose import PoseConfig, estimate_pose

K_SYN = np.array([[520.0, 0.0, 319.5], [0.0, 515.0, 239.5], [0.0, 0.0, 1.0]])
STORED = (64, 48)  # (width, height) of the test dataset's images


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def two_view(seed: int, n: int = 300) -> dict:
    """Random 3-D points 3-8 m in front of camera 0 seen by camera 1 at ``X1 = R X0 + t`` (R of
    2-10 deg about a random axis, |t| = 0.3 m in a random direction); exact pixels in both."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = so3_exp(axis / np.linalg.norm(axis) * np.radians(rng.uniform(2.0, 10.0)))
    t = rng.normal(size=3)
    t *= 0.3 / np.linalg.norm(t)
    X0 = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)])
    X1 = X0 @ R.T + t
    assert np.all(X1[:, 2] > 0.5)
    return {"R": R, "t": t, "X0": X0, "p0": _project(X0, K_SYN), "p1": _project(X1, K_SYN), "rng": rng}


# --- import weakrect -----------------------------------------------------------------------------


def _fresh_python(code: str) -> None:
    """Run ``code`` in a fresh interpreter (nothing imported yet); its assertions must hold."""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_import_weakrect_is_light_and_lists_the_api():
    code = (
        "import sys, weakrect\n"
        "assert 'h5py' not in sys.modules and 'cv2' not in sys.modules, 'eager imports'\n"
        "weakrect.open_dataset, weakrect.estimate_relative_pose, weakrect.WeakrectDataset\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "weakrect.PairDataset\n"
        "assert 'torch' in sys.modules\n"
    )
    _fresh_python(code)
    api = {"estimate_relative_pose", "open_dataset", "PairDataset", "RelativePose", "WeakrectDataset"}
    assert api <= set(weakrect.__all__) and api <= set(dir(weakrect))
    assert weakrect.PairDataset is __import__("weakrect.train.data", fromlist=["PairDataset"]).PairDataset
    with pytest.raises(AttributeError):
        weakrect.no_such_function  # noqa: B018


def test_a_preprocess_worker_imports_neither_scipy_nor_torch():
    # each worker process pays its imports before its first task (scipy's sparse graphs were 0.3 s)
    _fresh_python(
        "import sys\n"
        "from weakrect.preprocess.worker import run_task\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'torch', 'matplotlib'})\n"
        "assert not heavy, heavy\n"
    )


# --- estimate_relative_pose ------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_exact_correspondences_give_the_true_pose(seed):
    s = two_view(seed)
    pose = weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN)
    assert isinstance(pose, weakrect.RelativePose)
    assert pose.R.shape == (3, 3) and pose.t.shape == (3,) and pose.inlier_mask.shape == (300,)
    assert rotation_angle_deg(pose.R @ s["R"].T) < 0.01
    assert _angle_deg(pose.t, s["t"]) < 0.01  # X1 = R X0 + t: t itself, not -R.T t
    assert np.linalg.norm(pose.t) == pytest.approx(1.0, abs=1e-9)
    assert pose.inlier_mask.dtype == bool and pose.num_inliers == 300
    # the pipeline's own pose stage with its defaults: the same numbers
    stage = estimate_pose(s["p0"], s["p1"], K_SYN, (640, 480), PoseConfig())
    assert np.array_equal(stage.R, pose.R) and np.array_equal(stage.t, pose.t)
    # what cv2.recoverPose returns (CONVENTIONS.md)
    E, _ = cv2.findEssentialMat(s["p0"], s["p1"], K_SYN, cv2.RANSAC, 0.999, 1.0)
    _, Rc, tc, _ = cv2.recoverPose(E, s["p0"], s["p1"], K_SYN)
    assert rotation_angle_deg(Rc @ pose.R.T) < 0.01 and _angle_deg(tc.ravel(), pose.t) < 0.01


def test_noise_and_outliers_are_flagged():
    s = two_view(4, n=400)
    rng = s["rng"]
    p0 = s["p0"] + rng.normal(0, 0.3, s["p0"].shape)
    p1 = s["p1"] + rng.normal(0, 0.3, s["p1"].shape)
    outlier = np.zeros(len(p0), dtype=bool)
    outlier[rng.choice(len(p0), 100, replace=False)] = True
    p1[outlier] = rng.uniform((0, 0), (640, 480), (100, 2))  # anywhere in the image
    pose = weakrect.estimate_relative_pose(p0, p1, K_SYN)
    assert rotation_angle_deg(pose.R @ s["R"].T) < 0.1
    assert _angle_deg(pose.t, s["t"]) < 2.0
    # a random point lies within 1 px of its epipolar line now and then; a true match within 1 px
    # Sampson error at 0.3 px noise almost always
    assert np.mean(pose.inlier_mask[outlier]) < 0.05
    assert np.mean(pose.inlier_mask[~outlier]) > 0.95
    assert pose.num_inliers == int(pose.inlier_mask.sum())


def test_distorted_points_are_undistorted_first():
    s = two_view(5)
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    d0 = cv2.projectPoints(s["X0"], np.zeros(3), np.zeros(3), K_SYN, dist)[0].reshape(-1, 2)
    d1 = cv2.projectPoints(s["X0"], cv2.Rodrigues(s["R"])[0], s["t"], K_SYN, dist)[0].reshape(-1, 2)  # camera 1
    pose = weakrect.estimate_relative_pose(d0, d1, K_SYN, distortion=dist)
    assert rotation_angle_deg(pose.R @ s["R"].T) < 0.01 and _angle_deg(pose.t, s["t"]) < 0.05
    assert pose.inlier_mask.shape == (300,) and pose.num_inliers >= 295
    # the CLI's string form ("k1,k2,p1,p2,k3") gives the same pose
    as_text = weakrect.estimate_relative_pose(d0, d1, K_SYN, distortion=",".join(map(str, dist)))
    assert np.array_equal(as_text.R, pose.R) and np.array_equal(as_text.inlier_mask, pose.inlier_mask)
    # ignoring the distortion is visibly worse
    wrong = weakrect.estimate_relative_pose(d0, d1, K_SYN)
    assert wrong is None or rotation_angle_deg(wrong.R @ s["R"].T) > 0.05 or wrong.num_inliers < 280


def test_settings_override_the_defaults_strictly():
    s = two_view(6)
    unrefined = weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN, refine=False, ransac_max_points=0)
    assert rotation_angle_deg(unrefined.R @ s["R"].T) < 0.01
    same = weakrect.estimate_relative_pose(
        s["p0"], s["p1"], K_SYN, config=PoseConfig(refine=False, ransac_max_points=0)
    )
    assert np.array_equal(same.R, unrefined.R)
    # image_size only describes the camera to COLMAP
    sized = weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN, (640, 480))
    default = weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN)
    assert np.array_equal(sized.R, default.R) and np.array_equal(sized.t, default.t)
    with pytest.raises(ConfigError, match="unknown"):
        weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN, max_error=1.0)
    with pytest.raises(ConfigError, match="max-error-px"):
        weakrect.estimate_relative_pose(s["p0"], s["p1"], K_SYN, max_error_px=-1.0)


def test_bad_input_is_an_input_error_and_too_few_points_none():
    s = two_view(7)
    p0, p1 = s["p0"], s["p1"]
    with pytest.raises(InputError, match="N, 2"):
        weakrect.estimate_relative_pose(p0.T, p1.T, K_SYN)
    with pytest.raises(InputError, match="one to one"):
        weakrect.estimate_relative_pose(p0, p1[:-1], K_SYN)
    bad = p0.copy()
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        weakrect.estimate_relative_pose(bad, p1, K_SYN)
    with pytest.raises(InputError, match="intrinsics"):
        weakrect.estimate_relative_pose(p0, p1, K_SYN[:2])
    with pytest.raises(InputError, match="distortion"):
        weakrect.estimate_relative_pose(p0, p1, K_SYN, distortion=[0.1, 0.2, 0.3])
    for odd in ("0.1,zero,0,0", {"k1": 0.1}, [[0.1, 0.2], [0.3]]):  # typed errors, never numpy's ValueError
        with pytest.raises(InputError, match="distortion"):
            weakrect.estimate_relative_pose(p0, p1, K_SYN, distortion=odd)
    assert weakrect.estimate_relative_pose(p0[:4], p1[:4], K_SYN) is None


# Two 7-Scenes pairs 20 frames apart with 12 cm and 6 cm of baseline and 2.1 and 2.8 deg of rotation.
# Over ten RANSAC seeds, the rotation differs from the ground truth by 0.22 deg (30-50) and
# 0.52-0.53 deg (15-35); other well-conditioned pairs of seq-01 (>= 100 matches, >= 5 cm) measured
# 0.16-0.56 deg. The ground truth is KinectFusion's pose of the depth camera, which is neither
# exact nor the colour camera's (7-Scenes does not register the two), so 1 deg bounds that error with
# margin while still failing an identity estimate (a rotation error of the whole 2.1 / 2.8 deg) and
# any swapped or transposed convention. The translation direction (13-15 deg off for the 6 cm pair,
# 4.5 deg for the other) is checked only for its sign and frame: a t in the wrong convention is
# far more than 20 deg away.
SEVEN_SCENES_PAIRS = [(30, 50), (15, 35)]


@pytest.mark.parametrize(("i", "j"), SEVEN_SCENES_PAIRS)
def test_seven_scenes_rotation_agrees_with_ground_truth(seven_scenes, i, j):
    names = [f"frame-{k:06d}.color.jpg" for k in (i, j)]
    K = load_intrinsics_file(seven_scenes / "camera-intrinsics.txt")
    config = MatchingConfig()
    f0, f1 = (
        extract_features(cv2.cvtColor(read_frame_strict(seven_scenes / n), cv2.COLOR_RGB2GRAY), config) for n in names
    )
    m = match_pair(f0, f1, config)
    assert len(m) >= 100
    pose = weakrect.estimate_relative_pose(f0.points[m[:, 0]], f1.points[m[:, 1]], K, f0.image_size)
    R_gt, t_gt = gt_relative(seven_scenes, *names)
    error = rotation_angle_deg(pose.R @ R_gt.T)
    assert error < 1.0 and error < 0.5 * rotation_angle_deg(R_gt)
    assert _angle_deg(pose.t, t_gt) < 20.0
    assert pose.num_inliers > 0.8 * len(m)


# --- open_dataset ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(small_synthetic, tmp_path_factory):
    """8 pairs in 3 shards: 6 rendered key frames, each paired with the next two, 2 anchors a unit."""
    out = tmp_path_factory.mktemp("api") / "ds"
    config = PreprocessConfig.from_dict(
        {
            "sampling": {"every": 1, "k": 2, "unit_size": 2},
            "rectify": {"width": STORED[0], "height": STORED[1]},
            "filter": {"min_matches": 40, "min_inliers": 30},  # 320x240 renders
        }
    )
    manifest = preprocess(small_synthetic["dir"], out, config, jobs=1)
    assert manifest["num_pairs"] >= 6 and sum(s["num_pairs"] > 0 for s in manifest["shards"]) >= 2
    return out


def test_open_dataset_reads_what_the_reader_reads(dataset, small_synthetic):
    ds = weakrect.open_dataset(dataset)
    assert isinstance(ds, weakrect.WeakrectDataset)
    assert ds.manifest == load_manifest(dataset) and ds.path == dataset
    assert len(ds) == ds.manifest["num_pairs"] and ds.refs == list_pairs([dataset])
    assert ds.sequences == ["room"] and f"{len(ds)} pairs" in repr(ds)
    walked = [shards.read_pair(h5, group) for h5, _, group in walk_pairs(dataset)]
    assert len(walked) == len(ds)
    for i, (pair, expected) in enumerate(zip(ds, walked)):
        assert np.array_equal(pair.image0, expected["image0"]) and np.array_equal(pair.image1, expected["image1"])
        for name in ("K", "R", "t", "R0", "R1", "H0", "H1", "K_source"):
            assert np.array_equal(getattr(pair, name), expected[name]), name
        assert (pair.sequence, pair.frame0, pair.frame1, pair.num_inliers) == (
            expected["sequence"],
            expected["frame0"],
            expected["frame1"],
            expected["num_inliers"],
        )
        assert pair.attrs["rotation_source"] == expected["rotation_source"]
        assert ds.read(i).keys() == expected.keys()
        # the schema: RGB uint8 at the stored size, float64 geometry, rectifying rotations
        assert pair.image0.shape == (STORED[1], STORED[0], 3) and pair.image0.dtype == np.uint8
        assert pair.K.dtype == np.float64 and pair.K.shape == (3, 3) and pair.t.shape == (3,)
        assert np.allclose(pair.R1 @ pair.R @ pair.R0.T, np.eye(3), atol=1e-9)
        assert np.linalg.norm(pair.t) == pytest.approx(1.0, abs=1e-9)
        assert (small_synthetic["dir"] / pair.frame0).is_file()
    last = ds[-1]
    assert np.array_equal(last.image1, walked[-1]["image1"])
    with pytest.raises(IndexError):
        ds[len(ds)]
    with pytest.raises(TypeError):
        ds[0:2]
    ds.close()


def _read_in_child(ds, queue):
    queue.put((int(ds[1].image0.sum()), len(ds._files)))


def test_open_dataset_opens_each_shard_once_per_process(dataset):
    ds = weakrect.open_dataset(dataset)
    for _ in range(2):
        list(ds)
    assert len(ds._files) == len({r.shard for r in ds.refs})  # one handle per shard, kept open
    # pickled (spawn workers): no handles travel, the copy opens its own
    copy = pickle.loads(pickle.dumps(ds))
    assert copy._files == {} and np.array_equal(copy[1].image0, ds[1].image0)
    copy.close()
    if "fork" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(target=_read_in_child, args=(ds, queue))
        child.start()
        total, handles = queue.get(timeout=60)
        child.join(60)
        assert child.exitcode == 0
        assert total == int(ds[1].image0.sum()) and handles == 1  # the child opened its own
    assert np.array_equal(ds[0].image0, copy[0].image0)  # the parent's handles still work
    with ds:
        pass
    assert ds._files == {}


def test_open_dataset_errors(dataset, tmp_path):
    with pytest.raises(DatasetError, match="manifest"):
        weakrect.open_dataset(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    shard = broken / load_manifest(broken)["shards"][0]["path"]
    shard.write_bytes(b"not an HDF5 file")
    with pytest.raises(DatasetError, match="unreadable"):
        weakrect.open_dataset(broken)


# --- PairDataset ---------------------------------------------------------------------------------


def test_pair_dataset_feeds_a_dataloader_with_two_workers(dataset):
    from torch.utils.data import DataLoader

    stored = weakrect.open_dataset(dataset)
    n = len(stored)
    ds = weakrect.PairDataset(dataset, size=(32, 24), shuffle=False)
    assert len(ds) == n and ds.size == (32, 24)
    batches = list(DataLoader(ds, batch_size=3, num_workers=2))
    assert sum(len(b["index"]) for b in batches) == n
    serial = list(DataLoader(ds, batch_size=3, num_workers=0))
    for b, s in zip(batches, serial):
        assert b["img0"].shape[1:] == (3, 24, 32) and b["img1"].shape == b["img0"].shape
        assert str(b["img0"].dtype) == "torch.float32" and tuple(b["K"].shape[1:]) == (3, 3)
        for key in ("img0", "img1", "K", "index"):
            assert (b[key] == s[key]).all(), key
    indices = [int(i) for b in batches for i in b["index"]]
    assert indices == list(range(n))
    # K is the stored K scaled to the new size (pixel centres: (c + 0.5) s - 0.5)
    Ks = np.concatenate([b["K"].numpy() for b in batches])
    for i, K in zip(indices, Ks):
        src = stored[i].K
        sx, sy = 32 / STORED[0], 24 / STORED[1]
        expected = np.array(
            [
                [src[0, 0] * sx, 0, (src[0, 2] + 0.5) * sx - 0.5],
                [0, src[1, 1] * sy, (src[1, 2] + 0.5) * sy - 0.5],
                [0, 0, 1],
            ]
        )
        assert np.allclose(K, expected, atol=1e-4)
    stored.close()


def test_pair_dataset_sources_and_augmentation(dataset):
    from torch.utils.data import DataLoader

    opened = weakrect.open_dataset(dataset)
    n = len(opened)
    assert len(weakrect.PairDataset([dataset, str(dataset)])) == 2 * n  # several datasets
    assert weakrect.PairDataset(opened).refs == opened.refs
    plain = weakrect.PairDataset(dataset, shuffle=False)
    assert plain.size == STORED and plain[0]["img0"].shape == (3, STORED[1], STORED[0])
    aug = weakrect.PairDataset(dataset, augment=True, shuffle=False)
    a, b = aug[2], aug[2]
    assert (a["img0"] == b["img0"]).all() and a["index"] == plain[2]["index"] == 2
    assert not (a["img0"] == plain[2]["img0"]).all()
    # a new epoch: new augmentations of the same pairs
    first = next(iter(DataLoader(aug, batch_size=n, num_workers=0)))
    aug.set_epoch(1)
    second = next(iter(DataLoader(aug, batch_size=n, num_workers=0)))
    assert first["index"].tolist() == second["index"].tolist() == list(range(n))
    assert not (first["img0"] == second["img0"]).all()
    # R: the stored cameras' rotation R1 R R0^T, mirrored (M R M) with the images by a flip
    from weakrect.train.data import Augmentation

    M = np.diag([-1.0, 1.0, 1.0])
    flipped = weakrect.PairDataset(dataset, augment=Augmentation(flip_prob=1.0), shuffle=False)
    for i in range(n):
        rec = opened[i]
        expected = rec.R1 @ rec.R @ rec.R0.T
        assert np.allclose(plain[i]["R"].numpy(), expected, atol=1e-6)
        assert np.allclose(flipped.at(i)["R"].numpy(), M @ expected @ M, atol=1e-6)
    # (the pairs are rectified, R about I; a turn about y shows the mirror: its sign changes)
    turn = np.array([[np.cos(0.1), 0, np.sin(0.1)], [0, 1, 0], [-np.sin(0.1), 0, np.cos(0.1)]])
    images = [np.zeros((STORED[1], STORED[0], 3), np.float32)] * 2
    *_, mirrored = Augmentation(flip_prob=1.0).apply(images, opened[0].K, np.random.default_rng(0), turn)
    *_, kept = Augmentation(flip_prob=0.0).apply(images, opened[0].K, np.random.default_rng(0), turn)
    assert np.allclose(mirrored, turn.T) and np.array_equal(kept, turn)
    with pytest.raises(InputError):
        weakrect.PairDataset([dataset, 3])
    with pytest.raises(InputError):
        weakrect.PairDataset(dataset, augment="yes")
    with pytest.raises(InputError, match="no pairs"):
        weakrect.PairDataset([])
    opened.close()


# --- rectify_pair ----------------------------------------------------------------------------------


def test_rectify_pair_is_the_pipelines_pair(seven_scenes, tmp_path):
    """The same real pair through preprocess and through rectify_pair: the same pose, the same
    stored frames, bit for bit."""
    from weakrect.preprocess.sampling import pair_seed

    seq = tmp_path / "raw" / "kitchen"
    seq.mkdir(parents=True)
    names = ["frame-000030.color.jpg", "frame-000040.color.jpg"]
    for name in names + ["camera-intrinsics.txt"]:
        shutil.copy(seven_scenes / name, seq / name)
    cfg = PreprocessConfig.from_dict({"sampling": {"every": 1, "k": 1}, "pose": {"rotations": "pairwise"}})
    manifest = preprocess(seq, tmp_path / "out", cfg, jobs=1)
    assert manifest["num_pairs"] == 1
    [(path, group)] = list(iter_pair_refs(tmp_path / "out"))
    with h5py.File(path) as f:
        stored = shards.read_pair(f, group)
        num_inliers = int(f[group].attrs["num_inliers"])
    K = load_intrinsics_file(seq / "camera-intrinsics.txt")
    images = [read_frame_strict(seq / n) for n in names]
    result = weakrect.rectify_pair(*images, K, config=cfg, seed=pair_seed("kitchen", *names))
    assert result.kept and result.reason is None
    assert np.array_equal(result.R, stored["R"]) and np.array_equal(result.t, stored["t"])
    assert np.array_equal(result.image0, stored["image0"]) and np.array_equal(result.image1, stored["image1"])
    assert np.allclose(result.K, stored["K"]) and np.allclose(result.R1 @ result.R @ result.R0.T, np.eye(3))
    # and the pose agrees with the ground truth as the pipeline's does (depth-camera poses: ~1 deg)
    R_gt = gt_relative(seven_scenes, *names)[0]
    assert rotation_angle_deg(result.R @ R_gt.T) < 1.5
    assert result.measurements["num_inliers"] == num_inliers


def test_rectify_pair_reports_a_rejection_and_bad_input():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    other = np.ascontiguousarray(noise[::-1, ::-1])  # no geometric relation to the first
    result = weakrect.rectify_pair(noise, other, K)
    assert not result.kept and result.reason in ("too_few_matches", "estimation_failed", "too_few_inliers")
    assert result.image0 is None and result.image1 is None
    with pytest.raises(InputError):
        weakrect.rectify_pair(noise.astype(np.float32), other, K)
    with pytest.raises(InputError):
        weakrect.rectify_pair(noise, other[:100], K)
    with pytest.raises(InputError):
        weakrect.rectify_pair(noise, other, K, filter_min_matches=5)
