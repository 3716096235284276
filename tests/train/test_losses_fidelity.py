"""The losses behave as the authors' references do (SC-SfMLearner-Release V1, sc_depth_pl V2): the
auto-mask, the edge-aware smoothness, both photometric directions, normalised images, and the ARN's
rectification, triplet and consistency terms (band, fallback, gradients). Small CPU cases only."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from weakrect import synthetic
from weakrect.errors import ConfigError
from weakrect.train import geometry, losses
from weakrect.train.config import build_config
from weakrect.train.data import IMAGE_MEAN, IMAGE_STD, denormalize, normalize
from weakrect.train.networks import RotationNet
from weakrect.train.trainer import training_losses

W, H = 64, 48
EULER = (0.03, -0.05, 0.02)  # the pure rotation of the rotated view, radians (rx, ry, rz)


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a)).float()


def _img(rgb):
    """A rendered uint8 (H, W, 3) frame as the networks see it: (1, 3, H, W), normalised."""
    return normalize(_t(rgb).permute(2, 0, 1)[None] / 255.0)


def _pose(R, t):
    return torch.cat([_t(R), _t(t)[:, None]], 1)[None]


@pytest.fixture(scope="module")
def views():
    """Frames 0 and 8 of a handheld trajectory (exact depth and pose), and frame 0 rotated in place
    by ``EULER`` (``X_rot = euler2mat(EULER) @ X_0``)."""
    scene = synthetic.make_scene(0)
    K = synthetic.default_intrinsics(W, H)
    poses = synthetic.handheld_trajectory(20, seed=0, trans_m_per_frame=0.01)
    (rgb0, d0), (rgb1, d1) = (synthetic.render_frame(scene, poses[i], K, W, H) for i in (0, 8))
    R, t = synthetic.relative_pose(poses[0], poses[8])
    R_rot = geometry.euler2mat(torch.tensor([EULER], dtype=torch.float64))[0].numpy()
    T_rot = poses[0].copy()
    T_rot[:3, :3] = poses[0][:3, :3] @ R_rot.T
    rgb_rot, _ = synthetic.render_frame(scene, T_rot, K, W, H)
    return {
        "i0": _img(rgb0),
        "i1": _img(rgb1),
        "i_rot": _img(rgb_rot),
        "d0": _t(d0)[None, None],
        "d1": _t(d1)[None, None],
        "K": _t(K)[None],
        "pose01": _pose(R, t),
        "pose10": _pose(R.T, -R.T @ t),
    }


def _cfg(**loss):
    return build_config(datasets=["unused"], out="unused", model={"arn": True}, loss=loss)


# --- normalisation ----------------------------------------------------------------------------------


def test_normalisation_is_the_references():
    x = torch.rand(2, 3, 5, 7, generator=torch.Generator().manual_seed(0))
    assert (IMAGE_MEAN, IMAGE_STD) == (0.45, 0.225)
    assert torch.allclose(normalize(x), (x - 0.45) / 0.225)
    assert float(normalize(torch.full((3, 1, 1), 0.45)).abs().max()) == 0
    assert torch.allclose(denormalize(normalize(x)), x, atol=1e-6)


def test_losses_act_on_normalised_values():
    """The L1 clamp, the SSIM constants and the edge weight see normalised values (no loss
    un-normalises): a raw difference of 0.5 is 2.2 normalised and clamps to 1."""
    a, b = torch.full((1, 3, 8, 8), 0.2), torch.full((1, 3, 8, 8), 0.7)
    l1 = losses.photometric_error(normalize(a), normalize(b), use_ssim=False)
    assert torch.allclose(l1, torch.ones_like(l1))
    assert torch.allclose(losses.photometric_error(a, b, use_ssim=False), torch.full_like(l1, 0.5))


# --- auto-mask and smoothness -----------------------------------------------------------------------


def test_auto_mask_keeps_what_warping_explains_and_drops_the_rest(views):
    g = torch.Generator().manual_seed(1)
    tgt = torch.randn(1, 3, 16, 16, generator=g)
    src = tgt.roll(3, -1)  # the unwarped source: clearly different
    good = tgt + 0.01 * torch.randn(tgt.shape, generator=g)  # a warp that explains the motion
    bad = tgt + 3 * (src - tgt)  # a warp worse than not warping at all
    assert float(losses.auto_mask(tgt, src, good).mean()) > 0.95
    assert float(losses.auto_mask(tgt, src, bad).mean()) < 0.05
    assert float(losses.auto_mask(tgt, tgt, tgt).sum()) == 0  # nothing to gain from warping
    # on the rendered pair at the true geometry most valid pixels are kept
    warp = geometry.inverse_warp(views["i1"], views["d0"], views["pose01"], views["K"], views["d1"])
    kept = losses.auto_mask(views["i0"], views["i1"], warp.image) * warp.valid
    assert float(kept.sum() / warp.valid.sum()) > 0.8


def test_auto_mask_clamp_is_v1s():
    """V1 compares its L1 clamped to 1 with the unclamped unwarped error; V2 compares both raw."""
    tgt = torch.zeros(1, 3, 4, 4)
    warped = torch.full_like(tgt, 3.0)  # error 3, clamped to 1
    source = torch.full_like(tgt, 2.0)  # error 2
    assert float(losses.auto_mask(tgt, source, warped, clamp=True).min()) == 1
    assert float(losses.auto_mask(tgt, source, warped, clamp=False).max()) == 0


def test_smoothness_costs_less_across_image_edges():
    depth = torch.ones(1, 1, 8, 16)
    depth[..., 8:] = 2.0  # a depth step between columns 7 and 8
    edge = torch.zeros(1, 3, 8, 16)
    edge[..., 8:] = 1.0  # an image edge at the same place
    flat = torch.full((1, 3, 8, 16), 0.5)
    at_edge = float(losses.smoothness_loss(depth, normalize(edge)))
    on_flat = float(losses.smoothness_loss(depth, normalize(flat)))
    step = 2.0 / 3.0 / 15  # normalised depths 2/3 and 4/3: one step per row, mean over 15 columns
    assert on_flat == pytest.approx(step, rel=1e-5)
    assert at_edge == pytest.approx(step * np.exp(-1.0 / 0.225), rel=1e-4)  # exp(-|grad|), normalised units
    assert at_edge < 0.05 * on_flat


# --- photometric and geometry terms -----------------------------------------------------------------


def test_photo_loss_counts_both_directions(views):
    v = views
    args = (v["i0"], v["i1"])
    poses = (v["pose01"], v["pose10"], v["K"])

    def photo(d0, d1, **kw):
        return float(losses.photo_and_geometry_loss(*args, d0, d1, *poses, use_dynamic_mask=False, **kw)[0])

    truth = photo(v["d0"], v["d1"])
    assert photo(v["d0"], 1.4 * v["d1"]) > 1.1 * truth  # only direction 1 <- 0 uses depth 1
    assert photo(1.4 * v["d0"], v["d1"]) > 1.1 * truth  # only direction 0 <- 1 uses depth 0
    # V1 (SC-SfMLearner): each direction's own mean over the pixels it keeps, the two averaged (its
    # sum, halved), so a direction that keeps fewer pixels weighs as much as the other
    a = losses.pairwise_terms(v["i0"], v["i1"], v["d0"], v["d1"], v["pose01"], v["K"], use_dynamic_mask=False)
    b = losses.pairwise_terms(v["i1"], v["i0"], v["d1"], v["d0"], v["pose10"], v["K"], use_dynamic_mask=False)
    each = [float((t.photo * t.mask).sum() / t.mask.sum()) for t in (a, b)]
    assert truth == pytest.approx(sum(each) / 2, rel=1e-5)
    joint = ((a.photo * a.mask).sum() + (b.photo * b.mask).sum()) / (a.mask.sum() + b.mask.sum())
    assert float(a.mask.sum()) != float(b.mask.sum()) and truth != pytest.approx(float(joint), rel=1e-5)


def test_min_optimize_keeps_the_better_direction_per_pixel(views):
    v = views
    d1 = 1.4 * v["d1"]
    both, _ = losses.photo_and_geometry_loss(v["i0"], v["i1"], v["d0"], d1, v["pose01"], v["pose10"], v["K"])
    best, _ = losses.photo_and_geometry_loss(
        v["i0"], v["i1"], v["d0"], d1, v["pose01"], v["pose10"], v["K"], min_optimize=True
    )
    a = losses.pairwise_terms(v["i0"], v["i1"], v["d0"], d1, v["pose01"], v["K"])
    b = losses.pairwise_terms(v["i1"], v["i0"], d1, v["d0"], v["pose10"], v["K"])
    pick_a = a.color <= b.color
    photo = torch.where(pick_a, a.photo, b.photo)
    mask = torch.where(pick_a, a.mask, b.mask)
    assert float(best) == pytest.approx(float((photo * mask).sum() / mask.sum()), rel=1e-5)
    assert float(best) < float(both)


def test_dynamic_mask_detach_stops_the_gradient_into_the_source_depth(views):
    v = views
    for detach in (True, False):
        d1 = v["d1"].clone().requires_grad_()
        terms = losses.pairwise_terms(v["i0"], v["i1"], v["d0"], d1, v["pose01"], v["K"], dynamic_mask_detach=detach)
        # the source depth reaches the photo term through the mask only
        reached = terms.photo.requires_grad and float(torch.autograd.grad(terms.photo.sum(), d1)[0].abs().sum()) > 0
        assert reached is not detach


def test_ssim_window_is_a_setting():
    g = torch.Generator().manual_seed(4)
    x, y = torch.rand(1, 3, 16, 16, generator=g), torch.rand(1, 3, 16, 16, generator=g)
    xp, yp = (F.pad(z, (3, 3, 3, 3), mode="reflect") for z in (x, y))
    mx, my = F.avg_pool2d(xp, 7, 1), F.avg_pool2d(yp, 7, 1)
    sx, sy = F.avg_pool2d(xp * xp, 7, 1) - mx**2, F.avg_pool2d(yp * yp, 7, 1) - my**2
    sxy = F.avg_pool2d(xp * yp, 7, 1) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    expected = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sx + sy + c2))
    assert torch.allclose(losses.ssim(x, y, 7), expected, atol=1e-5)
    assert not torch.allclose(losses.ssim(x, y, 3), expected, atol=1e-3)


# --- the ARN ------------------------------------------------------------------------------------------


class _Oracle(nn.Module):
    """An ARN that knows the answer for given input pairs (by identity) and says 0 otherwise."""

    def __init__(self, answers):
        super().__init__()
        self.answers = answers

    def forward(self, a, b):
        for x, y, rot in self.answers:
            if a is x and b is y:
                return rot.expand(a.shape[0], 3)
        return torch.zeros(a.shape[0], 3)


def _stub_model(views, rotation_net):
    """Depth: frame 0's true depth for every image; pose: the identity; rotation: ``rotation_net``."""
    depth = 1 / views["d0"]
    return SimpleNamespace(
        depth_net=lambda x: [depth.expand(x.shape[0], -1, -1, -1)],
        pose_net=lambda a, b: torch.zeros(a.shape[0], 6),
        rotation_net=rotation_net,
    )


