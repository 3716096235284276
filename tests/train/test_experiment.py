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


def test_the_training_frames_flow_profile_is_recorded(experiment):
    """``results["flows"]``: ``weakrect stats`` on the rendered walk's key frames (its exact depth and
    poses), and the rotation against the depth parallax."""
    from weakrect.stats import compute_stats

    out, results = experiment
    flows = results["flows"]
    stats = compute_stats(out / "data" / "frames" / "room", every=TINY.every)
    assert flows["source"] == "raw_gt" and flows["num_pairs"] == stats["num_pairs"] > 0
    assert flows["rot_flow_px"] == pytest.approx(stats["rot_flow_px_mean"])
    assert 0 < flows["depth_parallax_px"] < flows["trans_flow_px"]
    assert flows["rotation_over_parallax"] == pytest.approx(flows["rot_flow_px"] / flows["depth_parallax_px"])


def test_a_rerun_keeps_the_finished_runs(experiment):
    out, results = experiment
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")}
    again = run_comparison(out, TINY)
    assert again["runs"] == results["runs"] and again["flows"] == results["flows"]
    # an experiment written before the flow profile existed gets it on a rerun
    stored = json.loads((out / "results.json").read_text())
    del stored["flows"]
    (out / "results.json").write_text(json.dumps(stored))
    assert run_comparison(out, TINY)["flows"] == results["flows"]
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
    assert set(fewer["summary"]["arms"]) == {"rectified"}
    # and forgets none of the others: they are kept aside and come back with their arms
    assert fewer["other_runs"] == [r for r in results["runs"] if r["arm"] != "rectified"]
    assert run_comparison(out, TINY)["runs"] == results["runs"]
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")} == stamps


def test_a_rerun_with_more_steps_continues_the_runs_on_the_remade_datasets(tmp_path):
    """A rerun remakes the datasets (``preprocess`` reusing every shard rewrites their manifests), and
    its runs continue from their last checkpoint: a longer experiment in the same OUT trains only
    the steps it adds."""
    s = replace(TINY, arms=("rectified",))
    first = run_comparison(tmp_path / "o", s)["runs"][0]
    longer = run_comparison(tmp_path / "o", replace(s, steps=6))["runs"][0]
    assert (first["steps"], longer["steps"]) == (4, 6)
    assert longer["curve"]["step"] == [2, 4, 6]
    assert longer["curve"]["abs_rel"][:2] == first["curve"]["abs_rel"]  # scored once, kept
    rows = [
        json.loads(r) for r in (tmp_path / "o" / "runs" / "rectified-seed0" / "metrics.jsonl").read_text().splitlines()
    ]
    logged = [r["step"] for r in rows if r.get("split") == "train"]  # every 10th step, the first and the last
    assert logged == sorted(set(logged)) and logged[0] == 1 and 4 in logged and logged[-1] == 6, logged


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
    ratio = results["flows"]["rotation_over_parallax"]
    assert f"rotation {ratio:.1f}x the parallax" in result.output  # the training frames' flow profile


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
    monkeypatch.undo()
    # a value of the wrong type or out of range is refused before anything is rendered or preprocessed
    for value, message in (("data.batch_size=abc", "batch_size"), ("optim.lr=-1", "lr")):
        bad = runner.invoke(main, ["experiment", str(tmp_path / "out2"), "--set", value])
        assert bad.exit_code == 2 and message in bad.output and "Traceback" not in bad.output, bad.output
        assert not (tmp_path / "out2" / "data").exists()


