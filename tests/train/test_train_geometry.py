"""Warps, SSIM, losses and K-consistent augmentation, checked on the exact synthetic scene."""

import numpy as np
import pytest
import torch

from weakrect import synthetic
from weakrect.train import geometry, losses
from weakrect.train.data import Augmentation, flip_horizontal, resize, scale_and_crop

W, H = 128, 96


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a)).float()


def _img(rgb):
    return _t(rgb).permute(2, 0, 1)[None] / 255.0


def _pose(R, t):
    return torch.cat([_t(R), _t(t)[:, None]], 1)[None]


@pytest.fixture(scope="module")
def views():
    """Two rendered views 8 frames apart (about 8 cm, 2 degrees) with exact depth and pose."""
    scene = synthetic.make_scene(0)
    K = synthetic.default_intrinsics(W, H)
    poses = synthetic.handheld_trajectory(20, seed=0, trans_m_per_frame=0.01)
    (rgb0, d0), (rgb1, d1) = (synthetic.render_frame(scene, poses[i], K, W, H) for i in (0, 8))
    R, t = synthetic.relative_pose(poses[0], poses[8])
    return {"scene": scene, "K": K, "T0": poses[0], "rgb0": rgb0, "rgb1": rgb1, "d0": d0, "d1": d1, "R": R, "t": t}


def test_identity_pose_warp_reproduces_the_image_for_any_depth():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 24, 32, generator=g)
    depth = 0.5 + 5 * torch.rand(2, 1, 24, 32, generator=g)
    K = _t(synthetic.default_intrinsics(32, 24))[None].repeat(2, 1, 1)
    pose = torch.cat([torch.eye(3), torch.zeros(3, 1)], 1)[None].repeat(2, 1, 1)
    warp = geometry.inverse_warp(img, depth, pose, K, depth)
    assert torch.allclose(warp.image, img, atol=1e-5)
    assert bool((warp.valid == 1).all())
    assert torch.allclose(warp.computed_depth, depth, rtol=1e-5)
    assert torch.allclose(warp.projected_depth, depth, atol=1e-3)


def test_ssim_of_an_image_with_itself_is_one():
    img = torch.rand(1, 3, 20, 30, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(losses.ssim(img, img), torch.ones_like(img), atol=1e-5)
    assert float(losses.ssim(img, 1 - img).mean()) < 0.5
    assert float(losses.photometric_error(img, img).abs().max()) < 1e-5


def test_photometric_loss_is_near_zero_at_the_true_depth_and_larger_elsewhere(views):
    i0, i1 = _img(views["rgb0"]), _img(views["rgb1"])
    d0, d1 = _t(views["d0"])[None, None], _t(views["d1"])[None, None]
    K, pose = _t(views["K"])[None], _pose(views["R"], views["t"])

    def photo(scale, pose=pose):
        warp = geometry.inverse_warp(i1, d0 * scale, pose, K, d1)
        return float(losses.masked_mean(losses.photometric_error(i0, warp.image), warp.valid))

    unwarped = float(losses.photometric_error(i0, i1).mean())
    at_truth = photo(1.0)
    assert at_truth < 0.03 and at_truth < 0.15 * unwarped
    for scale in (0.6, 0.8, 1.25, 1.6):
        assert photo(scale) > 1.5 * at_truth, scale
    # the pose matters too: a wrong translation at the right depth is worse
    wrong = _pose(views["R"], views["t"] * np.array([-1.0, 1.0, 1.0]))
    assert photo(1.0, wrong) > 1.5 * at_truth
    # and the geometry term vanishes at the true depths
    warp = geometry.inverse_warp(i1, d0, pose, K, d1)
    inconsistency = losses.depth_inconsistency(warp.computed_depth, warp.projected_depth)
    assert float(torch.median(inconsistency[warp.valid > 0])) < 1e-3


def test_both_direction_loss_and_masks_at_the_true_geometry(views):
    i0, i1 = _img(views["rgb0"]), _img(views["rgb1"])
    d0, d1 = _t(views["d0"])[None, None], _t(views["d1"])[None, None]
    K = _t(views["K"])[None]
    R, t = views["R"], views["t"]
    pose01, pose10 = _pose(R, t), _pose(R.T, -R.T @ t)
    photo, geom = losses.photo_and_geometry_loss(i0, i1, d0, d1, pose01, pose10, K)
    assert float(photo) < 0.03 and float(geom) < 0.01
    # both depths 40 % too far for the translation: the images no longer match
    photo_far, _ = losses.photo_and_geometry_loss(i0, i1, 1.4 * d0, 1.4 * d1, pose01, pose10, K)
    assert float(photo_far) > 1.5 * float(photo)
    # one depth wrong: the two depth maps disagree
    _, geom_one = losses.photo_and_geometry_loss(i0, i1, 1.4 * d0, d1, pose01, pose10, K)
    assert float(geom_one) > 0.1 and float(geom_one) > 50 * float(geom)
    # auto-mask: a frame compared with itself has nothing to gain from warping
    assert float(losses.auto_mask(i0, i0, i0).sum()) == 0


def test_smoothness_is_zero_for_constant_depth_and_scale_invariant():
    img = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(2))
    assert float(losses.smoothness_loss(torch.full((1, 1, 16, 16), 3.0), img)) == 0
    depth = 1 + torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(3))
    assert float(losses.smoothness_loss(depth, img)) == pytest.approx(
        float(losses.smoothness_loss(7 * depth, img)), rel=1e-5
    )


