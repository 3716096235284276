"""``weakrect eval``: single-view depth accuracy of a trained run, as SC-Depth reports it.

Per image: ground-truth pixels with ``min_depth < d < max_depth`` (inside the protocol's crop) count,
the prediction is scaled by ``median(gt) / median(pred)`` (self-supervised depth has no scale),
clamped to ``[min_depth, max_depth]``, and ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log`` (metres),
``log10`` and ``a1``-``a3`` (share of pixels with ``max(gt/pred, pred/gt) < 1.25**i``) are computed;
the figures are means over images. A constant-depth prediction is scored the same way, as the
baseline a trained model must beat.

Protocols (``PROTOCOLS``): ``nyu``, SC-Depth's NYUv2 test (depth PNGs at 5000 units per metre,
0.1-10 m, the Eigen crop rows 45:471, columns 41:601 of the 480x640 frame, scaled to other sizes);
``7scenes`` (depth PNGs in millimetres, 0.1-10 m, the whole frame); ``kitti``, the Eigen split as
SC-SfMLearner's eval_depth.py and monodepth2 score it (projected LiDAR depth as KITTI's PNGs at 256 per metre, 0 where
there is none, 0.001-80 m, Garg's crop: rows 153:371, columns 44:1197 of 375x1242).

Frames: a 7-Scenes sequence folder (``*.color.jpg`` or ``*.color.png`` beside ``*.depth.png``) or a
folder with ``color/`` and ``depth/`` subfolders matched by file stem (depth ``.png`` scaled by
``depth_scale``, or ``.npy`` in metres), or SC-SfMLearner's NYUv2 test, ``color/`` beside one
``depth.npy`` stacking every frame's depth in metres. Depth 0 and 7-Scenes' 65535 are
invalid (``weakrect.io.depth``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError, WeakrectError
from ..io import atomic
from ..io.depth import StackedDepth, read_depth
from ..io.frames import read_frame_strict
from ..io.groundtruth import colour_frames_and_depth, frame_stem
from .data import normalize
from .networks import DISP_ALPHA, DISP_BETA, DispResNet
from .precision import autocast, resolve_precision
from .protocols import PROTOCOLS, Protocol  # noqa: F401  (Protocol is part of this API)
from .trainer import (
    CHECKPOINT_DIR,
    LAST,
    MODEL,
    SCDepth,
    checkpoint_config,
    checkpoint_weights,
    load_checkpoint,
    match_input,
    resolve_device,
)

log = logging.getLogger("weakrect")

# below this share of the ground truth's depth pixels in (min_depth, max_depth), eval warns of units
GT_IN_RANGE_WARNING = 0.5
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "a1", "a2", "a3")


def crop_mask(shape: tuple[int, int], crop: tuple[float, float, float, float] | None) -> np.ndarray | None:
    """(H, W) bool mask of a protocol's crop (None: the whole frame); 45:471, 41:601 at 480x640 for NYU."""
    if crop is None:
        return None
    h, w = shape
    # whole pixels, truncated as the references cut Garg's crop (KITTI 375x1242: rows 153:371, columns
    # 44:1197); the epsilon keeps NYU's exact fractions (45 / 480 * 480) from dropping below a pixel
    top, bottom, left, right = (int(f * n + 1e-6) for f, n in zip(crop, (h, h, w, w)))
    mask = np.zeros(shape, bool)
    mask[top:bottom, left:right] = True
    return mask


