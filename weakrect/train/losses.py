"""SC-Depth's losses as small pure functions (Bian et al. NeurIPS 2019 / IJCV 2021; ARN: TPAMI 2021).

Images are (B, 3, H, W) in [0, 1]; depths and masks (B, 1, H, W); per-pixel maps keep that shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .geometry import inverse_warp

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
L1_WEIGHT = 0.15
SSIM_WEIGHT = 0.85
MIN_MASKED_PIXELS = 100  # below this a masked mean is too noisy to use; the term is 0 instead


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) over 3x3 windows with reflection padding; 1 where x == y."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric_error(target: torch.Tensor, warped: torch.Tensor, use_ssim: bool = True) -> torch.Tensor:
    """(B, 1, H, W) ``0.15 * L1 + 0.85 * (1 - SSIM) / 2``, averaged over channels (L1 alone without SSIM)."""
    l1 = (target - warped).abs().clamp(0, 1)
    if use_ssim:
        dssim = ((1 - ssim(target, warped)) / 2).clamp(0, 1)
        l1 = L1_WEIGHT * l1 + SSIM_WEIGHT * dssim
    return l1.mean(1, keepdim=True)


def depth_inconsistency(computed: torch.Tensor, projected: torch.Tensor) -> torch.Tensor:
    """SC-Depth's normalised depth difference ``|a - b| / (a + b)`` in [0, 1) (B, 1, H, W)."""
    return (computed - projected).abs() / (computed + projected)


def auto_mask(target: torch.Tensor, source: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """1 where warping lowers the error against the target (monodepth2's auto-mask): pixels that look
    the same unwarped (a static camera, objects moving with it, textureless areas) are dropped."""
    warped_err = (target - warped).abs().mean(1, keepdim=True)
    identity_err = (target - source).abs().mean(1, keepdim=True)
    return (warped_err < identity_err).to(target.dtype)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask`` is 1; 0 (still differentiable) with too few pixels."""
    mask = mask.expand_as(values)
    count = mask.sum()
    if count < MIN_MASKED_PIXELS:
        return (values * 0).sum()
    return (values * mask).sum() / count


def smoothness_loss(depth: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of the mean-normalised depth (SC-Depth applies it to depth)."""
    d = depth / (depth.mean(dim=(2, 3), keepdim=True) + 1e-7)
    grad_dx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs()
    grad_dy = (d[:, :, :-1, :] - d[:, :, 1:, :]).abs()
    grad_ix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    grad_iy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (grad_dx * torch.exp(-grad_ix)).mean() + (grad_dy * torch.exp(-grad_iy)).mean()


@dataclass
class PairwiseTerms:
    """Per-pixel terms of one direction (target <- source), all (B, 1, H, W) in the target frame."""

    photo: torch.Tensor  # photometric error, weighted by the self-discovered mask when enabled
    geometry: torch.Tensor  # depth inconsistency
    mask: torch.Tensor  # pixels that count: valid projection, valid pixels, auto-mask


def pairwise_terms(
    tgt_img: torch.Tensor,
    src_img: torch.Tensor,
    tgt_depth: torch.Tensor,
    src_depth: torch.Tensor,
    pose: torch.Tensor,
    K: torch.Tensor,
    *,
    tgt_valid: torch.Tensor | None = None,
    src_valid: torch.Tensor | None = None,
    use_ssim: bool = True,
    use_auto_mask: bool = True,
    use_dynamic_mask: bool = True,
) -> PairwiseTerms:
    """Warp the source into the target by ``tgt_depth`` and ``pose`` (B, 3, 4; target -> source) and
    return the photometric and geometry terms. ``tgt_valid`` / ``src_valid`` (B, 1, H, W) mark real
    pixels of images that were themselves warped (the ARN's output)."""
    warp = inverse_warp(src_img, tgt_depth, pose, K, src_depth)
    mask = warp.valid
    if src_valid is not None:
        mask = mask * (inverse_warp(src_valid, tgt_depth, pose, K).image > 0.999).to(mask.dtype)
    if tgt_valid is not None:
        mask = mask * tgt_valid
    geometry = depth_inconsistency(warp.computed_depth, warp.projected_depth)
    photo = photometric_error(tgt_img, warp.image, use_ssim)
    if use_dynamic_mask:  # the self-discovered mask: 1 - inconsistency, a weight, not a gradient path
        photo = photo * (1 - geometry).detach()
    if use_auto_mask:
        mask = mask * auto_mask(tgt_img, src_img, warp.image)
    return PairwiseTerms(photo, geometry, mask)


def photo_and_geometry_loss(
    img0: torch.Tensor,
    img1: torch.Tensor,
    depth0: torch.Tensor,
    depth1: torch.Tensor,
    pose01: torch.Tensor,
    pose10: torch.Tensor,
    K: torch.Tensor,
    *,
    valid1: torch.Tensor | None = None,
    **options: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric and geometry-consistency losses over both directions of a pair: frame 1 warped
    into frame 0 by ``depth0`` and ``pose01`` (0 -> 1), and frame 0 into frame 1 by ``depth1`` and
    ``pose10``; each a mean over the pixels both directions keep. ``options``: those of
    ``pairwise_terms``."""
    a = pairwise_terms(img0, img1, depth0, depth1, pose01, K, src_valid=valid1, **options)
    b = pairwise_terms(img1, img0, depth1, depth0, pose10, K, tgt_valid=valid1, **options)
    mask = torch.cat([a.mask, b.mask], 1)
    photo = masked_mean(torch.cat([a.photo, b.photo], 1), mask)
    geometry = masked_mean(torch.cat([a.geometry, b.geometry], 1), mask)
    return photo, geometry


def rotation_triplet_loss(rot_before: torch.Tensor, rot_after: torch.Tensor, margin: float) -> torch.Tensor:
    """ARN's triplet loss: the rotation left after rectification (``rot_after``, predicted between
    the first frame and the rotation-warped second) must be smaller, by ``margin``, than the one
    predicted before it; (B, 3) Euler angles, radians, compared per component."""
    return (rot_after.abs() - rot_before.abs() + margin).clamp(min=0).mean()


def rotation_consistency_loss(rot: torch.Tensor, rot_of_warp: torch.Tensor, threshold: float = 0.02) -> torch.Tensor:
    """ARN's consistency loss: the rotation predicted between the warped second frame and the second
    frame must equal the rotation the warp applied, ``rot``. Off (a constant) while the predicted
    rotations are below ``threshold`` radians on average, where the target would be noise."""
    if rot.detach().abs().mean() > threshold:
        return (rot_of_warp - rot).abs().mean()
    return rot.new_tensor(threshold)