def test_pose_vectors_and_euler_angles():
    vec = torch.tensor([[0.1, -0.2, 0.3, 0.05, -0.1, 0.2]])
    T = geometry.pose_vec2mat(vec)[0]
    R = T[:, :3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)
    assert torch.allclose(T[:, 3], vec[0, :3])
    rx = geometry.euler2mat(torch.tensor([[0.3, 0.0, 0.0]]))[0]
    assert torch.allclose(
        rx, torch.tensor([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]).float(), atol=1e-6
    )


def test_rotation_warp_removes_the_rotation_of_a_pair(views):
    """Rotating view 1 by the pair's rotation leaves (nearly) a pure translation from view 0."""
    scene, K = views["scene"], views["K"]
    T0 = views["T0"]
    T1 = T0.copy()
    angle = np.deg2rad(4.0)
    Ry = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    T1[:3, :3] = T0[:3, :3] @ Ry  # same centre, rotated: X1 = Ry.T X0
    rgb1, _ = synthetic.render_frame(scene, T1, K, W, H)
    R01, _ = synthetic.relative_pose(T0, T1)
    i0, i1, Kt = _img(views["rgb0"]), _img(rgb1), _t(K)[None]
    warped, valid = geometry.rotation_warp(i1, _t(R01)[None], Kt)
    before = float((i0 - i1).abs().mean())
    after = float(losses.masked_mean((i0 - warped).abs().mean(1, keepdim=True), valid))
    assert after < 0.2 * before and float(valid.mean()) > 0.85
    # what the networks see outside the valid region is zero, as sc_depth_pl's warp gives it
    assert float(valid.mean()) < 0.99 and float((warped * (1 - valid)).abs().max()) == 0.0


def test_flip_keeps_the_projection_consistent_with_the_mirrored_K(views):
    """Warping the flipped pair with the mirrored K and mirrored pose gives the flipped warp."""
    i1 = _img(views["rgb1"])
    d0 = _t(views["d0"])[None, None]
    K, pose = views["K"], _pose(views["R"], views["t"])
    (f0, f1), Kf = flip_horizontal([views["rgb0"], views["rgb1"]], K)
    M = np.diag([-1.0, 1.0, 1.0])
    pose_f = _pose(M @ views["R"] @ M, M @ views["t"])
    warp = geometry.inverse_warp(i1, d0, pose, _t(K)[None])
    warp_f = geometry.inverse_warp(_img(f1), d0.flip(-1), pose_f, _t(Kf)[None])
    assert torch.allclose(warp_f.image, warp.image.flip(-1), atol=1e-4)
    assert torch.equal(warp_f.valid, warp.valid.flip(-1))
    # a point's pixel in the flipped image is its mirror: u' = w - 1 - u
    X = np.array([0.3, -0.2, 2.0])
    u = K @ X
    uf = Kf @ (M @ X)
    assert uf[0] / uf[2] == pytest.approx(W - 1 - u[0] / u[2]) and uf[1] / uf[2] == pytest.approx(u[1] / u[2])


def test_scale_crop_and_resize_match_a_rendering_with_the_new_K(views):
    scene, K, T0, rgb0 = views["scene"], views["K"], views["T0"], views["rgb0"]

    def err(img, K_new):
        ref, _ = synthetic.render_frame(scene, T0, K_new, img.shape[1], img.shape[0])
        return float(np.abs(img.astype(np.float64) - ref).mean())

    (cropped,), Kc = scale_and_crop([rgb0], K, 1.12, 0.3, 0.8)
    assert cropped.shape == rgb0.shape
    shifted = Kc.copy()
    shifted[0, 2] += 1.0
    assert err(cropped, Kc) < 0.6 * err(cropped, shifted)
    (small,), Ks = resize([rgb0], K, 64, 48)
    naive = Ks.copy()
    naive[:2, 2] = K[:2, 2] / 2  # the half-pixel error this project guards against
    assert err(small, Ks) < 0.8 * err(small, naive)


def test_default_augmentation_is_the_references_flip_and_zoom(views):
    """As SC-SfMLearner's and sc_depth_pl's transforms: x and y zoomed apart in [1, 1.15] (K's two
    focal lengths scaled by their own factors), the colours left as they are; jitter only when asked."""
    K = views["K"]
    flat = [np.broadcast_to(np.float32([0.3, 0.5, 0.7]), (H, W, 3)).copy() for _ in range(2)]
    ratios = []
    for i in range(20):
        images, K_aug, _ = Augmentation().apply(list(flat), K, np.random.default_rng([1, i]))
        assert all(np.allclose(im, flat[0], atol=1e-6) for im in images)
        sx, sy = abs(K_aug[0, 0]) / K[0, 0], K_aug[1, 1] / K[1, 1]
        assert 1.0 <= sx <= 1.15 + 0.01 and 1.0 <= sy <= 1.15 + 0.01
        ratios.append(sx / sy)
    assert np.ptp(ratios) > 0.05  # the two zooms are drawn apart
    jittered, _, _ = Augmentation(brightness=0.2, contrast=0.2, saturation=0.2).apply(
        list(flat), K, np.random.default_rng([1, 0])
    )
    assert np.abs(jittered[0] - flat[0]).max() > 1e-3


def test_augmentation_is_a_function_of_its_generator(views):
    aug = Augmentation()
    images = [views["rgb0"].astype(np.float32) / 255, views["rgb1"].astype(np.float32) / 255]
    a = aug.apply(list(images), views["K"], np.random.default_rng([0, 5]))
    b = aug.apply(list(images), views["K"], np.random.default_rng([0, 5]))
    assert np.array_equal(a[1], b[1]) and all(np.array_equal(x, y) for x, y in zip(a[0], b[0]))
    assert all(x.shape == (H, W, 3) and x.min() >= 0 and x.max() <= 1 for x in a[0])
