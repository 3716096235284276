"""Depth metrics on hand-made inputs, and reading evaluation frames in both layouts."""

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from weakrect.errors import InputError
from weakrect.train.evaluate import (
    PROTOCOLS,
    _reversal,
    _translation_figures,
    crop_mask,
    depth_metrics,
    disparity_correlation,
    find_frames,
    mean_metrics,
    read_depth,
)


def test_a_perfect_prediction_up_to_scale_scores_perfectly():
    gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    for pred in (gt, 2.5 * gt):
        m = depth_metrics(pred, gt)
        assert m["abs_rel"] == pytest.approx(0) and m["rmse"] == pytest.approx(0) and m["log10"] == pytest.approx(0)
        assert m["a1"] == m["a2"] == m["a3"] == 1


def test_disparity_correlation_tells_right_flat_and_inverted_depth():
    # a rendered frame's exact depth
    from weakrect import synthetic

    scene = synthetic.make_scene(0)
    pose = synthetic.handheld_trajectory(1, seed=0)[0]
    gt = synthetic.render_frame(scene, pose, synthetic.default_intrinsics(160, 120), 160, 120)[1]
    disp = 1.0 / gt
    for pred in (gt, 3.0 * gt):  # right, at any scale
        assert disparity_correlation(pred, gt) == pytest.approx(1.0)
    # near things put far: disparity c - 1/z; it scores worse than a constant depth
    inverted = 1.0 / (disp.max() + disp.min() - disp)
    assert disparity_correlation(inverted, gt) == pytest.approx(-1.0)
    assert depth_metrics(inverted, gt)["abs_rel"] > depth_metrics(np.ones_like(gt), gt)["abs_rel"]
    noisy = gt * np.exp(np.random.default_rng(0).normal(0, 0.3, gt.shape))
    assert 0.3 < disparity_correlation(noisy, gt) < 0.95
    assert disparity_correlation(np.full_like(gt, 2.0), gt) is None  # flat: no structure to correlate
    mask = np.zeros(gt.shape, bool)
    assert disparity_correlation(gt, gt, mask=mask) is None


def test_translation_figures_tell_a_constant_direction_from_one_that_follows_the_pairs():
    # unit translations of a walk that mostly moves to one side (as the rendered walk's pairs do)
    rng = np.random.default_rng(0)
    target = np.column_stack(
        [-1.0 + 0.4 * rng.normal(size=200), 0.2 * rng.normal(size=200), 0.5 * rng.normal(size=200)]
    )
    target /= np.linalg.norm(target, axis=1, keepdims=True)
    followed = _translation_figures(target, 0.01 * target)  # any scale
    assert followed["agree"] == 1.0 and followed["mean_cos"] == pytest.approx(1.0)
    assert followed["concentration"] == pytest.approx(followed["target_concentration"])
    assert 0.5 < followed["target_concentration"] < 0.95
    assert all(c == pytest.approx(1.0) for c in followed["corr"].values())
    # the same direction for every pair: concentration 1, no correlation, agreement by the targets' spread
    constant = _translation_figures(target, np.tile([0.0, 0.0, 0.01], (200, 1)))  # straight ahead
    assert constant["concentration"] == pytest.approx(1.0) and set(constant["corr"].values()) == {None}
    assert 0.35 < constant["agree"] < 0.65 and abs(constant["mean_cos"]) < 0.1
    # the sideways component reversed: anti-correlated on x only
    mirrored = _translation_figures(target, target * [-1.0, 1.0, 1.0])
    assert mirrored["corr"]["x"] == pytest.approx(-1.0)
    assert mirrored["corr"]["y"] == pytest.approx(1.0) and mirrored["corr"]["z"] == pytest.approx(1.0)
    assert mirrored["agree"] < 0.2


def test_reversal_tells_a_network_that_reads_the_order_of_the_frames_from_one_that_does_not():
    rng = np.random.default_rng(1)
    forward = rng.normal(size=(100, 3))
    # swapping the frames reverses the motion: the inverse of the swapped prediction is the forward one
    assert _reversal(forward, 0.5 * forward) == pytest.approx(1.0)
    # the same translation whichever frame comes first: its inverse points the other way
    assert _reversal(forward, -forward) == pytest.approx(-1.0)
    # unrelated predictions in the two orders
    assert abs(_reversal(forward, rng.normal(size=(100, 3)))) < 0.2