def _true_geometry_errors(dataset: Path, frames: Path, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Per stored pair, the trainer's photometric error (SSIM + L1, as the loss computes it) of frame 1
    warped into frame 0 at the training ``size`` by the rendered truth: frame 0's exact depth taken
    into the stored camera through ``H0`` and ``R0``, the true pose in the stored cameras
    (``R1 R R0^T``, ``R1 t``), the stored K as the trainer resizes it. Beside it the same pose on a
    constant depth (the truth's median), and the true depth with no motion."""
    import cv2

    from weakrect.io.depth import read_depth
    from weakrect.io.groundtruth import frame_relative_pose
    from weakrect.train.data import denormalize
    from weakrect.train.geometry import inverse_warp
    from weakrect.train.losses import photometric_error

    pairs = PairDataset([dataset], size=size)
    W, H = size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(W * H)])
    errors: dict[str, list[float]] = {name: [] for name in ("truth", "constant depth", "no motion")}
    for i in range(len(pairs)):
        p = pairs.read(i)
        sample = pairs.sample(p)
        R, t = frame_relative_pose(frames, p["frame0"], p["frame1"])
        R0, R1 = np.asarray(p["R0"]), np.asarray(p["R1"])
        hs, ws = p["image0"].shape[:2]
        src = np.linalg.inv(np.diag([W / ws, H / hs, 1.0]) @ np.asarray(p["H0"])) @ pixels
        src = (src[:2] / src[2]).astype(np.float32)
        depth_png = frames / p["frame0"].replace(".color.png", ".depth.png")
        source_depth = np.nan_to_num(read_depth(depth_png, 1000.0), nan=0.0).astype(np.float32)
        d = cv2.remap(source_depth, src[0].reshape(H, W), src[1].reshape(H, W), cv2.INTER_NEAREST).ravel()
        rays = np.linalg.inv(np.asarray(p["K_source"])) @ np.vstack([src, np.ones(W * H)])
        z = (R0 @ (rays * d))[2].reshape(H, W)
        known = torch.from_numpy(d.reshape(H, W) > 0)[None, None]
        depth = torch.from_numpy(np.maximum(z, 0.05))[None, None]
        img0, img1 = (denormalize(sample[k])[None].double() for k in ("img0", "img1"))
        K = sample["K"].double()
        true_pose = torch.from_numpy(np.hstack([R1 @ R @ R0.T, (R1 @ t).reshape(3, 1)]))[None]
        flat = torch.full_like(depth, float(depth[known].median()))
        still = torch.eye(4, dtype=torch.float64)[None, :3]
        variants = {"truth": (true_pose, depth), "constant depth": (true_pose, flat), "no motion": (still, depth)}
        for name, (pose, dd) in variants.items():
            warp = inverse_warp(img1, dd, pose, K[None])
            keep = (warp.valid > 0) & known
            errors[name].append(float(photometric_error(img0, warp.image, True, 3)[keep].mean()))
    pairs.close()
    return {k: np.array(v) for k, v in errors.items()}


@pytest.mark.parametrize("name", ["raw", "rectified"])
def test_the_stored_pairs_agree_with_the_rendered_truth_under_the_trainers_warp(experiment, name):
    """The whole chain from rendered frames to what the networks see (the pipeline's warp, crop and
    resize, the stored K, H0, R0 and R1, the trainer's resize and warp): with the true depth and pose,
    frame 1 warped into frame 0 matches it on every pair far better than with no motion, and at the
    median better than the true pose on a constant depth. Measured at 64x48 (TINY), medians: raw
    0.0204 (constant depth 0.0231, no motion 0.247), rectified 0.0216 (0.0243, 0.097); the rendered
    room's depth parallax is small at this size, hence the narrow margin to a constant depth (0.88-0.89
    of it). Checked by hand on the default walk at 128x96: with R0 and R1 taken as the identity the
    truth scores 0.32 on the rectified pairs (no motion 0.30), with the frames swapped 0.33 on the raw
    ones (0.32); a principal point 3 px off raises the raw pairs' 0.015 to 0.020 only, which this
    test does not catch."""
    out, _ = experiment
    errors = _true_geometry_errors(out / "data" / name, out / "data" / "frames" / "room", (TINY.width, TINY.height))
    truth = errors["truth"]
    assert len(truth) >= 10
    assert np.all(truth < 0.5 * errors["no motion"]), errors
    assert np.median(truth) < 0.95 * np.median(errors["constant depth"]), errors