def test_arn_rectifies_frame_1_by_the_predicted_rotation(views):
    """Frame 1 is frame 0 rotated by EULER: warped by the ARN's EULER it is frame 0 again, so the
    photometric loss at frame 0's depth and the identity pose is small; the inverse rotation (or
    swapped inputs) doubles the rotation instead."""
    i0, i_rot = views["i0"], views["i_rot"]
    euler = torch.tensor([EULER])
    cfg = _cfg(auto_mask=False)  # with the identity pose every pixel would look static

    def photo(answers):
        return float(training_losses(_stub_model(views, _Oracle(answers)), i0, i_rot, views["K"], cfg)["photo"])

    rectified = photo([(i0, i_rot, euler), (i_rot, i0, -euler)])
    unrectified = photo([])
    assert rectified < 0.4 * unrectified
    # the ARN's own convention: warping by -EULER leaves twice the rotation
    assert photo([(i0, i_rot, -euler), (i_rot, i0, euler)]) > unrectified


def test_stored_rotation_replaces_the_pose_networks(views):
    """``model.pose_rotation = "stored"``: the losses warp with the samples' R (here frame 0 rotated in
    place by EULER) and the pose network's translation; its rotation no longer counts. With the
    rotation given, frame 0's true depth and a zero translation explain the rotated view (in both
    directions of the loss: R one way, R^T back); the pose network's own identity rotation does not."""
    from weakrect.errors import ConfigError

    i0, i_rot = views["i0"], views["i_rot"]
    R = geometry.euler2mat(torch.tensor([EULER]))
    stored = build_config(datasets=["u"], out="u", model={"pose_rotation": "stored"}, loss={"auto_mask": False})
    learned = build_config(datasets=["u"], out="u", loss={"auto_mask": False})
    model = _stub_model(views, None)

    def photo(cfg, rotation=None):
        return float(training_losses(model, i0, i_rot, views["K"], cfg, R=rotation)["photo"])

    assert photo(stored, R) < 0.4 * photo(learned)
    assert photo(stored, torch.eye(3)[None]) == pytest.approx(photo(learned), rel=1e-5)
    assert photo(stored, R.transpose(1, 2)) > 2.5 * photo(stored, R)  # the inverse doubles the rotation
    with pytest.raises(ConfigError, match="stored rotation"):
        photo(stored)
    with pytest.raises(ConfigError, match="ARN"):
        build_config(datasets=["u"], out="u", model={"pose_rotation": "stored", "arn": True})


