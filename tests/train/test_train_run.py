"""`weakrect train` end to end on a small synthetic dataset: the loss falls, resume continues the
same run, Ctrl-C saves, ARN and pretrained weights load, the commands work."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from weakrect.cli import main
from weakrect.cli.train import eval_command, train_command
from weakrect.errors import ConfigError, InputError, OutputBusyError, Terminated, WeakrectError
from weakrect.io.lock import acquire_lock
from weakrect.train.evaluate import METRICS, evaluate, find_frames, read_depth
from weakrect.train.networks import PoseResNet, init_from_imagenet
from weakrect.train.resnet import ResNet18Encoder, load_torchvision_state
from weakrect.train.synthdata import synthetic_pair_dataset
from weakrect.train.trainer import build_config, load_checkpoint, train

W, H = 64, 48


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """The one place this module makes training data (see weakrect.train.synthdata)."""
    return synthetic_pair_dataset(tmp_path_factory.mktemp("train_data"), num_frames=28, width=W, height=H, gap=4)


def _config(synth, out, **overrides):
    # one thread: on a shared 2-core machine two OpenMP threads can run several times slower
    values = {
        "datasets": [str(synth["dataset"])],
        "out": str(out),
        "batch_size": 4,
        "num_workers": 0,
        "log_every": 1,
        "pretrained": "none",
        "precision": "fp32",
        "progress": False,
        "width": W,
        "height": H,
        "threads": 1,
    }
    values.update(overrides)
    return build_config(values)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(synth, tmp_path_factory):
    """One short run the tests below share: 36 steps of batch 4 at 64 x 48."""
    run = tmp_path_factory.mktemp("trained") / "run"
    return run, train(_config(synth, run, steps=36))


def test_training_lowers_the_loss(synth, trained, tmp_path):
    run, result = trained
    rows = [r for r in _metrics(run) if r["split"] == "train"]
    assert [r["step"] for r in rows] == list(range(1, 37))
    assert all({"loss", "photo", "geometry", "smooth"} <= set(r) for r in rows)
    first = sum(r["loss"] for r in rows[:6]) / 6
    last = sum(r["loss"] for r in rows[-6:]) / 6
    assert last < 0.85 * first, (first, last)
    assert result.step == 36 and load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 36
    config = json.loads((run / "config.json").read_text())
    assert (
        config["config"]["optim"]["lr"] == 1e-4
        and config["config"]["data"]["batch_size"] == 4
        and config["size"] == [W, H]
        and config["num_train_pairs"] == synth["num_pairs"]
    )
    assert config["precision"] == "fp32" and config["initialised_from"] == "none"
    scores = evaluate(run, synth["frames"], tmp_path / "eval.json", stride=4)
    assert set(METRICS) <= set(scores) and scores["num_images"] == 7
    assert 0 < scores["abs_rel"] < 1 and 0 < scores["constant_depth"]["abs_rel"] < 1
    # the weights are kept apart from the optimiser state: small to keep, and what eval reads
    model, state = run / "model.pt", run / "checkpoints" / "last.pt"
    assert scores["checkpoint"] == str(model) and load_checkpoint(model)["step"] == 36
    assert model.stat().st_size < 0.45 * state.stat().st_size
    assert evaluate(state, synth["frames"], stride=4)["abs_rel"] == pytest.approx(scores["abs_rel"], rel=1e-6)


def test_eval_reads_sc_sfmlearners_nyu_test_layout_as_the_same_frames(synth, trained, tmp_path):
    """color/ beside one depth.npy (frames x H x W, metres; SC-SfMLearner's nyu_test) scores as the
    same frames with their own depth PNGs do."""
    run, _ = trained
    frames = find_frames(synth["frames"])
    stacked = tmp_path / "nyu_test"
    (stacked / "color").mkdir(parents=True)
    depths = []
    for i, frame in enumerate(frames):
        shutil.copy(frame.color, stacked / "color" / f"{i:04d}{frame.color.suffix}")
        depths.append(np.nan_to_num(read_depth(frame.depth, 1000.0), nan=0.0).astype(np.float32))
    np.save(stacked / "depth.npy", np.stack(depths))
    names = [f.color.name for f in find_frames(stacked)]
    assert names[:2] == [f"0000{frames[0].color.suffix}", f"0001{frames[1].color.suffix}"]
    ours, theirs = evaluate(run, synth["frames"], stride=4), evaluate(run, stacked, stride=4)
    assert theirs["num_images"] == ours["num_images"] == 7
    for key in METRICS:
        assert theirs[key] == pytest.approx(ours[key], rel=1e-6), key


def test_eval_scores_sparse_depth_at_its_own_size(synth, trained, tmp_path):
    """Depth maps larger than the frames (sparse LiDAR-like points on every other row and column of a
    2x map) are scored at their own size, the prediction resized to them, not shrunk to the frames'
    size, which would keep none of the points."""
    run, _ = trained
    frames = find_frames(synth["frames"])[::4]
    sparse = tmp_path / "sparse"
    (sparse / "color").mkdir(parents=True)
    (sparse / "depth").mkdir()
    for frame in frames:
        shutil.copy(frame.color, sparse / "color" / f"{frame.name}.png")
        depth = cv2.resize(read_depth(frame.depth, 1000.0), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        points = np.zeros(depth.shape, np.uint16)
        points[1::2, 1::2] = np.nan_to_num(depth[1::2, 1::2] * 256).astype(np.uint16)
        cv2.imwrite(str(sparse / "depth" / f"{frame.name}.png"), points)
    dense = evaluate(run, synth["frames"], stride=4)
    scored = evaluate(run, sparse, depth_scale=256.0)
    assert scored["num_images"] == dense["num_images"] == len(frames)
    assert scored["abs_rel"] == pytest.approx(dense["abs_rel"], rel=0.1)


def test_datasets_stored_at_different_sizes_need_a_training_size(synth, tmp_path):
    other = synthetic_pair_dataset(tmp_path / "other", num_frames=20, width=80, height=60, gap=4)
    both = [str(synth["dataset"]), str(other["dataset"])]
    with pytest.raises(InputError, match=rf"different sizes \({W}x{H}: .*; 80x60: "):
        train(_config(synth, tmp_path / "run", steps=1, datasets=both, width=None, height=None))
    assert train(_config(synth, tmp_path / "run", steps=1, datasets=both)).step == 1  # at W x H, as asked


def test_resume_continues_the_same_run(synth, trained, tmp_path):
    split = tmp_path / "split"
    train(_config(synth, split, steps=3))
    with pytest.raises(ConfigError):  # an existing run is never overwritten
        train(_config(synth, split, steps=5))
    with pytest.raises(ConfigError):  # nor resumed with other training settings
        train(_config(synth, split, steps=5, resume=True, lr=1e-3))
    resumed = train(_config(synth, split, steps=5, resume=True, num_workers=2, worker_start_method="fork"))
    assert (resumed.start_step, resumed.step) == (3, 5)
    rows = _metrics(split)
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    # same samples, same state: steps 1-5 of the resumed run are those of the uninterrupted one
    for a, b in zip(_metrics(trained[0]), rows):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-3), a["step"]
    with pytest.raises(ConfigError):
        train(_config(synth, tmp_path / "nothing", steps=2, resume=True))
    record = (split / "config.json").read_text()
    with pytest.raises(ConfigError, match="past the 4 steps"):  # fewer steps than done: nothing changes
        train(_config(synth, split, steps=4, resume=True))
    assert (split / "config.json").read_text() == record


def test_resume_survives_a_rerun_of_preprocess_but_not_other_pairs(synth, tmp_path):
    """A rerun of ``preprocess`` that reuses every shard rewrites the manifest (the time it was
    written, the matching engine ``auto`` picked): the run still resumes, as an interrupted
    ``weakrect experiment`` does after remaking its datasets; a dataset of other pairs is refused."""
    import shutil

    from weakrect.dataset.manifest import load_manifest, write_manifest

    data = tmp_path / "data"
    shutil.copytree(synth["dataset"], data)
    run = tmp_path / "run"
    train(_config(synth, run, steps=2, datasets=[str(data)]))
    manifest = load_manifest(data)
    assert "fingerprint" in manifest
    manifest["created"] = "2030-01-01T00:00:00Z"
    manifest["options"] = {**manifest.get("options", {}), "matcher": "int8"}
    write_manifest(data, manifest)
    assert train(_config(synth, run, steps=3, resume=True, datasets=[str(data)])).step == 3
    manifest["fingerprint"] = "0" * 16  # made by another configuration or from other frames
    write_manifest(data, manifest)
    with pytest.raises(ConfigError, match="other datasets"):
        train(_config(synth, run, steps=4, resume=True, datasets=[str(data)]))


@pytest.mark.parametrize("signum, raised", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)])
def test_ctrl_c_and_sigterm_save_a_checkpoint_before_exiting(synth, tmp_path, signum, raised):
    """Ctrl-C, and SIGTERM (a cluster's time limit, ``timeout``), finish the step, save and raise."""
    run = tmp_path / "run"
    before = signal.getsignal(signum)

    def interrupt(step, terms):
        if step == 2:
            os.kill(os.getpid(), signum)

    with pytest.raises(raised) as info:
        train(_config(synth, run, steps=50), on_step=interrupt)
    assert isinstance(info.value, Terminated) == (signum == signal.SIGTERM)
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2
    assert signal.getsignal(signum) is before
    assert train(_config(synth, run, steps=3, resume=True)).step == 3


def test_sigterm_to_the_whole_process_group_saves_with_loader_workers(synth, tmp_path):
    """Slurm, systemd, ``docker stop`` and a terminal's hang-up signal the whole process group: the
    data loader's workers must leave the signal to the main process, which finishes the step and
    saves (exit 143), instead of dying, which torch's SIGCHLD handler turns into a loader error and
    exit 1 with no checkpoint."""
    run = tmp_path / "run"
    args = [str(synth["dataset"]), "--out", str(run), "--steps", "400", "--batch-size", "4", "--threads", "1"]
    args += ["--width", str(W), "--height", str(H), "--pretrained", "none", "--num-workers", "2"]
    args += ["--set", "runtime.log_every=1"]
    cmd = [sys.executable, "-c", "from weakrect.cli import main; main()", "train", *args]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if (run / "metrics.jsonl").is_file() and len(_metrics(run)) >= 3:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, out[-2000:]
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] >= 3


def test_a_second_run_into_a_busy_out_is_refused(synth, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    held = acquire_lock(run)  # as a run training there holds it
    with pytest.raises(OutputBusyError, match="--out"):
        train(_config(synth, run, steps=2))
    assert not (run / "config.json").exists()
    held.release()
    assert train(_config(synth, run, steps=2)).step == 2


def test_a_dataset_or_a_foreign_folder_is_refused_as_out(synth, tmp_path):
    with pytest.raises(InputError, match="dataset folder"):
        train(_config(synth, synth["dataset"], steps=1))
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("x")
    with pytest.raises(InputError, match="holds no training run"):
        train(_config(synth, notes, steps=1))
    assert sorted(p.name for p in notes.iterdir()) == ["todo.txt"]


def test_a_run_stopped_before_its_first_checkpoint_starts_again(synth, tmp_path):
    run = tmp_path / "run"
    train(_config(synth, run, steps=2))
    for resume in (False, True):
        shutil.rmtree(run / "checkpoints")
        (run / "model.pt").unlink()  # as a run killed before its first checkpoint leaves it
        result = train(_config(synth, run, steps=2, resume=resume))
        assert (result.start_step, result.step) == (0, 2)
        assert [r["step"] for r in _metrics(run) if r["split"] == "train"] == [1, 2]  # not the old rows too
    (run / "checkpoints" / "last.pt").unlink()  # weights without their training state: kept, refused
    with pytest.raises(ConfigError, match="already holds a training run"):
        train(_config(synth, run, steps=2))


def test_a_checkpoint_that_cannot_be_written_is_a_clear_error(synth, tmp_path, monkeypatch):
    """A full disk makes torch.save raise its own RuntimeError: it reaches the user as one message
    naming the file and the free space, with exit code 1."""

    def full(obj, f, *args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:778] . PytorchStreamWriter failed writing file data/3")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(WeakrectError, match=r"cannot write .*last\.pt: .*PytorchStreamWriter.* MiB free") as info:
        train(_config(synth, tmp_path / "run", steps=1))
    assert info.value.exit_code == 1 and not list((tmp_path / "run").rglob("*.pt"))


def test_arn_trains_with_its_rotation_losses(synth, tmp_path):
    run = tmp_path / "arn"
    train(_config(synth, run, steps=1, arn=True))
    row = _metrics(run)[-1]
    assert {"rot_triplet", "rot_consistency"} <= set(row)
    assert all(torch.isfinite(torch.tensor(row[k])) for k in ("loss", "rot_triplet", "rot_consistency"))
    state = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    assert any(k.startswith("rotation_net.encoder.conv1") for k in state)


def test_the_arns_random_fallback_resumes_exactly(synth, tmp_path):
    """The fallback's rotations come from the run's own generator, kept in the checkpoint: a run
    stopped after step 2 and resumed draws at steps 3-4 what the uninterrupted run drew (with torch's
    global generator, reseeded at every start, it drew step 1's rotations again)."""
    random_always = {"arn": True, "rot_consistency_min": 10.0, "rot_consistency_fallback": "random"}
    whole, split = tmp_path / "whole", tmp_path / "split"
    train(_config(synth, whole, steps=4, **random_always))
    train(_config(synth, split, steps=2, **random_always))
    state = load_checkpoint(split / "checkpoints" / "last.pt")["rng"]
    assert isinstance(state, torch.Tensor) and state.dtype == torch.uint8
    torch.manual_seed(123)  # what torch's global generator holds has no say
    train(_config(synth, split, steps=4, resume=True, **random_always))
    a, b = ([r["rot_consistency"] for r in _metrics(run) if r["split"] == "train"] for run in (whole, split))
    assert len(a) == len(b) == 4 and b == pytest.approx(a, rel=1e-4)


def test_two_datasets_with_a_validation_sequence(synth, tmp_path):
    other = synthetic_pair_dataset(
        tmp_path / "other", num_frames=16, width=W, height=H, seed=1, gap=4, sequence="other"
    )
    run = tmp_path / "run"
    train(_config(synth, run, steps=1, val_fraction=0.5, datasets=[str(synth["dataset"]), str(other["dataset"])]))
    info = json.loads((run / "config.json").read_text())
    assert sorted([info["num_train_pairs"], info["num_val_pairs"]]) == sorted([synth["num_pairs"], other["num_pairs"]])
    val = [r for r in _metrics(run) if r["split"] == "val"]
    assert len(val) == 1 and val[0]["step"] == 1 and {"loss", "photo", "geometry", "smooth"} <= set(val[0])


def test_a_validation_fraction_with_one_sequence_says_it_gives_no_validation(synth, tmp_path, caplog):
    train(_config(synth, tmp_path / "run", steps=1, val_fraction=0.5))
    assert any("gives no validation pairs" in r.getMessage() and "have 1;" in r.getMessage() for r in caplog.records)
    assert not [r for r in _metrics(tmp_path / "run") if r["split"] == "val"]


def test_pretrained_resnet18_weights_load_into_both_encoders(tmp_path):
    # a state dict in torchvision's resnet18 format, classifier included
    source = ResNet18Encoder(3)
    for p in source.parameters():
        torch.nn.init.normal_(p)
    state = dict(source.state_dict(), **{"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)})
    torch.save(state, tmp_path / "resnet18.pth")
    loaded = load_torchvision_state(tmp_path / "resnet18.pth")
    depth_encoder, pose = ResNet18Encoder(3), PoseResNet()
    init_from_imagenet(loaded, pose)
    from weakrect.train.resnet import load_pretrained

    load_pretrained(depth_encoder, loaded)
    assert torch.equal(depth_encoder.layer3[1].conv2.weight, source.layer3[1].conv2.weight)
    w3 = source.conv1.weight
    assert torch.allclose(pose.encoder.conv1.weight, torch.cat([w3, w3], 1) / 2)
    # a stack of two equal images gives the 3-channel response
    x = torch.rand(1, 3, 32, 32)
    assert torch.allclose(
        torch.nn.functional.conv2d(torch.cat([x, x], 1), pose.encoder.conv1.weight, stride=2, padding=3),
        torch.nn.functional.conv2d(x, w3, stride=2, padding=3),
        atol=1e-4,
    )
    torch.save({"not": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(InputError, match="no conv1.weight beside bn1 and layer1 under any prefix"):
        load_torchvision_state(tmp_path / "other.pth")
    # the ResNet of other trainers' files: DataParallel's module. prefix under "model", SC-Depth's depth
    # network (its encoder's torchvision ResNet under encoder.encoder., beside its decoder), a weakrect
    # run's model.pt (the depth encoder's: a single image's ResNet)
    wrapped = {
        "model.pth": {"model": {f"module.{k}": v for k, v in state.items()}, "epoch": 3},
        "dispnet.pth": {"state_dict": {**{f"encoder.encoder.{k}": v for k, v in state.items()}, "decoder.w": w3}},
        "weakrect.pt": {
            "weights": {
                **{f"depth_net.encoder.{k}": v for k, v in state.items()},
                **{f"pose_net.encoder.{k}": v + 1 for k, v in state.items()},
                "pose_net.encoder.conv1.weight": torch.zeros(64, 6, 7, 7),  # two images: not this one
            },
            "step": 1,
        },
    }
    for name, content in wrapped.items():
        torch.save(content, tmp_path / name)
        got = load_torchvision_state(tmp_path / name)
        assert set(got) == set(state) and all(torch.equal(got[k], state[k]) for k in state), name


def test_eval_warns_when_the_ground_truth_is_read_in_other_units(synth, trained, caplog):
    """Depth read at the wrong scale (here mm as 333 per metre: three times too far) leaves most of it
    beyond the protocol's cap, where the metrics silently ignore it: eval says what share it scored
    and warns below half."""
    run = trained[0]
    right = evaluate(run, synth["frames"], stride=9)
    assert right["gt_in_range"] > 0.95 and "depth pixels lie in" not in caplog.text
    with caplog.at_level("WARNING", logger="weakrect"):
        wrong = evaluate(run, synth["frames"], stride=9, depth_scale=333.0)
    assert wrong["gt_in_range"] < 0.5
    shown = f"only {100 * wrong['gt_in_range']:.0f} % of the ground truth's depth pixels lie in (0.1, 10) m"
    assert shown in caplog.text


def test_eval_names_what_it_could_not_score(synth, trained, tmp_path, caplog):
    """A colour frame without a depth map, one whose depth has no valid pixel, and depth read in the
    wrong units left no trace but the image count (or "no ground-truth depth" when nothing scored);
    a network whose depth is not finite was blamed on the ground truth."""
    run = trained[0]
    frames = find_frames(synth["frames"])[:4]
    folder = tmp_path / "frames"
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i, frame in enumerate(frames):
        shutil.copy(frame.color, folder / "color" / f"{frame.name}.png")
        depth = (np.nan_to_num(read_depth(frame.depth, 1000.0)) * 1000).astype(np.uint16)
        if i != 1:  # frame 1 has no depth map
            cv2.imwrite(str(folder / "depth" / f"{frame.name}.png"), depth * (i != 2))  # frame 2's is all 0
    with caplog.at_level("WARNING", logger="weakrect"):
        result = evaluate(run, folder, depth_scale=1000.0)
    assert result["num_images"] == 2
    assert f"1 of 4 colour frames in {folder} have no depth map and are not scored (color/{frames[1].name}.png)" in (
        caplog.text
    )
    assert f"scored 2 of 3 frames: 1 have no ground-truth depth in (0.1, 10) m ({frames[2].name})" in caplog.text
    with pytest.raises(InputError, match=r"the depth read lies in [\d.]+-[\d.]+ m \(5th-95th percentile, median"):
        evaluate(run, folder, depth_scale=1.0)  # millimetres read as metres: none in (0.1, 10) m
    broken = torch.load(run / "model.pt", weights_only=True)
    broken["weights"]["depth_net.encoder.conv1.weight"].fill_(float("nan"))
    torch.save(broken, tmp_path / "nan.pt")
    with pytest.raises(
        WeakrectError, match="predicts non-finite depth everywhere on every frame .*: its training diverged"
    ):
        evaluate(tmp_path / "nan.pt", folder, depth_scale=1000.0)


def test_eval_warns_of_frames_it_squeezes_and_depth_of_another_aspect(synth, trained, tmp_path, caplog):
    run = trained[0]  # trained at 64 x 48
    frame = find_frames(synth["frames"])[0]
    folder = tmp_path / "portrait"
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    depth = (np.nan_to_num(read_depth(frame.depth, 1000.0)) * 1000).astype(np.uint16)
    colour = np.ascontiguousarray(np.rot90(cv2.imread(str(frame.color))))  # portrait
    h, w = colour.shape[:2]
    cv2.imwrite(str(folder / "color" / "a.png"), colour)
    cv2.imwrite(str(folder / "depth" / "a.png"), cv2.resize(depth, (w, h // 2), interpolation=cv2.INTER_NEAREST))
    with caplog.at_level("WARNING", logger="weakrect"):
        evaluate(run, folder, depth_scale=1000.0)
    assert f"a is {w}x{h} (aspect 0.75) but the network was trained at aspect 1.33" in caplog.text
    assert f"a: its depth map is {w}x{h // 2} and its colour frame {w}x{h}, another aspect" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="weakrect"):
        evaluate(run, synth["frames"], stride=9)
    assert "aspect" not in caplog.text


def test_train_and_eval_commands(synth, trained, tmp_path):
    out = tmp_path / "scores.json"
    runner = CliRunner()
    result = runner.invoke(
        train_command,
        [
            str(synth["dataset"]),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "1",
            "--batch-size",
            "4",
            "--num-workers",
            "0",
            "--width",
            str(W),
            "--height",
            str(H),
            "--no-progress",
            "--threads",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "steps 0 -> 1" in result.output and (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
    result = runner.invoke(eval_command, [str(trained[0]), str(synth["frames"]), "--out", str(out), "--stride", "9"])
    assert result.exit_code == 0, result.output
    scores = json.loads(out.read_text())
    assert set(METRICS) <= set(scores) and set(METRICS) <= set(scores["constant_depth"]) and scores["step"] == 36
    assert "abs_rel" in result.output
    # --pairs adds the pose network's motion on the run's own pairs
    result = runner.invoke(
        eval_command,
        [str(trained[0]), str(synth["frames"]), "--out", str(out), "--stride", "9", "--pairs", str(synth["dataset"])],
    )
    assert result.exit_code == 0, result.output
    motion = json.loads(out.read_text())["motion"]
    assert motion["num_pairs"] == synth["num_pairs"] and 0 <= motion["translation"]["agree"] <= 1
    assert "predicted translation within 90 deg" in result.output and "yaw" not in motion["pose_rotation"]
    assert 0 <= motion["translation"]["concentration"] <= 1 + 1e-9 and set(motion["translation"]["corr"]) == {
        "x",
        "y",
        "z",
    }
    assert "predicted directions' concentration" in result.output
    assert -1 - 1e-9 <= motion["translation"]["reversal"] <= 1 + 1e-9 and "the frames swapped" in result.output
    bad = runner.invoke(main, ["eval", str(trained[0]), str(synth["frames"]), "--pairs", str(tmp_path)])
    assert bad.exit_code == 2 and "is not a weakrect dataset" in bad.output, bad.output
    help_text = runner.invoke(train_command, ["--help"], terminal_width=240).output
    for shown in (
        "[data.batch_size; default: 8]",
        "[optim.lr; default: 0.0001]",
        "[model.arn; default: false]",
        "[loss.smooth_weight; default: 0.1]",
        "[loss.geometry_weight; default: 0.5]",
    ):
        assert shown in help_text
    eval_help = runner.invoke(eval_command, ["--help"], terminal_width=240).output
    assert "--protocol [7scenes|nyu|kitti]" in eval_help
    assert "[default: (the protocol's: 10, kitti 80); x>0]" in eval_help


def test_a_diverged_run_points_to_a_checkpoint_it_can_resume_from(synth, tmp_path, monkeypatch):
    """An update that diverges (here the third: it leaves a weight infinite, as a too large step
    does) gives a NaN loss only at the next step; the checkpoint saved right after it held those
    weights, though the error called it "the last checkpoint". The checkpoint it replaced is now kept
    until the next step's loss is finite, and put back when it is not, so the one the error names
    is one to resume from; the suspect one is kept aside."""
    real_step, calls = torch.optim.Adam.step, []

    def step(self, *args, **kwargs):
        out = real_step(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 3:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("inf"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    run = tmp_path / "run"
    with pytest.raises(WeakrectError, match="the loss is nan at step 4") as failed:
        train(_config(synth, run, steps=8, checkpoint_every=1))
    assert "last.pt (step 2); step 3's, whose weights gave this loss, is kept as" in str(failed.value)
    saved = load_checkpoint(run / "checkpoints" / "last.pt")
    assert saved["step"] == 2 and all(torch.isfinite(v).all() for v in saved["model"].values() if v.is_floating_point())
    suspect = load_checkpoint(run / "checkpoints" / "last.diverged.pt")  # kept, not lost
    assert suspect["step"] == 3 and not all(torch.isfinite(v).all() for v in suspect["model"].values())
    assert load_checkpoint(run / "model.pt")["step"] == 2 and not list(run.rglob("*.previous.pt"))
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    assert np.isfinite(evaluate(run, synth["frames"], stride=9)["abs_rel"])  # RUN/model.pt: step 2's
    resumed = train(_config(synth, run, steps=4, checkpoint_every=1, resume=True))
    assert resumed.start_step == 2 and resumed.step == 4


def test_eval_refuses_an_out_it_cannot_write_before_scoring(synth, trained, tmp_path, monkeypatch):
    import weakrect.train.evaluate as evaluation

    scored = []
    monkeypatch.setattr(evaluation, "depth_metrics", lambda *a, **k: scored.append(1))
    (tmp_path / "taken").mkdir()
    with pytest.raises(InputError, match="--out .*taken: a folder"):
        evaluate(trained[0], synth["frames"], tmp_path / "taken")
    assert scored == []  # refused before any frame was scored (it failed after all of them)
    (tmp_path / "afile").write_text("")
    with pytest.raises(InputError, match="its folder cannot be made"):  # was a bare FileExistsError
        evaluate(trained[0], synth["frames"], tmp_path / "afile" / "scores.json")


def test_a_few_non_finite_pixels_are_a_warning_not_a_diverged_network(synth, trained, monkeypatch, caplog):
    import weakrect.train.evaluate as evaluation

    real = evaluation.DepthPredictor.__call__

    def one_bad_pixel(self, rgb, shape=None):
        depth = real(self, rgb, shape)
        depth[0, 0] = np.nan
        return depth

    monkeypatch.setattr(evaluation.DepthPredictor, "__call__", one_bad_pixel)
    with caplog.at_level("WARNING", logger="weakrect"):
        result = evaluate(trained[0], synth["frames"], stride=9)
    assert np.isfinite(result["abs_rel"]) and result["num_images"] >= 3
    assert "predicts non-finite depth on" in caplog.text and "those pixels are not scored" in caplog.text
    assert "no ground-truth depth" not in caplog.text


def test_a_dataset_given_twice_is_said(synth, tmp_path, caplog):
    twice = [str(synth["dataset"]), str(synth["dataset"]) + "/"]
    with caplog.at_level("WARNING", logger="weakrect"):
        result = train(_config(synth, tmp_path / "run", steps=1, datasets=twice))
    assert f"{os.path.realpath(synth['dataset'])} is given 2 times" in caplog.text
    assert result.num_pairs == 2 * len(find_pairs(synth))


def find_pairs(synth):
    from weakrect.dataset.reader import list_pairs

    return list_pairs([synth["dataset"]])


def test_resume_of_a_run_that_is_not_there_makes_nothing(synth, tmp_path):
    with pytest.raises(ConfigError, match="--resume: .*missing does not exist"):
        train(_config(synth, tmp_path / "missing", steps=1, resume=True))
    assert not (tmp_path / "missing").exists()  # it left missing/.weakrect/ (its lock) behind


def test_a_run_that_dies_after_a_checkpoint_resumes_from_it(synth, tmp_path, monkeypatch):
    """The checkpoint is on disk as soon as its step ends (the one it replaced kept beside it until
    the next step's loss is finite): a run that dies right after it resumes from it, and the resumed
    run's first finite loss settles it."""
    import weakrect.train.trainer as trainer

    real, calls = trainer.training_losses, []

    def dies_at_the_fifth(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise RuntimeError("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer, "training_losses", dies_at_the_fifth)
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match="killed"):
        train(_config(synth, run, steps=8, checkpoint_every=2))
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 4
    assert load_checkpoint(run / "checkpoints" / "last.previous.pt")["step"] == 2  # until step 5's loss
    monkeypatch.setattr(trainer, "training_losses", real)
    resumed = train(_config(synth, run, steps=6, checkpoint_every=2, resume=True))
    assert resumed.start_step == 4 and resumed.step == 6 and not list(run.rglob("*.previous.pt"))