def test_the_walks_motion_is_an_option_and_a_walk_rendered_otherwise_is_refused(tmp_path, monkeypatch):
    """``--rot-deg-per-frame`` / ``--trans-m-per-frame`` draw the rendered walk; an OUT whose walk was
    rendered with other settings is refused before anything is made from it (its datasets and runs
    would pass for the new walk's), and the options do not apply to a user's own frames."""
    from weakrect import synthetic
    from weakrect.errors import InputError
    from weakrect.train.experiment import _render_walk, prepare_data

    seen = {}

    def fake(out, settings, *args, **kwargs):
        seen["walk"] = (settings.rot_deg_per_frame, settings.trans_m_per_frame, settings.scene)
        raise KeyboardInterrupt

    monkeypatch.setattr("weakrect.train.experiment.run_comparison", fake)
    runner = CliRunner()
    runner.invoke(
        main,
        [
            "experiment",
            str(tmp_path / "o"),
            "--rot-deg-per-frame",
            "0.1",
            "--trans-m-per-frame",
            "0.02",
            "--scene",
            "cluttered",
        ],
    )
    assert seen["walk"] == (0.1, 0.02, "cluttered")
    (tmp_path / "f").mkdir()
    mixed = runner.invoke(
        main,
        [
            "experiment",
            str(tmp_path / "o"),
            "--frames",
            str(tmp_path / "f"),
            "--eval",
            str(tmp_path / "f"),
            "--rot-deg-per-frame",
            "0.35",
        ],
    )  # even the default value, given explicitly, is refused with --frames
    assert mixed.exit_code == 2 and "--rot-deg-per-frame sets the rendered walk" in mixed.output
    scene = runner.invoke(
        main,
        ["experiment", str(tmp_path / "o"), "--frames", str(tmp_path / "f"), "--eval", str(tmp_path / "f")]
        + ["--scene", "room"],
    )
    assert scene.exit_code == 2 and "--scene sets the rendered walk" in scene.output
    with pytest.raises(ConfigError, match="unknown scene"):
        run_comparison(tmp_path / "o", ExperimentSettings(scene="kitchen"))
    with pytest.raises(ConfigError, match="translation > 0"):
        run_comparison(tmp_path / "o", ExperimentSettings(trans_m_per_frame=0.0))

    s = replace(TINY, frames=6, render_size=(64, 48))
    folder = tmp_path / "out" / "data" / "frames" / "room"
    walk = synthetic.handheld_trajectory(s.frames, 0, s.rot_deg_per_frame, s.trans_m_per_frame)
    # rendered before scenes were recorded: it is the room's
    synthetic.render_sequence(folder, s.frames, *s.render_size, seed=0, trajectory=walk)
    _render_walk(folder, walk, s)  # the same walk passes
    assert not (folder / "render.json").exists()
    for other in (
        replace(s, rot_deg_per_frame=0.2),
        replace(s, trans_m_per_frame=0.02),
        replace(s, render_size=(96, 72)),
        replace(s, scene="cluttered"),
    ):
        with pytest.raises(InputError, match="rendered with other settings"):
            prepare_data(tmp_path / "out", other)
    assert not (tmp_path / "out" / "data" / "raw").exists()  # refused before any dataset was made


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


def test_raw_zoomed_renders_the_rectified_pairs_cameras_without_the_turn(experiment, tmp_path):
    """bench/raw_zoomed.py: each rectified pair re-rendered from its source frames through its stored
    intrinsics with R0 = R1 = I; its images agree with the rendered truth as the pipeline's do, and
    differ from the rectified ones by the turn."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import raw_zoomed

    import weakrect

    out, _ = experiment
    frames = out / "data" / "frames" / "room"
    zoomed = raw_zoomed.zoomed_raw_dataset(out / "data" / "rectified", frames, tmp_path / "zoomed")
    assert "raw_zoomed.py" in json.loads((zoomed / "manifest.json").read_text())["derived"]
    assert not (tmp_path / "zoomed.partial").exists()
    with weakrect.open_dataset(zoomed) as z, weakrect.open_dataset(out / "data" / "rectified") as r:
        assert len(z) == len(r)
        differ = []
        for a, b in zip(z, r):
            np.testing.assert_array_equal(a.K, b.K)
            np.testing.assert_array_equal(a.R0, np.eye(3))
            assert (a.frame0, a.frame1) == (b.frame0, b.frame1) and a.image0.shape == b.image0.shape
            differ.append(np.abs(a.image0.astype(float) - b.image0).mean())
    assert max(differ) > 2.0, differ  # the turn is gone (grey levels)
    errors = _true_geometry_errors(zoomed, frames, (TINY.width, TINY.height))
    assert np.all(errors["truth"] < 0.5 * errors["no motion"]), errors
    assert np.median(errors["truth"]) < 0.95 * np.median(errors["constant depth"]), errors
    assert raw_zoomed.zoomed_raw_dataset(out / "data" / "rectified", frames, tmp_path / "zoomed") == zoomed  # kept


def test_raw_zoomed_turned_renders_the_rectified_pairs_through_their_turned_cameras(experiment, tmp_path):
    """bench/raw_zoomed.py --turned: each rectified pair rendered again through its turned cameras
    (the source pose turned by the stored R_i) matches the pipeline's warped frames to a fraction of
    a grey level, far closer than the pair without the turn, and keeps the stored R0 / R1."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import raw_zoomed

    import weakrect

    out, _ = experiment
    frames = out / "data" / "frames" / "room"
    rectified = out / "data" / "rectified"
    turned = raw_zoomed.zoomed_raw_dataset(rectified, frames, tmp_path / "turned", turned=True)
    assert "turned cameras" in json.loads((turned / "manifest.json").read_text())["derived"]
    with weakrect.open_dataset(turned) as t, weakrect.open_dataset(rectified) as r:
        assert len(t) == len(r)
        gaps = []
        for a, b in zip(t, r):
            np.testing.assert_array_equal(a.R0, b.R0)
            np.testing.assert_array_equal(a.R1, b.R1)
            assert not np.allclose(b.R0, np.eye(3), atol=1e-4)
            gaps.append([np.abs(x.astype(float) - y).mean() for x, y in ((a.image0, b.image0), (a.image1, b.image1))])
    # frames rendered through the turned camera, or warped into it: the same pixels up to resampling
    assert np.median(gaps) < 1.0 and np.max(gaps) < 3.0, gaps


