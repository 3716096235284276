"""`weakrect experiment`: every arm trains on the same pairs, is scored on held-out frames at each
checkpoint and at the end, and an interrupted experiment continues instead of starting again."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from weakrect.cli import main
from weakrect.errors import ConfigError
from weakrect.train.data import PairDataset, normalize, resize
from weakrect.train.evaluate import motion_agreement
from weakrect.train.experiment import ExperimentSettings, run_comparison
from weakrect.train.networks import DISP_ALPHA, DISP_BETA, DispResNet, PoseResNet
from weakrect.train.trainer import load_checkpoint

TINY = ExperimentSettings(
    seeds=(0,),
    steps=4,
    batch_size=2,
    width=64,
    height=48,
    eval_every=2,
    frames=48,
    render_size=(256, 192),
    every=4,
    k=2,
    heldout_frames=6,
    threads=1,
    num_workers=0,
    precision="fp32",
    pretrained="none",
)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    return out, run_comparison(out, TINY)


def test_every_arm_trains_on_the_same_pairs_and_is_scored(experiment):
    out, results = experiment
    assert [(r["arm"], r["seed"]) for r in results["runs"]] == [("raw", 0), ("rectified", 0), ("raw-arn", 0)]
    raw = json.loads((out / "data" / "raw" / "manifest.json").read_text())
    rect = json.loads((out / "data" / "rectified" / "manifest.json").read_text())
    assert raw["num_pairs"] == rect["num_pairs"] > 0 and raw["config"]["rectify"]["rectify"] is False
    for run in results["runs"]:
        assert run["steps"] == 4 and run["curve"]["step"] == [2, 4]
        assert 0 < run["metrics"]["abs_rel"] < 1 and run["initialised_from"] == "none"
    assert [r["recipe"] for r in results["runs"]] == ["sc-pairs", "sc-pairs", "sc-v2-arn"]
    summary = results["summary"]
    assert set(summary["arms"]) == {"raw", "rectified", "raw-arn"}
    assert {"rectified_beats_raw_every_seed", "gap_abs_rel", "seed_spread_abs_rel"} <= set(summary["verdict"])
    assert (out / "results.png").stat().st_size > 10_000
    assert json.loads((out / "results.json").read_text())["summary"] == summary
    assert 0 < summary["pairs_concentration"] <= 1
    for arm in summary["arms"].values():
        assert 0 <= arm["translation_concentration"] <= 1 + 1e-9
        assert arm["sideways_corr"] is None or -1 <= arm["sideways_corr"] <= 1


def test_the_pairs_coupling_and_the_depth_structure_are_recorded(experiment):
    """Each run records the held-out disparity's correlation with the truth, and whether its pairs
    turn with their sideways motion; the latter, from weakrect's estimated poses, is what the
    ground-truth poses of the same pairs give (so the two conventions agree)."""
    import weakrect
    from weakrect.geometry import yaw_sideways_agreement

    out, results = experiment
    frames = out / "data" / "frames" / "room"
    R, t = [], []
    with weakrect.open_dataset(out / "data" / "raw") as pairs:
        for p in pairs:
            T0, T1 = (np.loadtxt(frames / f.replace(".color.png", ".pose.txt")) for f in (p.frame0, p.frame1))
            rel = np.linalg.inv(T1) @ T0  # CONVENTIONS: X1 = R X0 + t
            R.append(rel[:3, :3])
            t.append(rel[:3, 3])
    truth = yaw_sideways_agreement(np.array(R), np.array(t))
    assert abs(truth) > 0.2  # far enough from 0 for a flipped sign to show
    for run in results["runs"]:  # both datasets store the source frames' estimated R, t
        assert run["motion"]["pairs"]["yaw_sideways_agreement"] == pytest.approx(truth, abs=0.1)
        assert -1 <= run["disparity_corr"] <= 1
    for arm in results["summary"]["arms"].values():
        assert -1 <= arm["disparity_corr"] <= 1


def test_a_rerun_keeps_the_finished_runs(experiment):
    out, results = experiment
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")}
    again = run_comparison(out, TINY)
    assert again["runs"] == results["runs"]
    # runs finished before the motion figures existed get them on a rerun, without training again
    stored = json.loads((out / "results.json").read_text())
    for run in stored["runs"]:
        del run["motion"]
    (out / "results.json").write_text(json.dumps(stored))
    again = run_comparison(out, TINY)
    assert again["runs"] == results["runs"]
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")} == stamps
    # and so do runs whose motion figures lack the translation's concentration or reversal (added later)
    for figure in ("concentration", "reversal"):
        stored = json.loads((out / "results.json").read_text())
        for run in stored["runs"]:
            del run["motion"]["translation"][figure]
        (out / "results.json").write_text(json.dumps(stored))
        assert run_comparison(out, TINY)["runs"] == results["runs"]
    # another choice of arms with the same training settings reuses their runs too
    fewer = run_comparison(out, replace(TINY, arms=("rectified",)))
    assert fewer["runs"] == [r for r in results["runs"] if r["arm"] == "rectified"]
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")} == stamps


def test_unknown_arms_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown arm"):
        run_comparison(tmp_path, ExperimentSettings(arms=("raw", "sideways")))


def test_unknown_walks_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown walk"):
        run_comparison(tmp_path, ExperimentSettings(walk="backwards"))


def test_both_walks_make_one_dataset_of_the_walk_and_its_mirror(tmp_path):
    """``walk="both"``: the rendered walk and its sideways mirror, two sequences of one dataset, with
    opposite couplings of yaw and sideways motion; the walk's frames are those of ``walk="handheld"``."""
    import weakrect
    from weakrect import synthetic
    from weakrect.train.experiment import prepare_data

    s = replace(TINY, walk="both")
    data = prepare_data(tmp_path, s)
    assert data["raw"].name == "raw-both" and data["rectified"].name == "rectified-both"
    frames = tmp_path / "data" / "frames"
    poses = {
        name: np.array([np.loadtxt(f) for f in sorted((frames / name).glob("*.pose.txt"))])
        for name in ("room", "room-mirrored")
    }
    expected = synthetic.handheld_trajectory(s.frames, 0, s.rot_deg_per_frame, s.trans_m_per_frame)
    np.testing.assert_allclose(poses["room"], expected, atol=1e-9)
    np.testing.assert_allclose(poses["room-mirrored"], synthetic.mirror_sideways(expected), atol=1e-9)
    with weakrect.open_dataset(data["raw"]) as pairs:
        sequences = [p.sequence for p in pairs]
    assert set(sequences) == {"room", "room-mirrored"}
    assert min(sequences.count("room"), sequences.count("room-mirrored")) >= 0.8 * len(sequences) / 2


