"""What made the ARN arm collapse (seed 1 of the experiment: the predicted rotation grew to 0.35 rad
per angle, the depth saturated at the nearest disparity, every pixel was masked, then NaN), each
as a check that fails on the broken version: the triplet's push towards larger rotations, bf16
geometry and disparity heads, and the geometry term's division at points behind the camera."""

import pytest
import torch

from weakrect import synthetic
from weakrect.train import geometry, losses
from weakrect.train.networks import DispResNet, PoseResNet, RotationNet

W, H = 64, 48


def _K(b=1):
    return torch.from_numpy(synthetic.default_intrinsics(W, H)).float()[None].repeat(b, 1, 1)


# --- the triplet loss ----------------------------------------------------------------------------


def test_the_reference_triplet_asks_for_ever_larger_rotations():
    """sc_depth_pl's hinge cannot be met where a pair turns less than the margin: its gradient on
    the rotation before rectification always points to a larger angle, and the ARN can lower the
    one after on its own (it tells a warped image by its borders). Free to do both, the predicted
    rotation of a pair that turned by 0.01 rad runs far past it; with ``detach_before`` it stays."""
    margin, true_rotation = 0.05, 0.01
    ends = {}
    for detach in (False, True):
        before = torch.tensor([[true_rotation] * 3], requires_grad=True)  # a correct ARN ...
        cheat = torch.zeros(1, 3, requires_grad=True)  # ... that may shift its answer on warped images
        optimiser = torch.optim.Adam([before, cheat], lr=1e-2)
        for _ in range(200):
            after = (true_rotation - before) + cheat  # what is left, as the ARN reports it
            loss = losses.rotation_triplet_loss(before, after, margin, detach_before=detach)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        ends[detach] = float(before.detach().abs().mean())
    assert ends[False] > 3 * true_rotation, ends
    assert ends[True] == pytest.approx(true_rotation, abs=0.01), ends


def test_a_detached_triplet_passes_no_gradient_into_the_rotation_before():
    before = torch.tensor([[0.01, -0.02, 0.0]], requires_grad=True)
    after = torch.tensor([[0.005, 0.01, 0.02]], requires_grad=True)
    losses.rotation_triplet_loss(before, after, 0.05).backward()
    # every component is inside the hinge: the reference pushes |before| up (gradient -sign / 3)
    assert torch.allclose(before.grad, torch.tensor([[-1.0, 1.0, 0.0]]) / 3)
    before.grad = after.grad = None
    value = losses.rotation_triplet_loss(before, after, 0.05, detach_before=True)
    value.backward()
    assert before.grad is None and torch.allclose(after.grad, torch.tensor([[1.0, 1.0, 1.0]]) / 3)
    assert float(value.detach()) == pytest.approx(float(losses.rotation_triplet_loss(before, after, 0.05).detach()))


# --- precision -------------------------------------------------------------------------------------


def test_warps_are_exact_under_bf16_autocast():
    """Half a pixel of shift (what a pair at this size says about depth) survives bf16 autocast:
    in bf16, pixel coordinates above 64 are rounded to 0.5 px and cos(0.03) to 1."""
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, H, W, generator=g)
    depth = 1 + 3 * torch.rand(2, 1, H, W, generator=g)
    pose = geometry.pose_vec2mat(torch.tensor([[0.01, -0.004, 0.02, 0.03, -0.02, 0.01]] * 2))
    rot = geometry.euler2mat(torch.tensor([[0.03, -0.05, 0.02]] * 2))
    expected = geometry.inverse_warp(img, depth, pose, _K(2), depth)
    expected_rot, _ = geometry.rotation_warp(img, rot, _K(2))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pose_b = geometry.pose_vec2mat(torch.tensor([[0.01, -0.004, 0.02, 0.03, -0.02, 0.01]] * 2))
        got = geometry.inverse_warp(img, depth.bfloat16(), pose_b, _K(2), depth)
        got_rot, _ = geometry.rotation_warp(img, geometry.euler2mat(torch.tensor([[0.03, -0.05, 0.02]] * 2)), _K(2))
        K_half = geometry.scale_intrinsics(_K(2), 0.5, 0.5)
    assert got.image.dtype == got.computed_depth.dtype == pose_b.dtype == K_half.dtype == torch.float32
    # depth.bfloat16() itself differs by up to 2^-8 relative: a few hundredths of a pixel here
    assert (got.image - expected.image).abs().max() < 0.05
    assert torch.allclose(got_rot, expected_rot, atol=1e-5)
    assert torch.allclose(got.computed_depth, expected.computed_depth, rtol=5e-3)