def _blank_sequence(folder: Path, size: tuple[int, int], frames: int = 3) -> Path:
    import cv2

    folder.mkdir(parents=True)
    w, h = size
    np.savetxt(folder / "camera-intrinsics.txt", [[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]])
    for i in range(frames):
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), np.full((h, w, 3), 100, np.uint8))
    return folder


def test_the_pairs_size_follows_the_frames_aspect_unless_given(tmp_path):
    """Without --width / --height the pairs keep the frames' aspect at 96 px on the short side (the
    rendered walk: 128x96, as before); a size, given or chosen, that would stretch some sequence's
    frames past the filter's aspect limit (every pair rejected as aspect_distorted) is refused,
    naming the sequence and a size that fits it."""
    from weakrect.errors import InputError
    from weakrect.train.experiment import frame_sizes, training_size

    auto = ExperimentSettings()
    assert training_size(frame_sizes(None, auto), auto) == (128, 96)
    assert training_size({"a": (640, 480)}, auto) == (128, 96)
    assert training_size({"kitti": (1242, 375)}, auto) == (320, 96)
    assert training_size({"phone": (1080, 1920)}, auto) == (96, 168)
    assert training_size({"a": (1920, 1080), "b": (1280, 720)}, auto) == (168, 96)
    with pytest.raises(InputError, match=r"stored at 168x96 .* c \(640x480: try --width 128 --height 96\)"):
        training_size({"a": (1920, 1080), "b": (1280, 720), "c": (640, 480)}, auto)  # most are 16:9
    given = replace(auto, width=160, height=128)
    assert training_size({"a": (640, 480)}, given) == (160, 128)  # stretched 6.7 %: within the limit
    with pytest.raises(InputError, match=r"kitti \(1242x375: try --width 320 --height 96\)"):
        training_size({"a": (640, 480), "kitti": (1242, 375)}, given)

    root = tmp_path / "frames"
    _blank_sequence(root / "wide", (312, 96))
    _blank_sequence(root / "wide2", (624, 192))
    _blank_sequence(root / "square", (96, 96))
    sizes = frame_sizes(root, auto)
    assert sizes == {"wide": (312, 96), "wide2": (624, 192), "square": (96, 96)}
    with pytest.raises(InputError, match=r"square \(96x96: try --width 96 --height 96\)"):
        training_size(sizes, auto)  # the aspect of most sequences decides; the square one cannot fit it

    # the command refuses before anything is written
    for i in range(3):  # depth, so that the frames pass as held-out frames too
        (root / "wide" / f"frame-{i:06d}.depth.png").write_bytes(
            (root / "wide" / f"frame-{i:06d}.color.png").read_bytes()
        )
    runner = CliRunner()
    out = tmp_path / "out"
    args = ["experiment", str(out), "--frames", str(root / "wide"), "--eval", str(root / "wide")]
    result = runner.invoke(main, [*args, "--width", "128", "--height", "96"])
    assert result.exit_code == 2 and "try --width 312 --height 96" in result.output, result.output
    assert not out.exists()
    one = runner.invoke(main, [*args, "--width", "128"])
    assert one.exit_code == 2 and "give both --width and --height" in one.output