def _euler_of(R: np.ndarray) -> np.ndarray:
    """(rx, ry, rz) with ``Rx @ Ry @ Rz == R`` (the inverse of the trainer's euler2mat)."""
    return np.array([np.arctan2(-R[1, 2], R[2, 2]), np.arcsin(np.clip(R[0, 2], -1, 1)), np.arctan2(-R[0, 1], R[0, 0])])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_motion_agreement_scores_the_pose_network_against_the_pairs(experiment, monkeypatch, sign):
    """A pose network that outputs each raw pair's own rotation (and its translation, scaled, or
    reversed) scores gain 1 and agreement 1 (or 0); the trained runs are scored on their pairs."""
    out, results = experiment
    dataset = out / "data" / "raw"
    run = next(r for r in results["runs"] if r["arm"] == "raw")
    for r in results["runs"]:
        assert r["motion"]["num_pairs"] > 0 and set(r["motion"]["pose_rotation"]) == {"x", "y", "z"}
        assert 0 <= r["motion"]["depth"]["saturated"] <= 1 and r["motion"]["depth"]["spread"] > 0
        assert ("arn_rotation" in r["motion"]) == (r["arm"] == "raw-arn")

    ckpt = load_checkpoint(out / "runs" / f"raw-seed{run['seed']}" / "model.pt")
    size = tuple(ckpt["size"])
    oracle = {}
    pairs = PairDataset([dataset], size=size)
    for i in range(len(pairs)):
        p = pairs.read(i)
        images, _ = resize([np.asarray(p[k], np.float32) / 255.0 for k in ("image0", "image1")], p["K"], *size)
        key = b"".join(normalize(torch.from_numpy(im.transpose(2, 0, 1))).numpy().tobytes() for im in images)
        R, t = np.asarray(p["R"]), sign * 0.3 * np.asarray(p["t"])
        oracle[key] = np.concatenate([t, _euler_of(R)])
        # the frames swapped: the inverse motion
        swapped = b"".join(normalize(torch.from_numpy(im.transpose(2, 0, 1))).numpy().tobytes() for im in images[::-1])
        oracle[swapped] = np.concatenate([-R.T @ t, _euler_of(R.T)])
    pairs.close()

    def forward(self, img0, img1):
        rows = [oracle[a.numpy().tobytes() + b.numpy().tobytes()] for a, b in zip(img0, img1)]
        return torch.tensor(np.stack(rows), dtype=torch.float32)

    def saturated(self, img):  # a depth head stuck at its largest disparity: constant depth
        return [torch.full_like(img[:, :1], DISP_ALPHA + DISP_BETA)]

    monkeypatch.setattr(PoseResNet, "forward", forward)
    monkeypatch.setattr(DispResNet, "forward", saturated)
    scored = motion_agreement(out / "runs" / "raw-seed0", dataset)
    assert scored["depth"]["saturated"] == 1.0 and scored["depth"]["spread"] < 1e-5
    assert scored["num_pairs"] == len(oracle) // 2
    yaw = scored["pose_rotation"]["y"]
    assert yaw["target_deg"] > 1.0 and yaw["gain"] == pytest.approx(1.0, abs=1e-4) and yaw["corr"] > 0.999
    assert yaw["predicted_deg"] == pytest.approx(yaw["target_deg"], rel=1e-4)
    assert scored["translation"]["agree"] == (1.0 if sign > 0 else 0.0)
    assert scored["translation"]["mean_cos"] == pytest.approx(sign, abs=1e-5)
    moved = scored["translation"]
    assert moved["concentration"] == pytest.approx(moved["target_concentration"], abs=1e-5)
    assert all(c == pytest.approx(sign, abs=1e-4) for c in moved["corr"].values() if c is not None)
    assert moved["corr"]["x"] is not None  # the walk moves sideways, by various amounts
    assert moved["reversal"] == pytest.approx(1.0, abs=1e-5)  # swapped frames give the inverse motion
    assert motion_agreement(out / "runs" / "raw-seed0", dataset, max_pairs=5)["num_pairs"] == 5


