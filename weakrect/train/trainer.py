"""``weakrect train``: SC-Depth (optionally with the Auto-Rectify Network) on weakrect shards.

A plain PyTorch loop. One run lives in one folder::

    RUN/config.json                 the settings by section, the device, precision, initialisation and
                                    the datasets' fingerprints
    RUN/metrics.jsonl               one JSON object per logged step (train) or validation
    RUN/model.pt                    the weights alone (what eval reads and what to share), step, config
    RUN/checkpoints/last.pt         weights, optimiser state, the training generator's state, step,
                                    config (what --resume reads);
                                    both rewritten atomically at every checkpoint
    RUN/checkpoints/step_XXXXXXX.pt with keep_checkpoints, a copy at every checkpoint

Ctrl-C (or SIGTERM) finishes the step under way, writes ``last.pt`` and then raises KeyboardInterrupt
(``weakrect.errors.Terminated`` for SIGTERM); a second
Ctrl-C stops at once. ``resume`` continues from ``last.pt`` with the step count going on, on the
same datasets: the same pairs by their manifests (preprocess's fingerprint of its configuration and
inputs, the shards and the pair count), so a dataset remade by a rerun of ``preprocess`` that reused
every shard still resumes.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import signal
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .._version import __version__
from ..config import fingerprint, to_dict
from ..dataset.manifest import MANIFEST, load_manifest
from ..dataset.reader import list_pairs
from ..dataset.split import split_pairs
from ..errors import ConfigError, InputError, Terminated, WeakrectError
from ..io import atomic
from ..io.lock import STATE_DIR, acquire_lock
from . import losses
from .config import DEFAULT_EPOCHS, DataConfig, ModelConfig, TrainConfig, build_config, sectioned
from .data import IMAGE_MEAN, IMAGE_STD, Augmentation, PairDataset, make_loader
from .geometry import euler2mat, pose_vec2mat, rotation_warp
from .networks import POSE_SCALE, DispResNet, PoseResNet, RotationNet, init_from_imagenet
from .precision import autocast, resolve_precision
from .pretrained import encoder_weights
from .resnet import ResNet18Encoder, read_torch_file

log = logging.getLogger("weakrect")

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
MODEL = "model.pt"  # the weights alone, beside the run's checkpoints
# what the networks' input is, recorded with the weights: images in [0, 1], then data.normalize
# "passes": how often the networks' input was normalised; checkpoints of 2026-12-15 to 2026-12-18
# recorded the normalisation without it, when the encoder normalised the normalised images again
INPUT_NORMALISATION = {"mean": IMAGE_MEAN, "std": IMAGE_STD, "passes": 1}
RNG_KEY = "rng"  # in checkpoints/last.pt: the state of the training's generator (training_losses)
RNG_SEED_OFFSET = 7919  # the generator's seed is optim.seed plus this (not torch's global seed)


@dataclass
class TrainResult:
    """What a finished (or already complete) run did."""

    run: Path
    checkpoint: Path
    start_step: int
    step: int
    first_loss: float | None
    last_loss: float | None
    seconds: float
    steps_per_s: float
    batch_size: int
    size: tuple[int, int]  # (width, height)
    num_pairs: int


class SCDepth(nn.Module):
    """The networks of a run: depth, pose and (with ARN) rotation."""

    def __init__(
        self, arn: bool = False, pose_scale: float = POSE_SCALE, upsample: str = "nearest", rotation_gain: float = 1.0
    ):
        super().__init__()
        self.depth_net = DispResNet(upsample)
        self.pose_net = PoseResNet(pose_scale, rotation_gain)
        self.rotation_net = RotationNet() if arn else None

    @classmethod
    def from_config(cls, model: ModelConfig) -> SCDepth:
        """The networks a run's ``[model]`` settings describe (training, and reading its checkpoint back)."""
        return cls(model.arn, model.pose_scale, model.upsample, model.rotation_gain)


def resolve_device(name: str | None) -> torch.device:
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but CUDA is not available")
    return torch.device(name)