def test_an_input_without_a_kept_pair_is_refused_with_the_reasons(tmp_path):
    from weakrect.errors import InputError

    frames = _blank_sequence(tmp_path / "blank", (128, 96), frames=11)  # key frames 0, 5, 10: 3 pairs
    with pytest.raises(InputError, match="no colour frames with depth"):
        run_comparison(tmp_path / "early", ExperimentSettings(threads=1), frames, frames)  # --eval without depth
    assert not (tmp_path / "early" / "data").exists()  # refused before any dataset was made
    for i in range(11):
        (frames / f"frame-{i:06d}.depth.png").write_bytes((frames / f"frame-{i:06d}.color.png").read_bytes())
    with pytest.raises(InputError, match=r"no pair of .* was kept \(3 candidates: 3 too_few_matches;"):
        run_comparison(tmp_path / "out", ExperimentSettings(threads=1), frames, frames)


def test_the_protocol_scores_the_users_held_out_frames(tmp_path, monkeypatch):
    """``--protocol`` reaches every evaluation of every run (the curves' and the final one), and is
    refused for the rendered walk, whose depth is 7-Scenes' millimetres."""
    import weakrect.train.experiment as experiment

    seen = []
    real = experiment.evaluate

    def spy(*args, **kwargs):
        seen.append(kwargs["protocol"])
        return real(*args, **kwargs)

    with pytest.raises(ConfigError, match="--protocol scores --eval frames"):
        run_comparison(tmp_path / "r", replace(TINY, protocol="kitti"))
    with pytest.raises(ConfigError, match="unknown protocol"):
        run_comparison(tmp_path / "r", replace(TINY, protocol="scannet"))
    monkeypatch.setattr(experiment, "evaluate", spy)
    out = tmp_path / "out"
    data = experiment.prepare_data(out, TINY)
    run_one = experiment.run_one(out, "rectified", 0, data, replace(TINY, protocol="nyu"), None)
    assert seen == ["nyu"] * 2 and run_one["curve"]["step"] == [2, 4]  # step 2, then step 4 (also the final)


def _drop_frames(folder: Path, stems: list[str]) -> None:
    for stem in stems:
        for f in folder.glob(f"{stem}.*"):
            f.unlink()


def test_a_rerun_scored_otherwise_scores_the_finished_runs_again_or_is_refused(tmp_path):
    """Which held-out frames (folder, their files' names and sizes), ``eval_stride`` and ``protocol``
    decide whether a finished run's scores are reused: otherwise its curve and final metrics are
    scored again from its kept weights without training, or, where those are gone, the rerun is refused
    before any work, saying what changed."""
    import shutil

    from weakrect.errors import InputError
    from weakrect.train.evaluate import evaluate

    s = replace(TINY, arms=("rectified",), extra={"runtime": {"keep_checkpoints": True}})
    out = tmp_path / "o"
    first = run_comparison(out, s)
    (run,) = first["runs"]
    assert first["heldout"]["folder"] == "heldout" and first["heldout"]["stride"] == 2
    assert (first["heldout"]["num_frames"], first["heldout"]["num_scored"]) == (6, 3) and run["num_images"] == 3
    assert run["heldout"] == first["heldout"] and first["settings"]["eval_stride"] == 2
    folder = out / "runs" / "rectified-seed0"
    stamp = (folder / "model.pt").stat().st_mtime_ns

    def scores(frames: Path, stride: int) -> list[float]:
        weights = [folder / "checkpoints" / "step_0000002.pt", folder / "model.pt"]
        return [evaluate(w, frames, stride=stride, precision="fp32")["abs_rel"] for w in weights]

    half = tmp_path / "half"
    shutil.copytree(out / "heldout", half)
    _drop_frames(half, ["frame-000002", "frame-000006"])
    again = run_comparison(out, s, None, half)
    (rescored,) = again["runs"]
    assert again["heldout"]["folder"] == str(half.resolve()) and again["heldout"]["num_frames"] == 4
    assert again["data"]["eval"] == str(half) and rescored["heldout"] == again["heldout"]
    assert rescored["curve"] == {"step": [2, 4], "abs_rel": pytest.approx(scores(half, 2))}
    assert rescored["metrics"]["abs_rel"] == pytest.approx(scores(half, 2)[1]) != run["metrics"]["abs_rel"]
    assert rescored["seconds"] == run["seconds"] and (folder / "model.pt").stat().st_mtime_ns == stamp  # not trained
    # --eval-stride too: every frame of it now
    third = run_comparison(out, replace(s, eval_stride=1), None, half)
    assert third["heldout"]["num_scored"] == 4 and third["runs"][0]["num_images"] == 4
    assert third["runs"][0]["curve"]["abs_rel"] == pytest.approx(scores(half, 1))

    # an experiment recorded before held-out identities were: its folder and stride decide
    stored = json.loads((out / "results.json").read_text())
    for record in [stored, *stored["runs"]]:
        del record["heldout"]
    (out / "results.json").write_text(json.dumps(stored))
    (folder / "curve.json").write_text(json.dumps(json.loads((folder / "curve.json").read_text())["curve"]))
    back = run_comparison(out, s)  # the rendered held-out frames at stride 2, as at first
    assert back["runs"][0]["metrics"] == pytest.approx(run["metrics"]) and back["heldout"] == first["heldout"]
    assert back["runs"][0]["curve"]["step"] == run["curve"]["step"]
    assert back["runs"][0]["curve"]["abs_rel"] == pytest.approx(run["curve"]["abs_rel"])

    # without the weights of a curve's step, a rerun scored otherwise is refused before any work
    (folder / "checkpoints" / "step_0000002.pt").unlink()
    before = (out / "results.json").read_text()
    with pytest.raises(InputError, match=r"held-out frames heldout, now .*half; --eval-stride 2, now 1.*"):
        run_comparison(out, replace(s, eval_stride=1), None, half)
    with pytest.raises(InputError, match=r"--protocol 7scenes, now nyu.*rectified-seed0 \(steps 2\)"):
        run_comparison(out, replace(s, protocol="nyu"), None, out / "heldout")
    _drop_frames(out / "heldout", ["frame-000010"])  # the same folder, other frames
    with pytest.raises(InputError, match=r"the frames of heldout changed \(6 then, 5 now"):
        run_comparison(out, s, None, out / "heldout")
    assert (out / "results.json").read_text() == before and (folder / "model.pt").stat().st_mtime_ns == stamp