class _LinearARN(nn.Module):
    """A differentiable stand-in: ``bias + w * mean(a - b)``; keeps its outputs (with their grads)."""

    def __init__(self, bias):
        super().__init__()
        self.bias = nn.Parameter(torch.tensor(bias, dtype=torch.float32))
        self.w = nn.Parameter(torch.tensor(0.3))
        self.calls = []

    def forward(self, a, b):
        out = self.bias + self.w * (a - b).mean(dim=(1, 2, 3))[:, None]
        out.retain_grad()
        self.calls.append((a, b, out))
        return out


def _rectified(views, value):
    """A leaf rotation of ``value`` per angle and frame 1 warped by it (grads on both)."""
    rot = torch.full((1, 3), value, requires_grad=True)
    img1_rect, _ = geometry.rotation_warp(views["i1"], geometry.euler2mat(rot), views["K"])
    img1_rect.retain_grad()
    return rot, img1_rect


def test_consistency_inside_the_band_supervises_the_predicted_rotation(views):
    arn = _LinearARN([0.01, -0.02, 0.03])
    rot, img1_rect = _rectified(views, 0.05)
    out = losses.rotation_consistency_loss(
        arn, views["i1"], img1_rect, rot, views["K"], high=0.1, detach=True, fallback="random"
    )
    assert out.source == "predicted" and torch.equal(out.target, rot.detach())
    a, b, pred = arn.calls[-1]
    assert torch.equal(a, img1_rect) and b is views["i1"]  # arn(warped, frame 1) must give rot back
    assert float(out.loss.detach()) == pytest.approx(float((pred - rot).abs().mean().detach()))