def _valid_pixels(
    pred: np.ndarray, gt: np.ndarray, min_depth: float, max_depth: float, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pred`` and ``gt`` as float64, and the pixels scored: ground truth in (min_depth, max_depth),
    a finite positive prediction, inside ``mask`` (None: everywhere)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth) & np.isfinite(pred) & (pred > 0)
    if mask is not None:
        valid &= mask
    return pred, gt, valid


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, min_depth: float = 0.1, max_depth: float = 10.0, mask: np.ndarray | None = None
) -> dict[str, float] | None:
    """The metrics of one (H, W) prediction against ground truth in metres, over the pixels of ``mask``
    (a protocol's crop; None: all) with valid depth (None: no valid pixel)."""
    pred, gt, valid = _valid_pixels(pred, gt, min_depth, max_depth, mask)
    if not valid.any():
        return None
    g, p = gt[valid], pred[valid]
    p = np.clip(p * np.median(g) / np.median(p), min_depth, max_depth)
    ratio = np.maximum(g / p, p / g)
    return {
        "abs_rel": float(np.mean(np.abs(g - p) / g)),
        "sq_rel": float(np.mean((g - p) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((g - p) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "log10": float(np.mean(np.abs(np.log10(g) - np.log10(p)))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


def disparity_correlation(
    pred: np.ndarray, gt: np.ndarray, min_depth: float = 0.1, max_depth: float = 10.0, mask: np.ndarray | None = None
) -> float | None:
    """Pearson correlation of predicted and true disparity (1 / depth) over the valid pixels of one
    image: near 1 for a depth with the right structure, near 0 for a flat one, negative for one
    that puts near things far (which AbsRel scores worse than a constant depth). None where either
    is constant or no pixel is valid. Independent of the prediction's scale."""
    pred, gt, valid = _valid_pixels(pred, gt, min_depth, max_depth, mask)
    if valid.sum() < 2:
        return None
    a, b = 1.0 / pred[valid], 1.0 / gt[valid]
    if np.ptp(a) <= 1e-12 * np.abs(a).max() or np.ptp(b) <= 1e-12 * np.abs(b).max():
        return None
    return float(np.corrcoef(a, b)[0, 1])


def mean_metrics(per_image: Iterable[dict[str, float] | None]) -> dict[str, float]:
    """Means over the images that had valid pixels; ``num_images`` counts them."""
    rows = [m for m in per_image if m is not None]
    out = {k: float(np.mean([m[k] for m in rows])) if rows else float("nan") for k in METRICS}
    out["num_images"] = len(rows)
    return out


@dataclass(frozen=True)
class Frame:
    name: str
    color: Path
    depth: Path | StackedDepth


def find_frames(folder: str | os.PathLike) -> list[Frame]:
    """The colour/depth frames of ``folder`` (layouts in the module docstring), in natural order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder")
    found, without = colour_frames_and_depth(folder)
    frames = [Frame(frame_stem(Path(f).name), folder / f, depth) for f, depth in found]
    if frames and without:
        log.warning(
            "%d of %d colour frames in %s have no depth map and are not scored (%s%s)",
            len(without),
            len(found) + len(without),
            folder,
            ", ".join(without[:3]),
            ", ..." if len(without) > 3 else "",
        )
    if not frames:
        raise InputError(
            f"no colour frames with depth in {folder} (7-Scenes *.color.jpg + *.depth.png, color/ + depth/, "
            f"color/ + depth.npy, or KITTI's image_2/ + depth/)"
        )
    return frames


def resolve_checkpoint(run_or_checkpoint: str | os.PathLike) -> Path:
    """A run folder's ``model.pt`` (or, for runs made before it existed, ``checkpoints/last.pt``), or
    the file itself."""
    path = Path(run_or_checkpoint)
    if path.is_dir():
        path = path / MODEL if (path / MODEL).is_file() else path / CHECKPOINT_DIR / LAST
    if not path.is_file():
        raise InputError(f"no checkpoint at {path}")
    return path


class DepthPredictor:
    """The depth network of a checkpoint: RGB uint8 (H, W, 3) -> depth (H, W) at the input's size,
    computed at the training resolution."""

    def __init__(self, checkpoint: str | os.PathLike, device: str | None = None, precision: str = "fp32"):
        self.path = resolve_checkpoint(checkpoint)
        ckpt = load_checkpoint(self.path)
        self.step = int(ckpt["step"])
        self.size = tuple(int(v) for v in ckpt["size"])  # (width, height)
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        self.net = DispResNet(checkpoint_config(ckpt).model.upsample)
        prefix = "depth_net."
        weights = checkpoint_weights(ckpt)
        self.net.load_state_dict({k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)})
        match_input(ckpt, self.net)
        self.net.to(self.device).eval()

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
        """Depth (H, W) of an RGB uint8 frame, at the frame's size or at ``shape`` (H, W)."""
        h, w = shape if shape is not None else rgb.shape[:2]
        interp = cv2.INTER_AREA if self.size[0] < rgb.shape[1] else cv2.INTER_LINEAR
        small = cv2.resize(rgb, self.size, interpolation=interp).astype(np.float32) / 255.0
        x = normalize(torch.from_numpy(small.transpose(2, 0, 1)).unsqueeze(0).to(self.device))
        with autocast(self.device, self.precision):
            depth = self.net.depth(x)
        depth = F.interpolate(depth.float(), size=(h, w), mode="bilinear", align_corners=False)
        return depth[0, 0].cpu().numpy()


def evaluate(
    run_or_checkpoint: str | os.PathLike,
    frames: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    protocol: str = "7scenes",
    max_depth: float | None = None,
    min_depth: float | None = None,
    depth_scale: float | None = None,
    stride: int = 1,
    device: str | None = None,
    precision: str = "fp32",
    pairs: str | os.PathLike | list | None = None,
) -> dict[str, Any]:
    """Score a run's depth network on ``frames`` under ``protocol`` (``max_depth``, ``min_depth`` and
    ``depth_scale`` override its values); the result (also written to ``out`` as JSON) holds the
    METRICS at top level, ``num_images``, ``disparity_corr`` (:func:`disparity_correlation`, the mean
    over images: is the depth's structure right, flat or inverted), the checkpoint and its step, the
    protocol, and ``constant_depth``, the same metrics of a constant prediction. With ``pairs`` (weakrect
    datasets, typically the run's own) it also holds ``motion``: :func:`motion_agreement` on them."""
    if protocol not in PROTOCOLS:
        raise InputError(f"--protocol must be one of {', '.join(PROTOCOLS)}")
    spec = PROTOCOLS[protocol]
    max_depth = spec.max_depth if max_depth is None else max_depth
    min_depth = spec.min_depth if min_depth is None else min_depth
    depth_scale = spec.depth_scale if depth_scale is None else depth_scale
    if stride < 1:
        raise InputError("--stride must be >= 1")
    if not 0 <= min_depth < max_depth:
        raise InputError("need 0 <= --min-depth < --max-depth")
    if out is not None:  # a folder that cannot take the result is said before the scoring, not after
        out = Path(out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out {out}: its folder cannot be made ({exc.strerror or exc})") from exc
        if out.is_dir() or not os.access(out.parent, os.W_OK):
            raise InputError(f"--out {out}: {'a folder' if out.is_dir() else 'its folder cannot be written'}")
    predictor = DepthPredictor(run_or_checkpoint, device, precision)
    model_rows, constant_rows, correlations = [], [], []
    measured = in_range = 0  # ground-truth pixels with a depth (inside the crop), and those scored
    read: list[np.ndarray] = []  # a sample of each frame's depth as read, for a message about its units
    unscored: list[str] = []  # frames with no ground-truth pixel in range
    not_finite: list[str] = []  # frames where the network's depth is nowhere finite
    partly_finite: list[str] = []  # frames where it is not finite at some pixels
    aspects: set[str] = set()  # what the frames' shapes say (warned once each)
    train_aspect = predictor.size[0] / predictor.size[1]
    for frame in find_frames(frames)[::stride]:
        rgb = read_frame_strict(frame.color)
        gt = read_depth(frame.depth, depth_scale)
        _note_aspects(aspects, frame.name, rgb.shape[:2], gt.shape, train_aspect)
        mask = crop_mask(gt.shape, spec.crop)
        has_depth = np.isfinite(gt) & (gt > 0) & (True if mask is None else mask)
        measured += int(has_depth.sum())
        in_range += int((has_depth & (gt > min_depth) & (gt < max_depth)).sum())
        read.append(gt[has_depth][:: max(1, int(has_depth.sum()) // 1000)])
        # scored at the ground truth's own size (as monodepth2 and SC-Depth do): shrinking a sparse
        # LiDAR map to the image's size would drop most of its points
        pred = predictor(rgb, gt.shape)
        finite = np.isfinite(pred)
        if not finite.all():
            (not_finite if not finite.any() else partly_finite).append(frame.name)
        model_rows.append(depth_metrics(pred, gt, min_depth, max_depth, mask))
        if model_rows[-1] is None and finite.any():  # a frame with no finite depth is the network's fault
            unscored.append(frame.name)
        correlations.append(disparity_correlation(pred, gt, min_depth, max_depth, mask))
        constant_rows.append(depth_metrics(np.ones_like(gt), gt, min_depth, max_depth, mask))
    result: dict[str, Any] = dict(mean_metrics(model_rows))
    scored = [c for c in correlations if c is not None]
    result.update(
        # mean over images of disparity_correlation (None: no image had a non-constant prediction)
        disparity_corr=float(np.mean(scored)) if scored else None,
        checkpoint=str(predictor.path),
        step=predictor.step,
        frames=str(frames),
        protocol=protocol,
        precision=predictor.precision,
        depth_scale=depth_scale,
        min_depth=min_depth,
        max_depth=max_depth,
        constant_depth=mean_metrics(constant_rows),
        # the share of the ground truth's depth pixels that were scored: most of them outside
        # (min_depth, max_depth) says the depth was read in the wrong units
        gt_in_range=in_range / measured if measured else None,
    )
    if not_finite or partly_finite:
        bad = not_finite + partly_finite
        everywhere = len(not_finite) == len(model_rows)
        what = "every frame" if everywhere else f"{len(bad)} of {len(model_rows)} frames"
        message = (
            f"the network of {predictor.path} (step {predictor.step}) predicts non-finite depth "
            f"{'everywhere on' if everywhere else 'on'} {what} ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})"
        )
        if everywhere:
            raise WeakrectError(f"{message}: its training diverged")
        log.warning("%s; those pixels are not scored", message)
    if result["num_images"] == 0:
        values = np.concatenate(read) if read else np.empty(0)
        seen = (
            f"the depth read has no valid pixel (0, inf, NaN or outside the {protocol} crop)"
            if values.size == 0
            else f"the depth read lies in {np.percentile(values, 5):.4g}-{np.percentile(values, 95):.4g} m "
            f"(5th-95th percentile, median {np.median(values):.4g}) at {depth_scale:g} per metre"
        )
        raise InputError(
            f"no frame of {frames} has ground-truth depth in ({min_depth}, {max_depth}) m: {seen}; the wrong "
            f"--protocol or --depth-scale? (PNG depth is divided by --depth-scale; .npy depth is read as metres)"
        )
    if unscored:
        log.warning(
            "scored %d of %d frames: %d have no ground-truth depth in (%g, %g) m (%s%s)",
            result["num_images"],
            len(model_rows),
            len(unscored),
            min_depth,
            max_depth,
            ", ".join(unscored[:3]),
            ", ..." if len(unscored) > 3 else "",
        )
    if result["gt_in_range"] is not None and result["gt_in_range"] < GT_IN_RANGE_WARNING:
        log.warning(
            "only %.0f %% of the ground truth's depth pixels lie in (%g, %g) m as read at %g per metre "
            "(--protocol %s): the wrong protocol or --depth-scale? The metrics are over those pixels alone",
            100 * result["gt_in_range"],
            min_depth,
            max_depth,
            depth_scale,
            protocol,
        )
    if pairs is not None:
        result["motion"] = motion_agreement(predictor.path, pairs, device=device)
    if out is not None:  # its folder made and checked before the scoring
        atomic.write_json(out, result)
    return result


ASPECT_WARNING = 0.25  # a frame's aspect this far from the network's training aspect is squeezed visibly


def _note_aspects(
    said: set[str], name: str, colour: tuple[int, int], depth: tuple[int, int], train_aspect: float
) -> None:
    """Warn (once each) when a frame's aspect differs from the network's training aspect by more than
    ASPECT_WARNING (its image is resized to the training size, squeezed), or when its depth map's
    aspect is not its colour frame's (the depth is then compared with the wrong pixels)."""
    aspect, depth_aspect = colour[1] / colour[0], depth[1] / depth[0]
    if "train" not in said and abs(aspect / train_aspect - 1) > ASPECT_WARNING:
        said.add("train")
        log.warning(
            "%s is %dx%d (aspect %.2f) but the network was trained at aspect %.2f: each frame is resized to "
            "the training size, squeezed; train at this aspect (--width/--height) to score it fairly",
            name,
            colour[1],
            colour[0],
            aspect,
            train_aspect,
        )
    if "depth" not in said and abs(depth_aspect / aspect - 1) > 0.02:
        said.add("depth")
        log.warning(
            "%s: its depth map is %dx%d and its colour frame %dx%d, another aspect: the depth is compared with "
            "the prediction resized to the depth's size, so pixels do not correspond; check the layout",
            name,
            depth[1],
            depth[0],
            colour[1],
            colour[0],
        )


AXES = ("x", "y", "z")  # camera axes: rotation about x is pitch, about y yaw, about z roll
MOTION_MAX_PAIRS = 1000  # motion_agreement scores at most this many pairs, evenly spaced
MIN_AXIS_DEG = 0.1  # below this mean |target| angle about an axis its gain is not defined (null)


def _axis_figures(target: np.ndarray, predicted: np.ndarray) -> dict[str, dict[str, float | None]]:
    """Per camera axis of (N, 3) Rodrigues vectors (radians): mean |target| and |predicted| angle
    (degrees), the gain (least-squares slope of predicted on target: 1 when the network reproduces
    the rotation, 0 when it ignores it) and the correlation; gain and correlation are None where the
    target turns less than ``MIN_AXIS_DEG`` about that axis on average."""
    out = {}
    for i, axis in enumerate(AXES):
        g, p = target[:, i], predicted[:, i]
        defined = np.degrees(np.abs(g)).mean() >= MIN_AXIS_DEG and len(g) > 1
        out[axis] = {
            "target_deg": float(np.degrees(np.abs(g)).mean()),
            "predicted_deg": float(np.degrees(np.abs(p)).mean()),
            "gain": float(g @ p / (g @ g)) if defined else None,
            "corr": float(np.corrcoef(g, p)[0, 1]) if defined and p.std() > 0 else None,
        }
    return out


def _unit(vectors: np.ndarray) -> np.ndarray:
    """(N, 3) vectors scaled to unit length (zero vectors stay zero)."""
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)


def _translation_figures(target: np.ndarray, predicted: np.ndarray) -> dict[str, Any]:
    """Predicted against target translations (N, 3), compared as directions (their scales differ).

    ``agree``: share of pairs whose predicted direction lies within 90 deg of the target's;
    ``mean_cos``: mean cosine between the two; ``concentration``: length of the mean of the predicted
    unit directions (1 when the network gives every pair the same direction, near 0 when they spread
    evenly) and ``target_concentration`` the targets' own, so that a constant prediction shows as a
    concentration of 1 beside a lower target's, whatever ``agree`` says; ``corr``: per camera axis,
    the correlation of the predicted and target unit directions' components over the pairs (None
    where either does not vary).
    """
    unit = [_unit(target), _unit(predicted)]
    cos = (unit[0] * unit[1]).sum(1)
    corr = {}
    for i, axis in enumerate(AXES):
        g, p = unit[0][:, i], unit[1][:, i]
        varies = len(g) > 1 and g.std() > 1e-9 and p.std() > 1e-9
        corr[axis] = float(np.corrcoef(g, p)[0, 1]) if varies else None
    return {
        "agree": float(np.mean(cos > 0)),
        "mean_cos": float(np.mean(cos)),
        "concentration": float(np.linalg.norm(unit[1].mean(0))),
        "target_concentration": float(np.linalg.norm(unit[0].mean(0))),
        "corr": corr,
    }


def _reversal(forward: np.ndarray, back_inverted: np.ndarray) -> float:
    """Mean cosine between the translations predicted for the frames in order (N, 3) and the inverses
    of those predicted for them swapped: 1 when swapping the frames reverses the predicted motion, as
    it must; -1 when the network gives the same translation whichever frame comes first (it cannot
    tell the direction of the motion from the pair, and is right in one of the two orders)."""
    return float((_unit(forward) * _unit(back_inverted)).sum(1).mean())


def load_model(run_or_checkpoint: str | os.PathLike) -> tuple[SCDepth, dict[str, Any]]:
    """The whole network of a run or checkpoint (depth, pose and, with the ARN, rotation network)
    with its weights, on the CPU in eval mode, and the checkpoint it came from."""
    ckpt = load_checkpoint(resolve_checkpoint(run_or_checkpoint))
    model = SCDepth.from_config(checkpoint_config(ckpt).model)
    model.load_state_dict(checkpoint_weights(ckpt))
    match_input(ckpt, model)
    return model.eval(), ckpt


@torch.no_grad()
def motion_agreement(
    run_or_checkpoint: str | os.PathLike,
    datasets: str | os.PathLike | list,
    *,
    device: str | None = None,
    max_pairs: int | None = MOTION_MAX_PAIRS,
) -> dict[str, Any]:
    """How well a run's pose network (and rotation network, with the ARN) reproduce the motion of the
    stored pairs they were trained on: does the network explain a pair's flow by the right rotation
    and translation, or by another combination with another depth?

    The target of pair (R, t, R0, R1) is its estimated relative pose in the stored cameras,
    ``R' = R1 R R0^T`` and ``t' = R1 t`` (the identity and t for a ``--no-rectify`` dataset, the
    rotation left after rectification otherwise; weakrect's two-view estimate, so within its
    residual of the truth on rendered data). Each pair is fed as stored (no augmentation) at the
    run's training size, in fp32; at most ``max_pairs`` of them, evenly spaced over the datasets
    (None: all). With the ARN, its rotation ``R_a`` is scored against ``R'`` and
    the pose network, which sees frame 1 warped by ``R_a``, against what is left: ``R_a^T R'`` and
    ``R_a^T t'``.

    Returns ``num_pairs``; ``pose_rotation`` (per camera axis x, y, z: ``target_deg``,
    ``predicted_deg``, ``gain``, ``corr``, see ``_axis_figures``); ``translation``: ``agree`` (share
    of pairs whose predicted direction is within 90 deg of the target's), ``mean_cos``,
    ``concentration`` and ``target_concentration`` (does it give every pair the same direction?)
    and per-axis ``corr`` (see ``_translation_figures``), and ``reversal`` (does swapping the frames
    reverse the predicted translation? see ``_reversal``); with the
    ARN, ``arn_rotation`` as ``pose_rotation``; and ``depth``, the depth network on frame 0:
    ``saturated`` (share of pixels whose disparity lies within 1 % of the sigmoid head's largest,
    ``DISP_ALPHA + DISP_BETA``, where it has no gradient left) and ``spread`` (per image, the
    standard deviation of depth over its mean, averaged: 0 for a constant depth); and ``pairs``:
    ``yaw_sideways_agreement`` of the source frames' estimated (R, t) (``geometry``: +1 when every
    pair pans the way it moves sideways, -1 when every pair turns against it, circling a point in
    front of the camera).
    """
    from ..geometry import so3_log, yaw_sideways_agreement
    from .data import PairDataset
    from .geometry import euler2mat, pose_vec2mat, rotation_warp

    model, ckpt = load_model(run_or_checkpoint)
    dev = resolve_device(device)
    model.to(dev)
    size = tuple(int(v) for v in ckpt["size"])
    pairs = PairDataset(datasets if isinstance(datasets, list) else [datasets], size=size)
    keys = ("target", "pose", "arn", "pose_target", "t", "t_back", "t_target", "saturated", "spread", "R", "t_source")
    rows: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    top = 0.99 * DISP_ALPHA + DISP_BETA
    n = len(pairs)
    chosen = range(n) if max_pairs is None or n <= max_pairs else np.unique(np.linspace(0, n - 1, max_pairs).round())
    for i in chosen:
        p = pairs.read(int(i))
        sample = pairs.sample(p)
        img0, img1, Kt = (sample[k].unsqueeze(0).to(dev) for k in ("img0", "img1", "K"))
        R1 = np.asarray(p["R1"], np.float64)
        R, t_source = np.asarray(p["R"], np.float64), np.asarray(p["t"], np.float64).reshape(3)
        R_target = R1 @ R @ np.asarray(p["R0"], np.float64).T
        t_target = R1 @ t_source
        rows["target"].append(so3_log(R_target))
        rows["R"].append(R)
        rows["t_source"].append(t_source)
        disp = model.depth_net(img0)[0].float()
        rows["saturated"].append(float((disp > top).float().mean()))
        depth = 1.0 / disp
        rows["spread"].append(float(depth.std() / depth.mean()))
        if model.rotation_net is not None:
            R_a = euler2mat(model.rotation_net(img0, img1)).float()
            img1 = rotation_warp(img1, R_a, Kt)[0]
            R_a = R_a[0].cpu().numpy().astype(np.float64)
            rows["arn"].append(so3_log(R_a))
            R_target, t_target = R_a.T @ R_target, R_a.T @ t_target
        pose = pose_vec2mat(model.pose_net(img0, img1).float())[0].cpu().numpy().astype(np.float64)
        # the frames swapped: its inverse should be the same motion
        back = pose_vec2mat(model.pose_net(img1, img0).float())[0].cpu().numpy().astype(np.float64)
        rows["t_back"].append(-back[:, :3].T @ back[:, 3])
        rows["pose"].append(so3_log(pose[:, :3]))
        rows["pose_target"].append(so3_log(R_target))
        rows["t"].append(pose[:, 3])
        rows["t_target"].append(t_target)
    pairs.close()
    t, tt = np.array(rows["t"]), np.array(rows["t_target"])
    result: dict[str, Any] = {
        "num_pairs": len(t),
        "pose_rotation": _axis_figures(np.array(rows["pose_target"]), np.array(rows["pose"])),
        "translation": {**_translation_figures(tt, t), "reversal": _reversal(t, np.array(rows["t_back"]))},
        "depth": {"saturated": float(np.mean(rows["saturated"])), "spread": float(np.mean(rows["spread"]))},
        # the source frames' motion: do they turn with their sideways motion or against it
        "pairs": {"yaw_sideways_agreement": yaw_sideways_agreement(np.array(rows["R"]), np.array(rows["t_source"]))},
    }
    if rows["arn"]:
        result["arn_rotation"] = _axis_figures(np.array(rows["target"]), np.array(rows["arn"]))
    return result