def _kitti_without_depth(frames: Path, root: Path) -> Path:
    """The rendered walk as KITTI odometry ships a sequence: image_2/, calib.txt and poses.txt, no depth."""
    import shutil

    seq = root / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    colour = sorted(frames.glob("*.color.png"))
    for i, f in enumerate(colour):
        shutil.copy(f, seq / "image_2" / f"{i:06d}.png")
    P = np.hstack([np.loadtxt(frames / "camera-intrinsics.txt"), np.zeros((3, 1))]).ravel()
    (seq / "calib.txt").write_text("".join(f"P{i}: {' '.join(map(str, P))}\n" for i in range(4)))
    poses = [np.loadtxt(str(f).replace(".color.png", ".pose.txt"))[:3].ravel() for f in colour]
    np.savetxt(seq / "poses.txt", poses)
    return root


def test_frames_with_poses_but_no_depth_profile_their_matches(experiment, tmp_path, monkeypatch):
    """KITTI odometry as shipped has poses but no depth, which ``weakrect stats`` needs for the ground
    truth's flows: the experiment decides before any work to profile the frames' matches, and runs.
    Its results.json records the rendered walk's settings as null (none was rendered); a rerun
    reuses its runs."""
    import weakrect.train.experiment as experiment_module

    fixture, _ = experiment
    kitti = _kitti_without_depth(fixture / "data" / "frames" / "room", tmp_path / "kitti")
    order = []
    for name in ("ground_truth_problem", "prepare_data"):
        real = getattr(experiment_module, name, None)

        def spy(*args, _real=real, _name=name, **kwargs):
            order.append(_name)
            return _real(*args, **kwargs)

        monkeypatch.setattr(experiment_module, name, spy, raising=False)
    s = replace(TINY, arms=("rectified",), steps=2)
    results = run_comparison(tmp_path / "o", s, kitti, fixture / "heldout")
    assert order == ["ground_truth_problem", "prepare_data"]
    flows = results["flows"]
    assert flows["source"] == "matches" and flows["num_pairs"] > 0 and flows["rot_flow_px"] > 0
    assert "fewer than two frames with both pose and depth" in flows["note"]
    assert results["runs"][0]["steps"] == 2
    settings = results["settings"]
    assert all(settings[k] is None for k in ("frames", "render_size", "rot_deg_per_frame", "walk", "heldout_frames"))
    assert (settings["every"], settings["eval_stride"]) == (TINY.every, 2)
    again = run_comparison(tmp_path / "o", s, kitti, fixture / "heldout")
    assert again["runs"] == results["runs"] and again["flows"] == flows