def test_metrics_by_hand():
    gt = np.array([1.0, 2.0, 4.0, 8.0])
    pred = np.array([1.0, 2.0, 2.0, 8.0])
    # median scaling: 3 / 2 -> [1.5, 3, 3, 12], capped at 10 m -> [1.5, 3, 3, 10]
    m = depth_metrics(pred, gt, max_depth=10.0)
    p = np.array([1.5, 3.0, 3.0, 10.0])
    assert m["abs_rel"] == pytest.approx(np.mean([0.5, 0.5, 0.25, 0.25]))
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean((gt - p) ** 2)))
    assert m["log10"] == pytest.approx(np.mean(np.abs(np.log10(gt) - np.log10(p))))
    assert m["sq_rel"] == pytest.approx(np.mean((gt - p) ** 2 / gt))
    assert m["rmse_log"] == pytest.approx(np.sqrt(np.mean(np.log(gt / p) ** 2)))
    # ratios 1.5, 1.5, 1.333, 1.25: none below 1.25, all below 1.5625
    assert (m["a1"], m["a2"], m["a3"]) == (0.0, 1.0, 1.0)


def test_invalid_and_far_ground_truth_is_ignored():
    gt = np.array([0.0, 2.0, 4.0, 65.535, np.nan])
    pred = np.array([9.0, 2.0, 4.0, 1.0, 3.0])
    m = depth_metrics(pred, gt, max_depth=10.0)
    assert m["abs_rel"] == pytest.approx(0) and m["a1"] == 1
    assert depth_metrics(pred, np.zeros(5)) is None
    means = mean_metrics([m, None, depth_metrics(np.array([1.0, 1.0]), np.array([1.0, 3.0]))])
    assert means["num_images"] == 2
    assert means["abs_rel"] == pytest.approx((0 + np.mean([1.0, 1 / 3])) / 2)


def test_frames_in_a_color_and_depth_folder(tmp_path):
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    for name in ("a", "b"):
        cv2.imwrite(str(tmp_path / "color" / f"{name}.jpg"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "a.png"), np.full((8, 8), 2500, np.uint16))
    np.save(tmp_path / "depth" / "b.npy", np.full((8, 8), 1.25, np.float32))
    frames = find_frames(tmp_path)
    assert [f.name for f in frames] == ["a", "b"]
    assert read_depth(frames[0].depth, 1000.0) == pytest.approx(np.full((8, 8), 2.5))
    assert read_depth(frames[1].depth, 1000.0) == pytest.approx(np.full((8, 8), 1.25))
    with pytest.raises(InputError):
        find_frames(tmp_path / "color")


def test_frames_of_a_kitti_sequence_with_its_depth_folder(tmp_path):
    """A KITTI sequence's image_2/ (else image_0/) beside depth/, matched by stem, as stats reads it."""
    (tmp_path / "image_2").mkdir()
    (tmp_path / "image_0").mkdir()
    (tmp_path / "depth").mkdir()
    for name in ("000000", "000001", "000002"):
        cv2.imwrite(str(tmp_path / "image_2" / f"{name}.png"), np.zeros((8, 8, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "image_0" / f"{name}.png"), np.zeros((8, 8), np.uint8))
    for name, metres in (("000000", 2.0), ("000002", 4.0)):  # 000001 has no depth: not scored
        cv2.imwrite(str(tmp_path / "depth" / f"{name}.png"), np.full((8, 8), metres * 256, np.uint16))
    frames = find_frames(tmp_path)
    assert [f.color.relative_to(tmp_path).as_posix() for f in frames] == ["image_2/000000.png", "image_2/000002.png"]
    assert read_depth(frames[1].depth, PROTOCOLS["kitti"].depth_scale) == pytest.approx(np.full((8, 8), 4.0))


def test_frames_beside_one_stacked_depth_npy(tmp_path):
    """SC-SfMLearner's nyu_test: color/ beside depth.npy, (frames, H, W) metres in the frames' order."""
    (tmp_path / "color").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "color" / f"{i:04d}.png"), np.zeros((8, 8, 3), np.uint8))
    stack = np.stack([np.full((8, 8), 1.0 + i, np.float32) for i in range(3)])
    stack[1, 0, 0] = 0.0  # no reading
    np.save(tmp_path / "depth.npy", stack)
    frames = find_frames(tmp_path)
    assert [f.name for f in frames] == ["0000", "0001", "0002"]
    for i, frame in enumerate(frames):
        depth = read_depth(frame.depth, 5000.0)  # metres: the PNG scale does not apply
        assert depth.dtype == np.float64 and np.nanmedian(depth) == pytest.approx(1.0 + i)
    assert (
        np.isnan(read_depth(frames[1].depth, 1.0)[0, 0]) and np.isfinite(read_depth(frames[1].depth, 1.0)).sum() == 63
    )
    np.save(tmp_path / "depth.npy", stack[:2])  # one map short
    with pytest.raises(InputError, match="holds 2 depth maps, but .* has 3 frames"):
        find_frames(tmp_path)
    np.save(tmp_path / "depth.npy", stack[0])  # not a stack
    with pytest.raises(InputError, match="not a stack of depth maps"):
        find_frames(tmp_path)
    np.save(tmp_path / "depth.npy", stack)
    for i in range(3):  # 2, 10, 1: natural order 1, 2, 10, plain order 1, 10, 2
        (tmp_path / "color" / f"{i:04d}.png").rename(tmp_path / "color" / f"{(2, 10, 1)[i]}.png")
    with pytest.raises(InputError, match="ambiguous"):
        find_frames(tmp_path)