@pytest.mark.parametrize("reversal", [-0.9, 0.8])
def test_the_command_says_which_pose_networks_cannot_tell_the_order_of_the_frames(
    experiment, tmp_path, monkeypatch, reversal
):
    """The table shows each arm's reversal; a negative one (the same translation in either order)
    gets a note naming the arm."""
    _, results = experiment
    results = json.loads(json.dumps(results))
    for arm in results["summary"]["arms"].values():
        arm["translation_reversal"] = 0.9
    results["summary"]["arms"]["rectified"]["translation_reversal"] = reversal
    monkeypatch.setattr("weakrect.train.experiment.run_comparison", lambda *args, **kwargs: results)
    result = CliRunner().invoke(main, ["experiment", str(tmp_path / "out")], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert "t rev" in result.output and f"{reversal:+.2f}" in result.output
    noted = [line.split(" give ")[0] for line in result.output.splitlines() if line.startswith("note: the pose")]
    assert noted == ([] if reversal > 0 else ["note: the pose networks of rectified"])


def test_the_command_passes_set_to_every_arm_and_refuses_unknown_settings(tmp_path, monkeypatch):
    seen = {}

    def fake(out, settings, *args, **kwargs):
        seen["extra"] = settings.extra
        raise KeyboardInterrupt  # stop before any work; the command keeps what was done

    monkeypatch.setattr("weakrect.train.experiment.run_comparison", fake)
    runner = CliRunner()
    result = runner.invoke(main, ["experiment", str(tmp_path / "out"), "--set", "loss.num_scales=4"])
    assert seen["extra"] == {"loss": {"num_scales": 4}}, result.output
    bad = runner.invoke(main, ["experiment", str(tmp_path / "out"), "--set", "loss.nope=1"])
    assert bad.exit_code == 2 and "[loss] has no setting 'nope'" in bad.output


def test_the_7scenes_example_splits_the_excerpt_by_links(seven_scenes, tmp_path):
    import importlib.util

    from weakrect.io.sequences import discover_sequences

    path = Path(__file__).resolve().parents[2] / "examples" / "experiment_7scenes.py"
    spec = importlib.util.spec_from_file_location("experiment_7scenes", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.DATA.resolve() == seven_scenes.resolve()
    train, heldout = example.link_split(tmp_path)
    assert example.link_split(tmp_path) == (train, heldout)  # a rerun finds its links
    (seq,) = discover_sequences(train)
    assert len(seq.frames) == 120
    assert seq.frames[0].startswith("frame-000000.") and seq.frames[-1].startswith("frame-000119.")
    held = sorted(p.name for p in heldout.glob("*.color.jpg"))
    assert held[0] == "frame-000120.color.jpg" and held[-1] == "frame-000149.color.jpg" and len(held) == 30
    linked = list((train / "seq-01").iterdir()) + list(heldout.iterdir())
    assert all(p.is_symlink() and p.resolve().parent == seven_scenes.resolve() for p in linked)  # nothing copied


def test_order_mask_sorts_each_order_by_its_predicted_sideways_direction(experiment, monkeypatch):
    """bench/order_mask.py: a pose network that gives the same translation in either order is right
    in exactly one order of every pair; the auto-mask's share is a fraction of the valid pixels."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import order_mask

    out, _ = experiment

    def same_either_way(self, img0, img1):  # 1 cm to the right (forward returns the scaled pose)
        return torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.0]]).repeat(img0.shape[0], 1)

    monkeypatch.setattr(PoseResNet, "forward", same_either_way)
    rows = order_mask.order_shares(out / "runs" / "rectified-seed0", out / "data" / "rectified")
    pairs = PairDataset([out / "data" / "rectified"])
    num_pairs = len(pairs)
    pairs.close()
    assert len(rows) == 2 * num_pairs
    right = [r for r, _ in rows]
    assert right[0::2] == [not r for r in right[1::2]]  # one order of each pair right, the other wrong
    assert all(0.0 <= share <= 1.0 for _, share in rows) and len({share for _, share in rows}) > 1, rows[:6]
    with pytest.raises(SystemExit, match="ARN"):
        order_mask.order_shares(out / "runs" / "raw-arn-seed0", out / "data" / "raw")