def test_the_flow_profile_is_skipped_with_a_note_where_stats_cannot_measure_it(tmp_path, monkeypatch, caplog):
    import weakrect.train.experiment as experiment_module
    from weakrect.errors import InputError
    from weakrect.train.experiment import flow_profile

    def unmatched(*args, **kwargs):
        raise InputError("no pair of key frames could be matched")

    monkeypatch.setattr(experiment_module, "_matched_stats", unmatched)
    with caplog.at_level("WARNING", logger="weakrect"):
        skipped = flow_profile(tmp_path, 5, without_truth="no depth")
    assert skipped == {"source": None, "every": 5, "skipped": "no pair of key frames could be matched"}
    assert "flow profile is skipped" in caplog.text
    assert "does not exist" in flow_profile(tmp_path / "none", 5)["skipped"]  # stats' own refusal


def test_experiment_takes_intrinsics_for_frames_without_them(tmp_path, monkeypatch):
    """The missing-intrinsics message offers --intrinsics: experiment has it, passed to preprocess
    (and to the sizing and the flow profile), for --frames only."""
    from weakrect.errors import InputError

    frames = _blank_sequence(tmp_path / "blank", (128, 96), frames=11)
    (frames / "camera-intrinsics.txt").unlink()
    for i in range(11):
        (frames / f"frame-{i:06d}.depth.png").write_bytes((frames / f"frame-{i:06d}.color.png").read_bytes())
    s = ExperimentSettings(threads=1)
    with pytest.raises(InputError, match="pass --intrinsics"):
        run_comparison(tmp_path / "a", s, frames, frames)
    K = np.array([[100.0, 0, 64], [0, 100, 48], [0, 0, 1]])
    with pytest.raises(InputError, match="no pair of .* was kept"):  # blank frames: discovered, preprocessed
        run_comparison(tmp_path / "b", s, frames, frames, intrinsics=K)
    manifest = json.loads((tmp_path / "b" / "data" / "rectified" / "manifest.json").read_text())
    assert [seq["intrinsics"] for seq in manifest["sequences"]] == ["--intrinsics"]

    seen = {}

    def fake(out, settings, *args, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr("weakrect.train.experiment.run_comparison", fake)
    runner = CliRunner()
    args = ["experiment", str(tmp_path / "c"), "--frames", str(frames), "--eval", str(frames)]
    runner.invoke(main, [*args, "--intrinsics", "100,100,64,48"])
    np.testing.assert_array_equal(seen["intrinsics"], K)
    alone = runner.invoke(main, ["experiment", str(tmp_path / "c"), "--intrinsics", "100,100,64,48"])
    assert alone.exit_code == 2 and "--intrinsics applies to --frames" in alone.output
    helped = runner.invoke(main, ["experiment", "--help"], terminal_width=200).output
    assert "--intrinsics" in helped and "--eval-stride" in helped and "every n-th held-out frame" in helped


def test_an_out_whose_datasets_came_from_other_frames_is_refused_without_offering_overwrite(tmp_path):
    """experiment has no --overwrite: an OUT whose datasets were made from other --frames is refused in
    its own words, before either dataset is made again."""
    from weakrect.errors import InputError

    a, b = (_blank_sequence(tmp_path / name, (128, 96), frames=11) for name in ("a", "b"))
    for folder in (a, b):
        for i in range(11):
            (folder / f"frame-{i:06d}.depth.png").write_bytes((folder / f"frame-{i:06d}.color.png").read_bytes())
    s = ExperimentSettings(threads=1)
    with pytest.raises(InputError, match="no pair of"):
        run_comparison(tmp_path / "out", s, a, a)  # both datasets made, with no pair
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "out" / "data").glob("*/manifest.json")}
    with pytest.raises(InputError, match="holds a dataset made from other frames .* use another OUT") as refused:
        run_comparison(tmp_path / "out", s, b, b)
    assert "--overwrite" not in str(refused.value)
    assert "were trained on it" not in str(refused.value)  # no run was: OUT holds none
    (tmp_path / "out" / "runs" / "raw-seed0").mkdir(parents=True)
    with pytest.raises(InputError, match="and the runs in .* were trained on it; use another OUT"):
        run_comparison(tmp_path / "out", s, b, b)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "out" / "data").glob("*/manifest.json")} == stamps
    result = CliRunner().invoke(main, ["experiment", str(tmp_path / "out"), "--frames", str(b), "--eval", str(b)])
    assert result.exit_code == 2 and "use another OUT" in result.output and "--overwrite" not in result.output