def training_losses(
    model: SCDepth,
    img0: torch.Tensor,
    img1: torch.Tensor,
    K: torch.Tensor,
    cfg: TrainConfig,
    generator: torch.Generator | None = None,
    R: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The weighted loss and each term for a batch of pairs ((B, 3, H, W) normalised as
    ``data.normalize`` does, which ``PairDataset`` samples are; K (B, 3, 3)). ``generator`` draws the
    ARN's random fallback rotations. ``R`` (B, 3, 3), the samples' stored rotation, replaces the pose
    network's rotation under ``model.pose_rotation = "stored"`` (and is needed there). With the ARN,
    ``rot_before`` and ``rot_after`` (the mean predicted ``|angle|`` before and after rectification,
    radians) are reported, not optimised."""
    terms: dict[str, torch.Tensor] = {}
    valid1 = None
    lc = cfg.loss
    arn = model.rotation_net
    if arn is not None:
        # ARN (sc_depth_pl SC_DepthV2.rectify_imgs): rotate frame 1 onto frame 0's orientation before
        # the depth and pose losses. Then the rotation left between 0 and the warped 1 must be smaller
        # (triplet), and the rotation from the warped 1 back to 1 must be the one applied (consistency).
        rot = arn(img0, img1)
        img1_rect, valid1 = rotation_warp(img1, euler2mat(rot), K)
        rot_after = arn(img0, img1_rect)
        terms["rot_triplet"] = losses.rotation_triplet_loss(
            rot, rot_after, lc.rot_triplet_margin, lc.rot_triplet_detach
        )
        terms["rot_before"] = rot.detach().abs().mean()
        terms["rot_after"] = rot_after.detach().abs().mean()
        terms["rot_consistency"] = losses.rotation_consistency_loss(
            arn,
            img1,
            img1_rect,
            rot,
            K,
            low=lc.rot_consistency_min,
            high=lc.rot_consistency_max,
            detach=lc.rot_consistency_detach,
            fallback=lc.rot_consistency_fallback,
            random_max=lc.rot_random_max,
            generator=generator,
        ).loss
        img1 = img1_rect
    b = img0.shape[0]
    disps = model.depth_net(torch.cat([img0, img1]))
    poses = model.pose_net(torch.cat([img0, img1]), torch.cat([img1, img0]))
    pose01, pose10 = pose_vec2mat(poses[:b]), pose_vec2mat(poses[b:])
    if cfg.model.pose_rotation == "stored":  # the dataset's rotation; the network's translation alone learns
        if R is None:
            raise ConfigError("model.pose_rotation = stored needs the samples' stored rotation R")
        R = R.to(pose01)
        pose01 = torch.cat([R, pose01[:, :, 3:]], 2)
        pose10 = torch.cat([R.transpose(1, 2), pose10[:, :, 3:]], 2)
    photo = geometry = smooth = img0.new_zeros(())
    h, w = img0.shape[-2:]
    # SC-SfMLearner's multi-scale loss: each coarser scale's depth upsampled (nearest) to the images'
    # size and scored there with the same K and masks, the scales' terms summed; smoothness on scale 0
    for s in range(cfg.loss.num_scales):
        depth0, depth1 = (1.0 / disps[s]).split(b)
        if depth0.shape[-2:] != (h, w):
            depth0, depth1 = (F.interpolate(d, size=(h, w), mode="nearest") for d in (depth0, depth1))
        p, g = losses.photo_and_geometry_loss(
            img0,
            img1,
            depth0,
            depth1,
            pose01,
            pose10,
            K,
            valid1=valid1,
            min_optimize=lc.min_optimize,
            use_ssim=lc.ssim,
            ssim_window=lc.ssim_window,
            use_auto_mask=lc.auto_mask,
            auto_mask_clamp=lc.auto_mask_clamp,
            use_dynamic_mask=lc.dynamic_mask,
            dynamic_mask_detach=lc.dynamic_mask_detach,
        )
        photo, geometry = photo + p, geometry + g
    depth0, depth1 = (1.0 / disps[0]).split(b)
    smooth = losses.smoothness_loss(depth0, img0)
    if lc.smooth_both_frames:
        smooth = (smooth + losses.smoothness_loss(depth1, img1)) / 2
    terms.update(photo=photo, geometry=geometry, smooth=smooth)
    total = cfg.loss.photo_weight * photo + cfg.loss.geometry_weight * geometry + cfg.loss.smooth_weight * smooth
    if model.rotation_net is not None:
        total = (
            total
            + cfg.loss.rot_triplet_weight * terms["rot_triplet"]
            + cfg.loss.rot_consistency_weight * terms["rot_consistency"]
        )
    terms["loss"] = total
    return terms


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A file written by ``train``: a training checkpoint (``model`` and ``optimizer``) or a run's
    weights (``weights``); raises InputError when it is neither."""
    ckpt = read_torch_file(path, "checkpoint")
    if not isinstance(ckpt, dict) or not {"step", "config"} <= set(ckpt) or not {"model", "weights"} & set(ckpt):
        raise InputError(f"{path} is not a weakrect training checkpoint or model")
    return ckpt


def trained_renormalised(ckpt: dict[str, Any]) -> bool:
    """Whether a checkpoint's networks were trained on images normalised twice: the data pipeline's
    normalisation, then the encoder's own again (weakrect from 2026-12-15 to 2026-12-18, whose
    checkpoints record ``input`` without ``passes``). Earlier checkpoints (no ``input``) took images
    in [0, 1] and normalised them once, inside: the same networks as today's, fed normalised images."""
    recorded = ckpt.get("input")
    return isinstance(recorded, dict) and "passes" not in recorded


def match_input(ckpt: dict[str, Any], *nets: nn.Module) -> None:
    """Make the encoders of ``nets`` take their input as ``ckpt``'s networks were trained to: a second
    normalisation inside (``ResNet18Encoder.renormalise``) for those that were trained on images
    normalised twice (:func:`trained_renormalised`)."""
    twice = trained_renormalised(ckpt)
    for net in nets:
        for module in net.modules():
            if isinstance(module, ResNet18Encoder):
                module.renormalise = twice


def checkpoint_weights(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The networks' state dict of what :func:`load_checkpoint` read (a run's weights or a checkpoint)."""
    return ckpt.get("weights", ckpt.get("model"))


# the manifest entries that decide a dataset's pairs: not when it was written, nor which matching
# engine (identical matches) or how long a rerun of preprocess that reused every shard took
_DATASET_IDENTITY = ("format", "version", "fingerprint", "num_pairs", "shards", "derived")


def _dataset_fingerprints(datasets: list[str]) -> list[dict[str, str]]:
    rows = []
    for d in datasets:
        manifest = load_manifest(d)
        identity = {k: manifest.get(k) for k in _DATASET_IDENTITY} if "fingerprint" in manifest else manifest
        # "manifest": the whole manifest's, what checkpoints recorded before (still accepted by --resume)
        rows.append(
            {"path": str(Path(d).resolve()), "fingerprint": fingerprint(identity), "manifest": fingerprint(manifest)}
        )
    return rows


def _warn_repeated_datasets(datasets: list[str]) -> None:
    """A dataset given more than once is trained on that many times as often: said, in case it is a
    slip (``weakrect train ds ds``) and not a weighting."""
    counts = Counter(os.path.realpath(d) for d in datasets)
    for path, n in counts.items():
        if n > 1:
            log.warning("%s is given %d times: its pairs are drawn %d times as often as once", path, n, n)


def _check_stored_sizes(datasets: list[str], size: tuple[int, int] | None) -> None:
    """InputError when the datasets store their pairs at different sizes and no training size is
    given: training at the first one's would stretch the others' pairs without a word."""
    if size is not None or len(datasets) < 2:
        return
    sizes: dict[tuple[int, int], list[str]] = {}
    for d in datasets:
        rectify = load_manifest(d).get("config", {}).get("rectify", {})
        if "width" in rectify and "height" in rectify:
            sizes.setdefault((int(rectify["width"]), int(rectify["height"])), []).append(str(d))
    if len(sizes) > 1:
        listed = "; ".join(f"{w}x{h}: {', '.join(paths)}" for (w, h), paths in sizes.items())
        raise InputError(
            f"the datasets store their pairs at different sizes ({listed}); pass --width and --height to "
            f"train them all at one size"
        )


def checkpoint_config(ckpt: dict[str, Any]) -> TrainConfig:
    """The TrainConfig a checkpoint was trained with (weakrect 0.1's flat settings are sectioned)."""
    return build_config(sectioned(ckpt["config"]))


def _augmentation(data: DataConfig) -> Augmentation | None:
    if not data.augment:
        return None
    jitter = data.colour_jitter
    return Augmentation(brightness=jitter, contrast=jitter, saturation=jitter)


def _check_resumable(ckpt: dict[str, Any], cfg: TrainConfig, datasets: list[dict[str, str]]) -> None:
    if trained_renormalised(ckpt):
        raise ConfigError(
            "--resume: this run was trained by a weakrect (2026-12-15 to 2026-12-18) whose networks "
            "normalised their input a second time; today's take it as the references' do, so its "
            "training cannot go on (eval still scores it as it was trained): start a new run in another --out"
        )
    old, new = checkpoint_config(ckpt).identity(), cfg.identity()
    changed = sorted(
        f"{section}.{k}"
        for section in set(old) | set(new)
        for k in set(old.get(section, {})) | set(new.get(section, {}))
        if old.get(section, {}).get(k) != new.get(section, {}).get(k)
    )
    if changed:

        def value(values: dict[str, Any], key: str) -> Any:
            section, name = key.split(".")
            return values.get(section, {}).get(name)

        detail = ", ".join(f"{k}: {value(old, k)!r} -> {value(new, k)!r}" for k in changed)
        raise ConfigError(
            f"--resume with different training settings ({detail}); use the run's own settings or a new --out"
        )
    trained = [d["fingerprint"] for d in ckpt.get("datasets", [])]
    if len(trained) != len(datasets) or any(
        fp not in (d["fingerprint"], d["manifest"]) for fp, d in zip(trained, datasets)
    ):
        raise ConfigError("--resume with other datasets than the run was trained on")


PREVIOUS, DIVERGED = "previous", "diverged"  # checkpoints kept beside last.pt and model.pt (see _train)


def _aside(path: Path, tag: str) -> Path:
    """``last.pt`` -> ``last.<tag>.pt``: a checkpoint kept beside the current one."""
    return path.with_name(f"{path.stem}.{tag}{path.suffix}")


def _link_or_copy(source: Path, target: Path) -> None:
    """``target`` as another name of ``source`` (a hard link: instant, and ``source`` is never missing
    meanwhile), or a copy where the file system has no hard links."""
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def _keep_aside(paths: tuple[Path, ...], tag: str) -> None:
    for path in paths:
        if path.is_file():
            _link_or_copy(path, _aside(path, tag))


def _restore_previous(paths: tuple[Path, ...]) -> bool:
    """Keep each of ``paths`` as ``*.diverged.pt`` and put its ``*.previous.pt`` back in its place;
    True when there was a previous one (else the path is removed: no checkpoint before it)."""
    restored = False
    for path in paths:
        if path.is_file():
            _link_or_copy(path, _aside(path, DIVERGED))
        previous = _aside(path, PREVIOUS)
        if previous.is_file():
            os.replace(previous, path)
            restored = True
        else:
            path.unlink(missing_ok=True)
    return restored


def _atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` atomically; WeakrectError naming the file (and the free space) when it
    cannot be written, as on a full disk, where torch raises a RuntimeError of its own."""
    try:
        with atomic.atomic_path(path) as tmp:
            torch.save(obj, tmp)
    except (OSError, RuntimeError) as exc:
        raise WeakrectError(f"cannot write {path}: {atomic.why(exc, path)}") from exc


@torch.no_grad()
def _validate(model: SCDepth, dataset: PairDataset, cfg: TrainConfig, device: torch.device) -> dict[str, float]:
    """Mean loss terms over the validation pairs (no augmentation, networks in eval mode; the ARN's
    random fallback from a generator of its own, the same at every validation)."""
    model.eval()
    generator = torch.Generator().manual_seed(0)
    sums: dict[str, float] = {}
    count = 0
    for batch in make_loader(dataset, cfg.data.batch_size, 0, len(dataset)):
        img0, img1, K, R = (batch[k].to(device) for k in ("img0", "img1", "K", "R"))
        terms = training_losses(model, img0, img1, K, cfg, generator, R)
        n = batch["img0"].shape[0]
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * n
        count += n
    model.train()
    return {k: v / count for k, v in sums.items()}


def _write_validation(
    metrics, step: int, model: SCDepth, dataset: PairDataset, cfg: TrainConfig, device: torch.device
) -> None:
    metrics.write(json.dumps({"step": step, "split": "val", **_validate(model, dataset, cfg, device)}) + "\n")
    metrics.flush()


class _StopFlag:
    """SIGINT and SIGTERM handler: the first Ctrl-C (or SIGTERM, as a cluster's time limit sends)
    asks the loop to stop after the current step, a second one interrupts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = {signum: signal.signal(signum, self._handle) for signum in self.SIGNALS}
        return self

    def interruption(self) -> KeyboardInterrupt:
        """What the stop raises: Terminated for SIGTERM, KeyboardInterrupt for Ctrl-C."""
        return Terminated() if self.signum == signal.SIGTERM else KeyboardInterrupt()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        self.requested, self.signum = True, signum

    def __exit__(self, *exc: Any) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)


def train(
    cfg: TrainConfig,
    *,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    progress: Callable[..., None] | None = None,
) -> TrainResult:
    """Train SC-Depth on ``cfg.datasets`` into the run folder ``cfg.out`` (see the module docstring).

    ``on_step(step, terms)`` is called after every optimiser step; ``progress(event, **info)`` with
    ``start`` (``step``, ``total``), ``step`` (``step``, ``loss``, ``logged``), ``checkpoint`` (``step``,
    ``model``: the weights just written) and ``end`` (``step``).
    Raises ConfigError for a clash with an existing run, DatasetError for unreadable data,
    WeakrectError for a non-finite loss, and KeyboardInterrupt after saving on Ctrl-C (the checkpoint
    is ``RUN/checkpoints/last.pt``).
    ``cfg.runtime.threads`` holds only while training (torch's thread count is restored afterwards).
    """
    cfg.validate()
    run = Path(cfg.out)
    if run.exists() and not run.is_dir():
        raise InputError(f"--out {run} exists and is not a folder")
    _refuse_foreign_out(run)
    if cfg.resume and not run.is_dir():  # said before anything is made there
        raise ConfigError(f"--resume: {run} does not exist; without --resume it starts a new run there")
    run.mkdir(parents=True, exist_ok=True)
    # one run at a time in a folder: a second would take the first's records for a dead run's
    lock = acquire_lock(run, "--out")
    previous_threads = torch.get_num_threads()
    if cfg.runtime.threads:
        torch.set_num_threads(cfg.runtime.threads)
    try:
        return _train(cfg, on_step, progress or _no_progress)
    finally:
        torch.set_num_threads(previous_threads)
        lock.release()


# what a training run keeps in its folder (beside what the experiment adds to its runs' folders)
RUN_FILES = ("config.json", "metrics.jsonl", MODEL, CHECKPOINT_DIR)


def _refuse_foreign_out(run: Path) -> None:
    """InputError when ``--out`` is a dataset (its manifest.json) or a non-empty folder that holds
    nothing of a training run: a run's files would be mixed into someone else's."""
    if not run.is_dir():
        return
    if (run / MANIFEST).exists():
        raise InputError(f"--out {run} is a dataset folder (it holds manifest.json); choose another --out")
    entries = [p for p in run.iterdir() if p.name != STATE_DIR]
    if entries and not any((run / name).exists() for name in RUN_FILES):
        raise InputError(f"--out {run} is a non-empty folder that holds no training run; choose an empty or new one")


def _no_progress(event: str, **info: Any) -> None:
    pass


def _train(
    cfg: TrainConfig, on_step: Callable[[int, dict[str, float]], None] | None, progress: Callable[..., None]
) -> TrainResult:
    run = Path(cfg.out)
    ckpt_dir = run / CHECKPOINT_DIR
    last = ckpt_dir / LAST
    device = resolve_device(cfg.runtime.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    datasets = _dataset_fingerprints(cfg.datasets)
    ckpt = None
    if not last.exists() and not (run / MODEL).exists() and (run / "config.json").exists():
        # a run stopped before its first checkpoint (killed, out of memory): nothing to resume, and
        # nothing of it to keep, so it starts again
        log.warning("%s holds no checkpoint (its run stopped before the first one): starting it again", run)
        (run / "config.json").unlink()
        (run / "metrics.jsonl").unlink(missing_ok=True)
    elif cfg.resume:
        if not last.is_file():
            raise ConfigError(f"--resume: {last} does not exist")
        ckpt = load_checkpoint(last)
        _check_resumable(ckpt, cfg, datasets)
    elif last.exists() or (run / MODEL).exists() or (run / "config.json").exists():
        raise ConfigError(f"{run} already holds a training run; pass --resume to continue it or choose another --out")

    size = (cfg.data.width, cfg.data.height) if cfg.data.width is not None and cfg.data.height is not None else None
    _check_stored_sizes(cfg.datasets, size)
    _warn_repeated_datasets(cfg.datasets)
    train_refs, val_refs = split_pairs(list_pairs(cfg.datasets), cfg.data.val_fraction)
    if cfg.data.val_fraction > 0 and not val_refs:
        log.warning(
            "--val-fraction %g gives no validation pairs: the split holds out whole sequences, and these "
            "datasets have %d; every pair trains",
            cfg.data.val_fraction,
            len({r.sequence for r in train_refs}),
        )
    train_set = PairDataset(train_refs, size, _augmentation(cfg.data), cfg.optim.seed, shuffle=True)
    val_set = PairDataset(val_refs, train_set.size, None, cfg.optim.seed, shuffle=False) if val_refs else None
    total = cfg.optim.steps or math.ceil((cfg.optim.epochs or DEFAULT_EPOCHS) * len(train_set) / cfg.data.batch_size)

    torch.manual_seed(cfg.optim.seed)
    model = SCDepth.from_config(cfg.model)
    start = 0
    if ckpt is not None:
        if int(ckpt["step"]) > total:
            raise ConfigError(
                f"{run} is at step {ckpt['step']}, past the {total} steps asked for; --resume continues a run "
                f"to more steps (nothing was changed)"
            )
        model.load_state_dict(ckpt["model"])
        start = int(ckpt["step"])
        if start == total:
            log.info("%s has trained its %d steps already: nothing to do (a larger --steps trains it on)", run, total)
        initialised = ckpt.get("initialised_from", "resumed")
    else:
        weights, initialised = encoder_weights(cfg.model.pretrained)
        if weights is not None:
            nets = [model.depth_net, model.pose_net] + ([model.rotation_net] if model.rotation_net is not None else [])
            init_from_imagenet(weights, *nets)
    precision = resolve_precision(cfg.runtime.precision, device)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, betas=(0.9, 0.999))
    if ckpt is not None and "optimizer" in ckpt:
        optimizer.load_state_dict(ckpt["optimizer"])
    # the training's own random draws (the ARN's random fallback rotations), apart from torch's
    # global generator and kept in the checkpoint, so that a resumed run draws the same
    generator = torch.Generator().manual_seed(cfg.optim.seed + RNG_SEED_OFFSET)
    if ckpt is not None and ckpt.get(RNG_KEY) is not None:
        generator.set_state(ckpt[RNG_KEY])
    del ckpt

    ckpt_dir.mkdir(parents=True, exist_ok=True)
    info = {
        "config": cfg.sections(),
        "device": str(device),
        "precision": precision,
        "initialised_from": initialised,
        "size": list(train_set.size),
        "num_train_pairs": len(train_set),
        "num_val_pairs": len(val_set) if val_set is not None else 0,
        "total_steps": total,
        "datasets": datasets,
        "weakrect_version": __version__,
    }
    atomic.write_json(run / "config.json", info)

    def save(step: int, provisional: bool = False) -> Path:
        # the weights alone (RUN/model.pt, what eval and sharing need) apart from the training state
        # (checkpoints/last.pt: weights, optimiser moments, step; what --resume needs)
        about = {
            "step": step,
            "config": to_dict(cfg),
            "size": list(train_set.size),
            "datasets": datasets,
            "input": INPUT_NORMALISATION,
            "initialised_from": initialised,
            "weakrect_version": __version__,
        }
        weights = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
        state = {"model": weights, "optimizer": optimizer.state_dict(), RNG_KEY: generator.get_state(), **about}
        if provisional:
            _keep_aside((last, run / MODEL), PREVIOUS)
        _atomic_torch_save(state, last)  # first, so that a model.pt always has a last.pt to resume from
        _atomic_torch_save({"weights": weights, **about}, run / MODEL)
        if cfg.runtime.keep_checkpoints:
            _atomic_torch_save(state, ckpt_dir / f"step_{step:07d}.pt")
        progress("checkpoint", step=step, model=run / MODEL)
        return last

    # A checkpoint taken while training is provisional until the next step's loss is finite: the
    # update before it may have diverged (its weights finite, the next forward not). The checkpoint it
    # replaces is kept beside it (last.previous.pt, model.previous.pt) until then; a non-finite loss
    # puts that one back and keeps the suspect one as last.diverged.pt and model.diverged.pt. A run
    # killed in between resumes from the provisional one and settles it at its first step.
    provisional = _aside(last, PREVIOUS).is_file()
    saved_step: int | None = start if last.is_file() and not provisional else None  # the step last.pt holds
    previous_step: int | None = None

    step = start
    first_loss = last_loss = None
    t0 = time.perf_counter()
    progress("start", step=start, total=total)
    loader = make_loader(
        train_set,
        cfg.data.batch_size,
        start * cfg.data.batch_size,
        total * cfg.data.batch_size,
        cfg.runtime.num_workers,
        cfg.runtime.worker_start_method,
        pin_memory=device.type == "cuda",
    )
    model.train()
    with _StopFlag() as stop, open(run / "metrics.jsonl", "a") as metrics:
        try:
            for batch in loader:
                img0, img1, K, R = (batch[k].to(device, non_blocking=True) for k in ("img0", "img1", "K", "R"))
                with autocast(device, precision):
                    terms = training_losses(model, img0, img1, K, cfg, generator, R)
                values = {k: float(v.detach()) for k, v in terms.items()}
                loss = values["loss"]
                if not math.isfinite(loss):
                    if provisional and last.is_file():  # the checkpoint of this very state: set aside
                        restored = _restore_previous((last, run / MODEL))
                        before = f" (step {previous_step})" if previous_step is not None else ""
                        kept = (
                            f"the last checkpoint is {last}{before}; step {step}'s, whose weights gave this loss, "
                            f"is kept as {_aside(last, DIVERGED)}"
                            if restored
                            else f"no checkpoint before step {step}'s, whose weights gave this loss (kept as "
                            f"{_aside(last, DIVERGED)})"
                        )
                    else:
                        kept = f"the last checkpoint is {last}" if last.is_file() else "no checkpoint was written yet"
                    raise WeakrectError(f"the loss is {loss} at step {step + 1}; {kept}")
                if provisional:  # the last checkpoint's weights gave a finite loss: it stands
                    for path in (last, run / MODEL):
                        _aside(path, PREVIOUS).unlink(missing_ok=True)
                    provisional = False
                optimizer.zero_grad(set_to_none=True)
                terms["loss"].backward()
                optimizer.step()
                step += 1
                first_loss = loss if first_loss is None else first_loss
                last_loss = loss
                if step % cfg.runtime.log_every == 0 or step == start + 1 or step == total:
                    record = {
                        "step": step,
                        "split": "train",
                        **values,
                        "epoch": step * cfg.data.batch_size / len(train_set),
                        "lr": optimizer.param_groups[0]["lr"],
                        "steps_per_s": (step - start) / max(time.perf_counter() - t0, 1e-9),
                        "time": time.time(),
                    }
                    metrics.write(json.dumps(record) + "\n")
                    metrics.flush()
                    progress("step", step=step, loss=loss, logged=True)
                else:
                    progress("step", step=step, loss=loss, logged=False)
                if on_step is not None:
                    on_step(step, values)
                if stop.requested:
                    break
                if step % cfg.runtime.checkpoint_every == 0 and step < total:
                    previous_step, saved_step = saved_step, step
                    save(step, provisional=True)  # it stands once the next step's loss is finite
                    provisional = True
                    if val_set is not None:
                        _write_validation(metrics, step, model, val_set, cfg, device)
            save(step)
            if val_set is not None and not stop.requested and step > start:
                _write_validation(metrics, step, model, val_set, cfg, device)
        finally:
            progress("end", step=step)
    if stop.requested:
        raise stop.interruption()
    seconds = time.perf_counter() - t0
    return TrainResult(
        run=run,
        checkpoint=last,
        start_step=start,
        step=step,
        first_loss=first_loss,
        last_loss=last_loss,
        seconds=seconds,
        steps_per_s=(step - start) / seconds if seconds > 0 else 0.0,
        batch_size=cfg.data.batch_size,
        size=train_set.size,
        num_pairs=len(train_set),
    )