def test_network_heads_keep_fp32_and_their_gradient_under_bf16_autocast():
    """A disparity head driven near its top (sigmoid input 7) is not saturated and still has a
    gradient; in bf16 its sigmoid was exactly 1 (disparity 10.01 everywhere, no gradient)."""
    torch.manual_seed(0)
    net = DispResNet()
    with torch.no_grad():
        for conv in net.decoder.dispconv:
            conv.conv.weight.mul_(0.01)
            conv.conv.bias.fill_(7.0)
    x = torch.randn(2, 3, H, W)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        disp = net(x)[0]
        pose = PoseResNet()(x, x)
        rot = RotationNet()(x, x)
    assert disp.dtype == pose.dtype == rot.dtype == torch.float32
    assert float(disp.detach().min()) > 10.0 and float(disp.detach().max()) < 10.01 - 1e-4
    disp.mean().backward()
    assert float(net.decoder.dispconv[0].conv.bias.grad.abs()) > 1e-5


# --- the geometry term -------------------------------------------------------------------------------


def test_the_geometry_term_stays_finite_for_points_on_or_behind_the_source_camera():
    """A target point that lands on the source camera's plane (z = 0) projects nowhere; the source
    depth sampled there is 0 (zero padding), and |a - b| / (a + b) was 0 / 0. It is masked out, but
    NaN * 0 is NaN: the loss (and every gradient) became NaN."""
    depth = torch.full((1, 1, H, W), 2.0, requires_grad=True)
    src_depth = torch.full((1, 1, H, W), 2.0, requires_grad=True)
    img = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(1))
    for tz in (-2.0, -3.0):  # every point exactly on the source camera's plane, then behind it
        pose = torch.cat([torch.eye(3), torch.tensor([[0.0], [0.0], [tz]])], 1)[None]
        terms = losses.pairwise_terms(img, img, depth, src_depth, pose, _K(), use_auto_mask=False)
        geometry_term = terms.geometry.detach()
        assert bool(torch.isfinite(geometry_term).all()) and float(geometry_term.min()) >= 0
        assert float(geometry_term.max()) <= 1 and float(terms.mask.sum()) == 0
        photo, geo = losses.photo_and_geometry_loss(img, img, depth, src_depth, pose, pose, _K(), use_auto_mask=False)
        (photo + geo).backward()
        assert bool(torch.isfinite(depth.grad).all()) and bool(torch.isfinite(src_depth.grad).all())
        depth.grad = src_depth.grad = None


# --- the pose output's scale ---------------------------------------------------------------------


def test_pose_scale_multiplies_the_pose_output_and_must_be_positive():
    """``model.pose_scale`` (the references' 0.01 by default) is the factor on the pose network's
    output and nothing else: the same weights at 0.1 give ten times the motion."""
    from weakrect.errors import ConfigError
    from weakrect.train.config import PAIR_RECIPE, resolve_train_config
    from weakrect.train.trainer import SCDepth

    torch.manual_seed(0)
    reference, scaled = SCDepth(), SCDepth(pose_scale=0.1)
    scaled.load_state_dict(reference.state_dict())
    x, y = torch.randn(2, 3, H, W), torch.randn(2, 3, H, W)
    with torch.no_grad():
        base = reference.pose_net(x, y)
        torch.testing.assert_close(scaled.pose_net(x, y), 10 * base)
        torch.testing.assert_close(scaled.depth_net(x)[0], reference.depth_net(x)[0])
    assert reference.pose_net.scale == 0.01 and float(base.abs().max()) > 0
    base_cfg = {"datasets": ["d"], "out": "o"}
    assert resolve_train_config(PAIR_RECIPE, base_cfg).model.pose_scale == 0.01
    with pytest.raises(ConfigError, match="pose_scale"):
        resolve_train_config(PAIR_RECIPE, base_cfg, {"model": {"pose_scale": 0.0}})


def test_rotation_gain_multiplies_the_rotation_outputs_alone():
    """``model.rotation_gain`` (1 by default, the references' head) scales the pose network's three
    rotation outputs and leaves its translation, the depth network and the default model as they were."""
    from weakrect.errors import ConfigError
    from weakrect.train.config import PAIR_RECIPE, resolve_train_config
    from weakrect.train.trainer import SCDepth

    torch.manual_seed(0)
    reference, gained = SCDepth(), SCDepth(rotation_gain=5.0)
    gained.load_state_dict(reference.state_dict())
    x, y = torch.randn(2, 3, H, W), torch.randn(2, 3, H, W)
    with torch.no_grad():
        base, out = reference.pose_net(x, y), gained.pose_net(x, y)
    torch.testing.assert_close(out[:, :3], base[:, :3])
    torch.testing.assert_close(out[:, 3:], 5 * base[:, 3:])
    assert float(base[:, 3:].abs().max()) > 0
    base_cfg = {"datasets": ["d"], "out": "o"}
    cfg = resolve_train_config(PAIR_RECIPE, base_cfg, {"model": {"rotation_gain": 5.0}})
    assert SCDepth.from_config(cfg.model).pose_net.rotation_gain == 5.0
    assert resolve_train_config(PAIR_RECIPE, base_cfg).model.rotation_gain == 1.0
    with pytest.raises(ConfigError, match="rotation_gain"):
        resolve_train_config(PAIR_RECIPE, base_cfg, {"model": {"rotation_gain": -1.0}})