def test_one_seed_has_no_spread_between_seeds(experiment, tmp_path, monkeypatch):
    """With one seed the gap between raw and rectified cannot be weighed against a spread between
    seeds: both are null (and the command says so); with two they are measured."""
    from weakrect.train.experiment import summarise

    _, results = experiment
    verdict = results["summary"]["verdict"]
    assert verdict["seed_spread_abs_rel"] is None and verdict["gap_exceeds_spread"] is None
    assert verdict["gap_abs_rel"] is not None
    two = []
    for r in results["runs"]:
        for seed, delta in ((0, 0.0), (1, 0.01)):
            two.append({**r, "seed": seed, "metrics": {**r["metrics"], "abs_rel": r["metrics"]["abs_rel"] + delta}})
    measured = summarise(two)["verdict"]
    assert measured["seed_spread_abs_rel"] == pytest.approx(0.01)
    assert measured["gap_exceeds_spread"] == (measured["gap_abs_rel"] > 0.01)
    monkeypatch.setattr("weakrect.train.experiment.run_comparison", lambda *args, **kwargs: results)
    shown = CliRunner().invoke(main, ["experiment", str(tmp_path / "out")], terminal_width=200).output
    assert "gap_exceeds_spread: n/a (one seed: no spread between seeds)" in shown
    assert "held-out: 3 of the 6 frames of heldout scored (--eval-stride 2, --protocol 7scenes)" in shown


def test_an_interruption_before_any_finished_run_does_not_claim_a_results_file(tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("weakrect.train.experiment.run_comparison", interrupted)
    out = tmp_path / "out"
    early = CliRunner().invoke(main, ["experiment", str(out)])
    assert early.exit_code == 130 and "No run has finished yet" in early.output
    assert "Finished runs are kept" not in early.output
    out.mkdir()
    (out / "results.json").write_text("{}")
    later = CliRunner().invoke(main, ["experiment", str(out)])
    assert later.exit_code == 130 and f"Finished runs are kept in {out}/results.json" in later.output


def test_a_resumed_runs_curve_keeps_to_the_schedule(experiment, tmp_path):
    """An interruption saves a checkpoint off the --eval-every schedule; it is not a curve point, and
    the resumed run scores the steps it would have scored uninterrupted."""
    import signal

    from weakrect.train.experiment import run_one

    fixture, _ = experiment
    data = {"rectified": fixture / "data" / "rectified", "eval": fixture / "heldout"}

    def interrupt_at_3(event, **info):
        if event == "step" and info["step"] == 3:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C: the step finishes, a checkpoint is saved

    with pytest.raises(KeyboardInterrupt):
        run_one(tmp_path, "rectified", 0, data, TINY, interrupt_at_3)
    folder = tmp_path / "runs" / "rectified-seed0"
    assert load_checkpoint(folder / "checkpoints" / "last.pt")["step"] == 3
    stored = json.loads((folder / "curve.json").read_text())
    assert [c["step"] for c in (stored["curve"] if isinstance(stored, dict) else stored)] == [2]
    resumed = run_one(tmp_path, "rectified", 0, data, TINY, None)
    assert resumed["steps"] == 4 and resumed["curve"]["step"] == [2, 4]


def test_planarity_finds_the_share_of_a_view_on_one_plane_and_on_two():
    """bench/planarity.py: a view split between a wall and a slanted plane puts half its pixels on
    the largest plane and nearly all on the two; a bumpy surface puts few on any one plane."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import planarity

    h, w = 240, 320
    K = np.array([[250.0, 0, w / 2], [0, 250.0, h / 2], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    wall = 3.0 / (rays @ np.array([0.0, 0.0, 1.0]))  # z = 3 m
    slanted = np.array([0.6, 0.0, 0.8])
    tilted = 2.5 / (rays @ slanted)  # n . X = 2.5 m, turned 37 deg about the vertical
    depth = np.where(u < w / 2, wall, tilted)
    rng = np.random.default_rng(1)
    depth *= 1 + rng.normal(0, 0.003, depth.shape)  # sensor noise, well within the 3 % tolerance
    P = planarity.points(depth, K, 80)
    first = planarity.largest_plane(P, 0.03, np.random.default_rng(0))
    second = planarity.largest_plane(P[~first], 0.03, np.random.default_rng(0))
    assert 0.45 < first.mean() < 0.6, first.mean()
    assert (first.sum() + second.sum()) / len(P) > 0.95
    bumpy = 3.0 + 0.9 * np.sin(u / 17.0) * np.cos(v / 13.0)  # +-30 % of the depth in 80-110 px waves
    share = planarity.largest_plane(planarity.points(bumpy, K, 80), 0.03, np.random.default_rng(0)).mean()
    assert share < 0.3, share
