"""SC-Depth's losses as small pure functions (Bian et al. NeurIPS 2019 / IJCV 2021; ARN: TPAMI 2021).

Images are (B, 3, H, W) as the networks see them: normalised by ``weakrect.train.data.normalize``
(``(x - 0.45) / 0.225``), as both reference implementations compute their losses (no loss
un-normalises; the L1 clamp, the SSIM constants and the smoothness edge weight all act on those
values). Depths and masks are (B, 1, H, W); per-pixel maps keep that shape.

Where the two recipes differ, an option chooses: SC-SfMLearner (V1, ``loss_functions.py``) or
sc_depth_pl (V2, ``losses/loss_functions.py``, ``SC_DepthV2.py``); the values are in
``weakrect.train.config.LossConfig``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from .geometry import euler2mat, inverse_warp, rotation_warp

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
L1_WEIGHT = 0.15
SSIM_WEIGHT = 0.85
MIN_MASKED_PIXELS = 100  # below this a masked mean is too noisy to use; the term is 0 instead


def ssim(x: torch.Tensor, y: torch.Tensor, window: int = 3) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) over ``window`` x ``window`` means (odd; 3 in V1, 7 in V2) with
    reflection padding; 1 where x == y."""
    p = window // 2
    x, y = F.pad(x, (p, p, p, p), mode="reflect"), F.pad(y, (p, p, p, p), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, window, 1), F.avg_pool2d(y, window, 1)
    sigma_x = F.avg_pool2d(x * x, window, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, window, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, window, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric_error(
    target: torch.Tensor, warped: torch.Tensor, use_ssim: bool = True, ssim_window: int = 3
) -> torch.Tensor:
    """(B, 1, H, W) ``0.15 * min(L1, 1) + 0.85 * (1 - SSIM) / 2``, averaged over channels (the clamped
    L1 alone without SSIM). The clamp at 1 is in normalised units, as in both references."""
    l1 = (target - warped).abs().clamp(0, 1)
    if use_ssim:
        dssim = ((1 - ssim(target, warped, ssim_window)) / 2).clamp(0, 1)
        l1 = L1_WEIGHT * l1 + SSIM_WEIGHT * dssim
    return l1.mean(1, keepdim=True)


def depth_inconsistency(computed: torch.Tensor, projected: torch.Tensor) -> torch.Tensor:
    """SC-Depth's normalised depth difference ``|a - b| / (a + b)`` in [0, 1) (B, 1, H, W)."""
    return (computed - projected).abs() / (computed + projected)


def auto_mask(target: torch.Tensor, source: torch.Tensor, warped: torch.Tensor, clamp: bool = False) -> torch.Tensor:
    """1 where warping lowers the error against the target (monodepth2's auto-mask): pixels that look
    the same unwarped (a static camera, objects moving with it, textureless areas) are dropped.
    Errors are channel means of absolute differences; with ``clamp`` the warped one is clamped to
    [0, 1] per channel first (V1 compares its clamped L1; V2 compares both unclamped)."""
    diff = (target - warped).abs()
    warped_err = (diff.clamp(0, 1) if clamp else diff).mean(1, keepdim=True)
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
    """Edge-aware first-order smoothness of the mean-normalised depth (SC-Depth applies it to depth):
    depth gradients weighted by ``exp(-|image gradient|)``, so they cost less across image edges."""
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
    color: torch.Tensor  # mean absolute colour difference to the warped source (V2's min_optimize key)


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
    ssim_window: int = 3,
    use_auto_mask: bool = True,
    auto_mask_clamp: bool = False,
    use_dynamic_mask: bool = True,
    dynamic_mask_detach: bool = True,
) -> PairwiseTerms:
    """Warp the source into the target by ``tgt_depth`` and ``pose`` (B, 3, 4; target -> source) and
    return the photometric and geometry terms. ``tgt_valid`` / ``src_valid`` (B, 1, H, W) mark real
    pixels of images that were themselves warped (the ARN's output). The self-discovered mask
    ``1 - inconsistency`` weights the photometric error; ``dynamic_mask_detach`` makes it a weight
    only (V2), else gradients also flow through it into the depths (V1)."""
    warp = inverse_warp(src_img, tgt_depth, pose, K, src_depth)
    mask = warp.valid
    if src_valid is not None:
        mask = mask * (inverse_warp(src_valid, tgt_depth, pose, K).image > 0.999).to(mask.dtype)
    if tgt_valid is not None:
        mask = mask * tgt_valid
    geometry = depth_inconsistency(warp.computed_depth, warp.projected_depth)
    photo = photometric_error(tgt_img, warp.image, use_ssim, ssim_window)
    if use_dynamic_mask:
        weight = 1 - geometry
        photo = photo * (weight.detach() if dynamic_mask_detach else weight)
    if use_auto_mask:
        mask = mask * auto_mask(tgt_img, src_img, warp.image, auto_mask_clamp)
    color = (tgt_img - warp.image).abs().mean(1, keepdim=True)
    return PairwiseTerms(photo, geometry, mask, color)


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
    min_optimize: bool = False,
    **options: Any,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric and geometry-consistency losses over both directions of a pair: frame 1 warped
    into frame 0 by ``depth0`` and ``pose01`` (0 -> 1), and frame 0 into frame 1 by ``depth1`` and
    ``pose10``. Without ``min_optimize`` (V1) each is the mean of the two directions' own means over
    the pixels each keeps (SC-SfMLearner sums them, and its smoothness over both frames: half of every
    term, a constant factor); with ``min_optimize`` (V2) each pixel position keeps only the direction
    with the lower colour error (``torch.argmin`` over the stacked directions, as sc_depth_pl does)
    and the mean is over the kept pixels. ``options``: those of ``pairwise_terms``."""
    a = pairwise_terms(img0, img1, depth0, depth1, pose01, K, src_valid=valid1, **options)
    b = pairwise_terms(img1, img0, depth1, depth0, pose10, K, tgt_valid=valid1, **options)
    if not min_optimize:
        photo = (masked_mean(a.photo, a.mask) + masked_mean(b.photo, b.mask)) / 2
        return photo, (masked_mean(a.geometry, a.mask) + masked_mean(b.geometry, b.mask)) / 2
    photo = torch.cat([a.photo, b.photo], 1)
    geometry = torch.cat([a.geometry, b.geometry], 1)
    mask = torch.cat([a.mask, b.mask], 1)
    best = torch.cat([a.color, b.color], 1).argmin(1, keepdim=True)
    photo, geometry, mask = (x.gather(1, best) for x in (photo, geometry, mask))
    return masked_mean(photo, mask), masked_mean(geometry, mask)


def rotation_triplet_loss(
    rot_before: torch.Tensor, rot_after: torch.Tensor, margin: float, detach_before: bool = False
) -> torch.Tensor:
    """ARN's triplet loss: the rotation left after rectification (``rot_after``, predicted between
    the first frame and the rotation-warped second) must be smaller, by ``margin``, than the one
    predicted before it; (B, 3) Euler angles, radians, compared per component.

    sc_depth_pl lets the gradient into ``|rot_before|`` too, and that term only ever asks for a larger
    predicted rotation: where a pair turns less than ``margin`` about an axis (most pairs of handheld
    video about most axes) the hinge cannot be met by the true rotation, so it inflates the
    prediction without bound (the seed-1 collapse of the experiment's ARN arm). With
    ``detach_before`` ``rot_before`` is the fixed reference of the hinge: the gradient reaches the
    rectifying rotation only through the image it warps (``rot_after``), asking for a warp that
    leaves less rotation, not for a larger angle."""
    before = rot_before.detach() if detach_before else rot_before
    return (rot_after.abs() - before.abs() + margin).clamp(min=0).mean()


@dataclass
class RotationConsistency:
    """The ARN's rotation-consistency term and what it supervised."""

    loss: torch.Tensor
    target: torch.Tensor | None  # (B, 3) the rotation the ARN had to recover; None: the constant loss
    source: str  # "predicted" (the ARN's own rotation), "random" (the fallback) or "constant"


def rotation_consistency_loss(
    arn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    img1: torch.Tensor,
    img1_rect: torch.Tensor,
    rot: torch.Tensor,
    K: torch.Tensor,
    *,
    low: float = 0.02,
    high: float | None = None,
    detach: bool = False,
    fallback: str = "constant",
    random_max: float = 0.05,
    generator: torch.Generator | None = None,
) -> RotationConsistency:
    """ARN's consistency loss. ``rot`` (B, 3) is the ARN's rotation of the pair (frame 0, frame 1) and
    ``img1_rect`` frame 1 warped by it; ``arn(a, b)`` predicts the rotation that warps ``b`` onto ``a``.

    While the batch's mean ``|rot|`` (radians, over samples and angles) lies in (``low``, ``high``),
    the ARN must find ``rot`` again between ``img1_rect`` and frame 1: ``mean |arn(img1_rect, img1) -
    rot|``. With ``detach`` the target ``rot`` and ``img1_rect`` pass no gradient to this term; without
    it (sc_depth_pl) both do. Outside the band, ``fallback="constant"`` (sc_depth_pl) gives the
    constant ``low`` (no gradient); ``"random"`` warps frame 1 by a known rotation, each angle uniform
    in [-random_max, random_max), and the ARN must recover that; the angles are drawn from
    ``generator`` (on the CPU; torch's global generator when None), which a training run keeps in
    its checkpoint so that a resumed run draws what the uninterrupted one would have."""
    level = float(rot.detach().abs().mean())
    if level > low and (high is None or level < high):
        target, warped = (rot.detach(), img1_rect.detach()) if detach else (rot, img1_rect)
        source = "predicted"
    elif fallback == "random":
        draw = torch.rand(rot.shape, generator=generator, dtype=torch.float32)
        target = (draw.to(device=rot.device, dtype=rot.dtype) * 2 - 1) * random_max
        warped, _ = rotation_warp(img1, euler2mat(target), K)
        source = "random"
    else:
        return RotationConsistency(rot.new_tensor(low), None, "constant")
    return RotationConsistency((arn(warped, img1) - target).abs().mean(), target, source)
