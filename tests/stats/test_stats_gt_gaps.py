"""`weakrect stats` on ground truth with gaps and on the layouts preprocess reads: key frames on the frame
index, pairs without ground truth skipped and counted, the frame folder's own K and name, and the
messages for a dataset that is not finished."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from test_stats import _key, _make_kitti, _make_tum  # tests/stats/ is on sys.path (pytest rootdir-less import)

from weakrect import stats
from weakrect.cli import main
from weakrect.dataset.reader import iter_pair_refs
from weakrect.dataset.shards import read_pair
from weakrect.errors import InputError
from weakrect.io import groundtruth
from weakrect.io.sequences import discover_sequences
from weakrect.preprocess import PreprocessConfig, preprocess
from weakrect.preprocess.sampling import key_frame_indices
from weakrect.stats import measure

FAST = {
    "sampling": {"every": 1, "unit_size": 1},
    "rectify": {"width": 160, "height": 128},
    "filter": {"min_matches": 40, "min_inliers": 30},
}
INF_POSE = "inf inf inf inf\ninf inf inf inf\ninf inf inf inf\n0 0 0 1\n"  # 7-Scenes' lost tracking


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _frames(s: dict) -> list[tuple[str, str]]:
    return [(p["frame0"], p["frame1"]) for p in s["pairs"]]


def _preprocess_key_pairs(root: Path, every: int, K=None) -> list[tuple[str, str]]:
    """Adjacent key frames of preprocess --every (its discovery and its key-frame rule)."""
    (seq,) = discover_sequences(root, K)
    names = [seq.frames[i] for i in key_frame_indices(len(seq.frames), every)]
    return list(zip(names[:-1], names[1:]))


@pytest.fixture(scope="module")
def base(small_synthetic):
    return {every: stats.compute_stats(small_synthetic["dir"], every=every, num_samples=300) for every in (1, 2)}


# ---------------------------------------------------------------------------------------------
# Raw ground truth: key frames on the frame index


def test_a_lost_pose_does_not_shift_the_key_frames(small_synthetic, base, tmp_path):
    """Frame 1 of 6 lost (inf pose): the key frames of --every 2 are still frames 0, 2, 4, as preprocess
    takes them (they used to be chosen among the frames with ground truth: 0, 3, 5), and the pairs are
    measured exactly as in the complete sequence."""
    seq = _copy(small_synthetic["dir"], tmp_path / "room")
    (seq / "frame-000010.pose.txt").write_text(INF_POSE)
    s = stats.compute_stats(seq, every=2, num_samples=300)
    assert _frames(s) == _preprocess_key_pairs(seq, 2) == _frames(base[2])
    assert _frames(s) == [("frame-000000.color.png", "frame-000020.color.png")] + [
        ("frame-000020.color.png", "frame-000040.color.png")
    ]
    assert _key(s) == _key(base[2]) and s["num_skipped"] == 0
    # --every 1: the two pairs with the lost frame are skipped and counted, the others measured as before
    s = stats.compute_stats(seq, every=1, num_samples=300)
    assert s["num_pairs"] == 3 and s["num_skipped"] == 2 and s["skipped"] == {"no_pose": 2}
    assert [(p["frame0"][6:12], p["frame1"][6:12], p["reason"]) for p in s["skipped_pairs"]] == [
        ("000000", "000010", "no_pose"),
        ("000010", "000020", "no_pose"),
    ]
    assert _key(s) == _key(base[1])[2:]


def test_a_missing_depth_map_skips_only_the_pairs_it_starts(small_synthetic, base, tmp_path):
    """Depth is needed in a pair's first frame only: without frame 2's depth map, --every 2 measures 0-2
    and skips 2-4 (which used to become the pair 0-3 and shift every later key frame)."""
    seq = _copy(small_synthetic["dir"], tmp_path / "room")
    (seq / "frame-000020.depth.png").unlink()
    s = stats.compute_stats(seq, every=2, num_samples=300)
    assert _frames(s) == _frames(base[2])[:1] and _key(s) == _key(base[2])[:1]
    assert s["skipped"] == {"no_depth": 1}
    assert (s["skipped_pairs"][0]["frame0"], s["skipped_pairs"][0]["frame1"]) == _frames(base[2])[1]


def test_a_tum_motion_capture_dropout_is_skipped_and_reported(small_synthetic, base, tmp_path):
    """No pose within 20 ms of the second frame: its two pairs are skipped, the rest keep their key
    frames; the command says how many pairs it skipped and why."""
    tum = _make_tum(small_synthetic["dir"], tmp_path / "tum" / "fr1")
    lines = (tum / "groundtruth.txt").read_text().splitlines()
    (tum / "groundtruth.txt").write_text("\n".join(x for x in lines if not x.startswith("1305031100.497")) + "\n")
    assert len(lines) - len((tum / "groundtruth.txt").read_text().splitlines()) == 1
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["stats", str(tmp_path / "tum"), "--out", str(out), "--every", "1"])
    assert r.exit_code == 0, r.output
    assert "skipped 2 pair(s) that could not be measured: 2 no_pose, a frame has no ground-truth pose" in r.output
    s = json.loads((out / "stats.json").read_text())
    assert s["num_pairs"] == 3 and s["skipped"] == {"no_pose": 2}
    assert _frames(s) == _preprocess_key_pairs(tum / "rgb", 1, small_synthetic["K"])[2:]
    full = stats.compute_stats(_make_tum(small_synthetic["dir"], tmp_path / "full" / "fr1"), every=1)
    assert _frames(s) == _frames(full)[2:]


def test_no_measurable_pair_fails_and_says_why(small_synthetic, tmp_path):
    seq = _copy(small_synthetic["dir"], tmp_path / "room")
    for i in (10, 30, 50):
        (seq / f"frame-{i:06d}.pose.txt").write_text(INF_POSE)
    with pytest.raises(InputError, match=r"no pair could be measured; skipped 5 pair\(s\).*5 no_pose"):
        stats.compute_stats(seq, every=1)


# ---------------------------------------------------------------------------------------------
# A dataset with --gt-root: pairs without ground truth are skipped, not fatal


@pytest.fixture(scope="module")
def dataset(small_synthetic, tmp_path_factory):
    out = tmp_path_factory.mktemp("gaps") / "ds"
    preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST))
    return out


def _stored_pairs(ds: Path) -> list[tuple[str, str]]:
    out = []
    for path, group in iter_pair_refs(ds):
        with h5py.File(path, "r") as f:
            p = read_pair(f, group)
        out.append((p["frame0"], p["frame1"]))
    return out


def test_dataset_pairs_whose_frame_has_no_pose_are_skipped(small_synthetic, dataset, tmp_path):
    """One lost pose in the ground truth used to abort the run (exit 1) at the first stored pair with
    that frame. Its pairs are skipped and counted; every other pair is measured as with complete ground
    truth."""
    stored = _stored_pairs(dataset)
    lost = "frame-000020.color.png"
    assert any(lost in pair for pair in stored) and any(lost not in pair for pair in stored)
    gt = _copy(small_synthetic["dir"], tmp_path / "room")
    (gt / "frame-000020.pose.txt").write_text(INF_POSE)
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["stats", str(dataset), "--gt-root", str(gt), "--out", str(out)])
    assert r.exit_code == 0, r.output
    with_lost = [pair for pair in stored if lost in pair]
    assert f"skipped {len(with_lost)} pair(s) that could not be measured: {len(with_lost)} no_pose" in r.output
    s = json.loads((out / "stats.json").read_text())
    assert s["num_skipped"] == len(with_lost) and [(p["frame0"], p["frame1"]) for p in s["skipped_pairs"]] == with_lost
    full = stats.compute_stats(dataset, gt_root=small_synthetic["dir"])
    assert s["pairs"] == [p for p in full["pairs"] if lost not in (p["frame0"], p["frame1"])]


def test_gt_root_needs_intrinsics_only_for_pairs_without_k_source(small_synthetic, dataset, tmp_path):
    """Every stored pair carries its source K, which is what the measurement uses: ground truth without an
    intrinsics file is measured without --intrinsics (it used to be demanded). An older dataset whose
    pairs lack K_source still needs it, and says so."""
    gt = _copy(small_synthetic["dir"], tmp_path / "room")
    (gt / "camera-intrinsics.txt").unlink()
    ref = stats.compute_stats(dataset, gt_root=small_synthetic["dir"], max_pairs=1)
    r = CliRunner().invoke(main, ["stats", str(dataset), "--gt-root", str(gt), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "o" / "stats.json").read_text())
    assert s["pairs"][:1] == ref["pairs"]
    old = _copy(dataset, tmp_path / "old")
    for path, group in iter_pair_refs(old):
        with h5py.File(path, "r+") as f:
            del f[group]["K_source"]
    with pytest.raises(InputError, match="stores no K_source.*pass --intrinsics"):
        stats.compute_stats(old, gt_root=gt, max_pairs=1)
    s = stats.compute_stats(old, gt_root=gt, max_pairs=1, intrinsics=small_synthetic["K"])
    assert _frames(s) == _frames(ref) and _key(s) == _key(ref)


def test_an_unfinished_dataset_is_named_as_such(dataset, tmp_path, small_synthetic):
    """An interrupted preprocess OUTPUT (shards and run file, no manifest yet) used to be read as raw
    input: "no frame images ... found"."""
    partial = _copy(dataset, tmp_path / "partial")
    (partial / "manifest.json").unlink()
    runner = CliRunner()
    for extra in ([], ["--gt-root", str(small_synthetic["dir"])]):
        r = runner.invoke(main, ["stats", str(partial), "--out", str(tmp_path / "o"), *extra])
        assert r.exit_code == 2, r.output
        assert "is not a finished weakrect dataset: no manifest.json" in r.output and "rerun" in r.output
        assert "no frame images" not in r.output
    # train, inspect and export said "make one with `weakrect preprocess INPUT ...`" of the same folder
    for command in (
        ["train", str(partial), "--out", str(tmp_path / "run")],
        ["inspect", str(partial)],
        ["export", str(partial), str(tmp_path / "exported")],
    ):
        r = runner.invoke(main, command)
        assert r.exit_code == 2 and "interrupted or is still working; rerun the same command" in r.output, command


# ---------------------------------------------------------------------------------------------
# Layouts: the frame folder's K and name, as preprocess takes them


def _gray_kitti(src: Path, dst: Path, p2_scale: float = 1.5, with_p2: bool = True) -> tuple[Path, np.ndarray]:
    """KITTI grey layout: image_0/ only, calib.txt's P0 the true K, P2 (if any) another camera's."""
    _make_kitti(src, dst)
    (dst / "image_2").rename(dst / "image_0")
    K = np.loadtxt(src / "camera-intrinsics.txt")
    P0 = np.hstack([K, np.zeros((3, 1))])
    P2 = P0 * np.array([[p2_scale], [p2_scale], [1.0]])
    lines = ["P0: " + " ".join(map(str, P0.ravel()))]
    lines += ["P2: " + " ".join(map(str, P2.ravel()))] if with_p2 else []
    (dst / "calib.txt").write_text("\n".join(lines) + "\n")
    return dst, K


def test_kitti_grey_frames_take_their_own_calib_line(small_synthetic, tmp_path):
    """image_0/ takes P0 of calib.txt, as preprocess does (weakrect.io.intrinsics.kitti_calib_for), not P2."""
    src = small_synthetic["dir"]
    colour = stats.compute_stats(_make_kitti(src, tmp_path / "colour" / "00"), every=1, depth_scale=1000)
    grey, K = _gray_kitti(src, tmp_path / "grey" / "00")
    np.testing.assert_array_equal(groundtruth.load_gt_sequence(grey, "00").K, K)
    (seq,) = discover_sequences(grey)
    np.testing.assert_array_equal(seq.K, K)  # what preprocess reads for the same folder
    s = stats.compute_stats(tmp_path / "grey", every=1, depth_scale=1000)
    assert _key(s) == _key(colour)
    _gray_kitti(src, tmp_path / "p0only" / "00", with_p2=False)  # used to fail: "no P2 line"
    assert _key(stats.compute_stats(tmp_path / "p0only", every=1, depth_scale=1000)) == _key(colour)
    # both cameras: image_2/ by default, image_0/ when asked for (a dataset made from image_0/)
    both = _make_kitti(src, tmp_path / "both" / "00")
    shutil.copytree(both / "image_2", both / "image_0")
    (both / "calib.txt").write_text((grey / "calib.txt").read_text())
    assert groundtruth.load_gt_sequence(both, "00").K[0, 0] == pytest.approx(1.5 * K[0, 0])
    assert groundtruth.load_gt_sequence(both, "00", frame_dir=both / "image_0").K[0, 0] == K[0, 0]


def test_raw_sequence_and_frame_names_are_preprocess_names(small_synthetic, tmp_path):
    """Raw KITTI and TUM stats name a sequence by its frame folder and its frames relative to it, as
    preprocess (and so a dataset's pairs) names them: `00/image_2` and `000000.png`, not `00` and
    `image_2/000000.png`; so a raw run and a dataset run list the same sequences and pairs."""
    src = small_synthetic["dir"]
    _make_kitti(src, tmp_path / "kitti" / "00")
    _make_tum(src, tmp_path / "tum" / "fr1")
    for root, K in ((tmp_path / "kitti", None), (tmp_path / "tum", small_synthetic["K"])):
        s = stats.compute_stats(root, every=2, depth_scale=1000 if K is None else None)
        (seq,) = discover_sequences(root, K)
        assert list(s["sequences"]) == [seq.name] and {p["sequence"] for p in s["pairs"]} == {seq.name}
        names = [seq.frames[i] for i in key_frame_indices(len(seq.frames), 2)]
        assert _frames(s) == list(zip(names[:-1], names[1:]))
    assert seq.name == "fr1/rgb"


def test_tum_gt_root_above_the_sequence_is_resolved(small_synthetic, tmp_path):
    """A dataset made from TUM's rgb/ itself (sequence `rgb`) measured against a root above the TUM folder,
    as one made from a 7-Scenes folder is; two TUM folders there make it ambiguous, said so."""
    tum = _make_tum(small_synthetic["dir"], tmp_path / "tum" / "fr1")
    ds = tmp_path / "ds"
    preprocess(tum / "rgb", ds, PreprocessConfig.from_dict(FAST), intrinsics=small_synthetic["K"])
    direct = stats.compute_stats(ds, gt_root=tum, num_samples=300)
    assert direct["num_pairs"] > 0 and direct["pairs"][0]["sequence"] == "rgb"
    above = stats.compute_stats(ds, gt_root=tmp_path / "tum", num_samples=300)
    assert above["pairs"] == direct["pairs"] and above["num_skipped"] == 0
    g = measure._resolve_gt({}, tmp_path / "tum", "rgb", None, None)
    assert (g.path, g.frame_dir) == (tum, tum / "rgb")
    _make_tum(small_synthetic["dir"], tmp_path / "tum" / "fr2")
    with pytest.raises(InputError, match="ambiguous"):
        stats.compute_stats(ds, gt_root=tmp_path / "tum")


def test_a_linked_rgb_folder_is_not_taken_for_a_sequence_without_ground_truth(small_synthetic, base, tmp_path):
    """A TUM folder whose rgb/ is a link (frames shared by two ground-truth variants) used to be refused
    as "1 sequence(s) have ground truth and 1 do not"."""
    tum = _make_tum(small_synthetic["dir"], tmp_path / "shared" / "fr1")
    root = tmp_path / "variants"
    (root / "fr1").mkdir(parents=True)
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "cam.txt"):
        shutil.copy(tum / name, root / "fr1")
    shutil.copytree(tum / "depth", root / "fr1" / "depth")
    os.symlink(tum / "rgb", root / "fr1" / "rgb")
    s = stats.compute_stats(root, every=1, num_samples=300)
    assert s["source"] == "raw_gt" and _key(s) == _key(base[1])
    # a sequence without ground truth beside it is still refused
    shutil.copytree(tum / "rgb", root / "phone")
    shutil.copy(tum / "cam.txt", root / "phone")
    with pytest.raises(InputError, match=r"1 sequence\(s\) have ground truth and 1 do not \(phone\)"):
        stats.compute_stats(root, every=1)