def test_consistency_gradients_follow_the_reference_and_stop_where_detached(views):
    for detach in (False, True):
        arn = _LinearARN([0.01, -0.02, 0.03])
        rot, img1_rect = _rectified(views, 0.05)
        out = losses.rotation_consistency_loss(arn, views["i1"], img1_rect, rot, views["K"], detach=detach)
        out.loss.backward()
        assert float(arn.bias.grad.abs().sum()) > 0 and float(arn.w.grad.abs()) > 0  # the ARN learns
        for tensor in (rot, img1_rect):  # sc_depth_pl: gradients reach the target and the warped image
            reached = tensor.grad is not None and float(tensor.grad.abs().sum()) > 0
            assert reached is not detach


@pytest.mark.parametrize("value", [0.001, 0.2])
def test_consistency_outside_the_band_recovers_a_known_random_rotation(views, value):
    torch.manual_seed(0)
    arn = _LinearARN([0.0, 0.0, 0.0])
    rot, img1_rect = _rectified(views, value)
    out = losses.rotation_consistency_loss(
        arn, views["i1"], img1_rect, rot, views["K"], high=0.1, detach=True, fallback="random"
    )
    assert out.source == "random"
    assert float(out.target.abs().max()) <= 0.05 and not torch.allclose(out.target, rot.detach())
    a, b, pred = arn.calls[-1]
    expected, _ = geometry.rotation_warp(views["i1"], geometry.euler2mat(out.target), views["K"])
    assert torch.allclose(a, expected) and b is views["i1"]  # frame 1 warped by +target, then frame 1
    assert float(out.loss.detach()) == pytest.approx(float((pred - out.target).abs().mean().detach()))
    out.loss.backward()
    assert rot.grad is None and img1_rect.grad is None and float(arn.bias.grad.abs().sum()) > 0


def test_random_fallback_rotations_are_uniform_within_the_bound():
    torch.manual_seed(1)
    img = torch.rand(4000, 3, 4, 4)
    K = torch.tensor([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]]).expand(4000, 3, 3)
    rot = torch.zeros(4000, 3)
    out = losses.rotation_consistency_loss(lambda a, b: torch.zeros(a.shape[0], 3), img, img, rot, K, fallback="random")
    angles = out.target.flatten()
    assert float(angles.min()) >= -0.05 and float(angles.max()) < 0.05
    assert float(angles.min()) < -0.049 and float(angles.max()) > 0.049
    assert abs(float(angles.mean())) < 1e-3 and float(angles.std()) == pytest.approx(0.1 / np.sqrt(12), rel=0.03)


def test_consistency_below_the_threshold_is_the_references_constant(views):
    arn = _LinearARN([0.0, 0.0, 0.0])
    rot, img1_rect = _rectified(views, 0.01)
    out = losses.rotation_consistency_loss(arn, views["i1"], img1_rect, rot, views["K"])
    assert out.source == "constant" and out.target is None and float(out.loss) == pytest.approx(0.02)
    assert not out.loss.requires_grad
    # no upper bound by default: a large rotation is supervised by itself
    rot, img1_rect = _rectified(views, 0.3)
    assert losses.rotation_consistency_loss(arn, views["i1"], img1_rect, rot, views["K"]).source == "predicted"