def test_depth_pngs_must_be_16_bit_and_one_channel(tmp_path):
    """An 8-bit or colour PNG is a visualisation, not depth: refused, never scored as metres."""
    cv2.imwrite(str(tmp_path / "u8.png"), np.full((8, 8), 200, np.uint8))
    cv2.imwrite(str(tmp_path / "rgb.png"), np.dstack([np.full((8, 8), v, np.uint16) for v in (1000, 2000, 3000)]))
    cv2.imwrite(str(tmp_path / "grey3.png"), np.dstack([np.full((8, 8), 1500, np.uint16)] * 3))
    with pytest.raises(InputError, match="uint8"):
        read_depth(tmp_path / "u8.png", 1000.0)
    with pytest.raises(InputError, match="different channels"):
        read_depth(tmp_path / "rgb.png", 1000.0)
    assert read_depth(tmp_path / "grey3.png", 1000.0) == pytest.approx(np.full((8, 8), 1.5))


def test_seven_scenes_frames(seven_scenes):
    frames = find_frames(seven_scenes)
    assert len(frames) == 150 and frames[0].color.name == "frame-000000.color.jpg"
    depth = read_depth(frames[0].depth, 1000.0)
    assert depth.shape == (480, 640)
    valid = depth[(depth > 0.1) & (depth < 10)]
    assert valid.size > 0.5 * depth.size and 0.3 < np.median(valid) < 5


def test_kitti_protocol_is_gargs_crop_at_256_per_metre_to_80_m():
    kitti = PROTOCOLS["kitti"]
    assert (kitti.depth_scale, kitti.min_depth, kitti.max_depth) == (256.0, 1e-3, 80.0)
    mask = crop_mask((375, 1242), kitti.crop)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    # monodepth2 / SC-Depth: (np.array([0.40810811, 0.99189189, 0.03594771, 0.96405229]) * (h, h, w, w)).astype(int)
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)
    assert mask.sum() == (371 - 153) * (1197 - 44)


def test_nyu_protocol_is_the_eigen_crop_at_5000_per_metre():
    nyu = PROTOCOLS["nyu"]
    assert (nyu.depth_scale, nyu.min_depth, nyu.max_depth) == (5000.0, 0.1, 10.0)
    mask = crop_mask((480, 640), nyu.crop)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (45, 471, 41, 601) and mask.sum() == 426 * 560
    half = crop_mask((240, 320), nyu.crop).mean()  # the same crop at half size, to a pixel
    assert abs(half - mask.mean()) < 2 / 240
    assert crop_mask((480, 640), PROTOCOLS["7scenes"].crop) is None
    # the crop decides which pixels count: an error outside it does not
    gt = np.full((480, 640), 2.0)
    pred = gt.copy()
    pred[:40] = 7.0
    assert depth_metrics(pred, gt, mask=mask)["abs_rel"] == pytest.approx(0)
    assert depth_metrics(pred, gt)["abs_rel"] > 0.1


def test_files_that_are_not_checkpoints_are_bad_input(tmp_path):
    """Text, a truncated file and a whole pickled model (torch.save(model), as a Lightning checkpoint
    holds objects) are InputErrors naming the file (exit 2), not an unpickler's traceback."""
    import torch

    from weakrect.cli import main
    from weakrect.errors import InputError
    from weakrect.train.resnet import load_torchvision_state
    from weakrect.train.trainer import load_checkpoint

    text = tmp_path / "notes.pt"
    text.write_text("hello\n")
    module = tmp_path / "module.pt"
    torch.save(torch.nn.Linear(2, 2), module)
    cut = tmp_path / "cut.pt"
    torch.save({"conv1.weight": torch.zeros(3)}, cut)
    cut.write_bytes(cut.read_bytes()[:40])
    for path in (text, module, cut):
        with pytest.raises(InputError, match=f"cannot read checkpoint {path}"):
            load_checkpoint(path)
        with pytest.raises(InputError, match=f"cannot read pretrained weights {path}"):
            load_torchvision_state(path)
    with pytest.raises(InputError, match="save the model's state_dict") as refused:
        load_checkpoint(module)
    assert "weights_only" not in str(refused.value)  # torch's advice to load it unsafely is not passed on
    with pytest.raises(InputError, match="it is not a file torch.save wrote"):
        load_torchvision_state(text)
    frames = tmp_path / "frames"
    (frames / "color").mkdir(parents=True)
    (frames / "depth").mkdir()
    cv2.imwrite(str(frames / "color" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(frames / "depth" / "a.png"), np.full((8, 8), 1000, np.uint16))
    result = CliRunner().invoke(main, ["eval", str(module), str(frames)])
    assert result.exit_code == 2 and f"cannot read checkpoint {module}" in result.output