@pytest.mark.parametrize("detach", [False, True])
def test_training_losses_wire_the_consistency_settings(views, detach):
    """Through the trainer: the consistency term reaches the first (rectifying) prediction only in
    the reference's undetached mode; the triplet term reaches it in both."""
    arn = _LinearARN([0.04, -0.05, 0.03])
    model = _stub_model(views, arn)
    cfg = _cfg(rot_consistency_detach=detach)
    terms = training_losses(model, views["i0"], views["i1"], views["K"], cfg)
    first = arn.calls[0][2]
    assert arn.calls[0][0] is views["i0"] and arn.calls[0][1] is views["i1"]
    terms["rot_consistency"].backward(retain_graph=True)
    reached = first.grad is not None and float(first.grad.abs().sum()) > 0
    assert reached is not detach
    first.grad = None
    terms["rot_triplet"].backward()
    assert float(first.grad.abs().sum()) > 0
    margin = cfg.loss.rot_triplet_margin
    assert margin == 0.05
    left, first = arn.calls[1][2].detach(), first.detach()
    expected = (left.abs() - first.abs() + margin).clamp(min=0).mean()
    assert float(terms["rot_triplet"].detach()) == pytest.approx(float(expected))


def test_rotation_head_is_unscaled_and_sees_half_resolution():
    """sc_depth_pl's RectifyNet: bilinear (align_corners) to (H // 2, W // 2), RotDecoder without
    the pose network's 0.01."""
    torch.manual_seed(0)
    net = RotationNet().eval()
    a, b = torch.randn(1, 3, 48, 64), torch.randn(1, 3, 48, 64)
    x = F.interpolate(torch.cat([a, b], 1), size=(24, 32), mode="bilinear", align_corners=True)
    with torch.no_grad():
        expected = net.head(net.squeeze(net.encoder(x)[-1])).mean(dim=(2, 3))
        assert torch.allclose(net(a, b), expected, atol=1e-6)


def test_both_recipes_are_settings():
    v1 = _cfg()  # the defaults: SC-SfMLearner's pair recipe
    assert (v1.loss.ssim_window, v1.loss.geometry_weight, v1.loss.smooth_weight) == (3, 0.5, 0.1)
    assert v1.loss.auto_mask_clamp and not v1.loss.dynamic_mask_detach and v1.loss.smooth_both_frames
    v2 = _cfg(
        ssim_window=7, auto_mask_clamp=False, dynamic_mask_detach=True, min_optimize=True, smooth_both_frames=False
    )
    assert v2.loss.rot_triplet_margin == 0.05 and (v2.loss.rot_triplet_weight, v2.loss.rot_consistency_weight) == (
        0.5,
        0.1,
    )
    with pytest.raises(ConfigError, match="ssim_window"):
        _cfg(ssim_window=4)


def test_coarser_scales_are_scored_at_full_size_and_smoothness_on_scale_0_only(views):
    """SC-SfMLearner's multi-scale loss: each coarser disparity is upsampled (nearest) to the images'
    size and its photometric and geometry terms are added to scale 0's; the smoothness is scale 0's
    alone, however many scales are scored."""
    i0, i1, K = views["i0"], views["i1"], views["K"]
    disp0 = 1 / views["d0"]
    h, w = disp0.shape[-2:]
    rng = torch.Generator().manual_seed(0)
    coarse = [disp0[..., :: 2**s, :: 2**s] * (1 + 0.3 * torch.rand(1, generator=rng)) for s in range(1, 4)]
    pyramid = [disp0] + coarse

    def model(scales):
        return SimpleNamespace(
            depth_net=lambda x: [d.expand(x.shape[0], -1, -1, -1) for d in scales],
            pose_net=lambda a, b: torch.tensor([[0.01, -0.002, 0.003, 0.002, -0.004, 0.001]]).expand(a.shape[0], 6),
            rotation_net=None,
        )

    def terms(scales, n):
        cfg = build_config(datasets=["unused"], out="unused", loss={"num_scales": n})
        return training_losses(model(scales), i0, i1, K, cfg)

    four, one = terms(pyramid, 4), terms(pyramid, 1)
    assert float(four["smooth"]) == float(one["smooth"])
    upsampled = [terms([F.interpolate(d, size=(h, w), mode="nearest")], 1) for d in coarse]
    for key in ("photo", "geometry"):
        expected = float(one[key]) + sum(float(t[key]) for t in upsampled)
        assert float(four[key]) == pytest.approx(expected, rel=1e-5)
