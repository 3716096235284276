"""``weakrect train``: SC-Depth (optionally with the Auto-Rectify Network) on weakrect shards.

A plain PyTorch loop. One run lives in one folder::

    RUN/config.json                 the TrainConfig, the resolved device and the datasets' fingerprints
    RUN/metrics.jsonl               one JSON object per logged step (train) or validation
    RUN/checkpoints/last.pt         model, optimiser, step, config; rewritten atomically
    RUN/checkpoints/step_XXXXXXX.pt with keep_checkpoints, a copy at every checkpoint

Ctrl-C finishes the step under way, writes ``last.pt`` and then raises KeyboardInterrupt; a second
Ctrl-C stops at once. ``resume`` continues from ``last.pt`` with the step count going on.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from .. import __version__, shards
from ..config import fingerprint, merge, require, to_dict
from ..errors import ConfigError, InputError, WeakrectError
from . import losses
from .data import Augmentation, PairDataset, make_loader
from .geometry import euler2mat, pose_vec2mat, rotation_warp, scale_intrinsics
from .networks import DispResNet, PoseResNet, RotationNet, init_from_imagenet
from .progress import Progress
from .resnet import load_torchvision_state
from .split import list_pairs, split_pairs

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
DEFAULT_EPOCHS = 20

# Settings that may change when a run is resumed: they do not change what is learnt.
RUNTIME_KEYS = frozenset(
    {"out", "steps", "epochs", "num_workers", "worker_start_method", "device", "log_every",
     "checkpoint_every", "keep_checkpoints", "resume", "progress", "threads", "pretrained"}
)


@dataclass
class TrainConfig:
    """Everything ``train`` needs; built with ``config.merge`` (unknown keys are errors)."""

    datasets: list[str] = field(default_factory=list)
    out: str = ""
    steps: int | None = None  # total optimiser steps; or
    epochs: int | None = None  # passes over the training pairs (DEFAULT_EPOCHS when neither is set)
    batch_size: int = 8
    lr: float = 1e-4
    width: int | None = None  # training resolution; default: the stored images'
    height: int | None = None
    num_workers: int = 4
    worker_start_method: str | None = None  # fork / spawn / forkserver; default: the platform's
    device: str | None = None  # cpu / cuda; default: cuda when available
    pretrained: str | None = None  # torchvision ResNet-18 ImageNet state dict
    arn: bool = False
    photo_weight: float = 1.0
    smooth_weight: float = 0.1
    geometry_weight: float = 0.5
    rot_triplet_weight: float = 0.5
    rot_triplet_margin: float = 0.1
    rot_consistency_weight: float = 0.1
    num_scales: int = 1  # disparity scales in the loss (SC-Depth's release uses 1)
    ssim: bool = True
    auto_mask: bool = True
    dynamic_mask: bool = True  # the self-discovered mask
    augment: bool = True
    val_fraction: float = 0.0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 1000
    keep_checkpoints: bool = False
    resume: bool = False
    progress: bool = True
    threads: int | None = None  # torch CPU threads; default: torch's

    def validate(self) -> None:
        require(bool(self.datasets), "train needs at least one dataset")
        require(bool(self.out), "train needs an output folder (--out)")
        require(not (self.steps is not None and self.epochs is not None), "give --steps or --epochs, not both")
        require(self.steps is None or self.steps > 0, "--steps must be positive")
        require(self.epochs is None or self.epochs > 0, "--epochs must be positive")
        require(self.batch_size > 0, "--batch-size must be positive")
        require(self.lr > 0, "--lr must be positive")
        require((self.width is None) == (self.height is None), "give both --width and --height, or neither")
        require(self.width is None or (self.width >= 32 and self.height >= 32), "--width and --height must be >= 32")
        require(self.num_workers >= 0, "--num-workers must be >= 0")
        require(self.worker_start_method in (None, "fork", "spawn", "forkserver"), "--worker-start-method must be fork, spawn or forkserver")
        require(self.device in (None, "cpu", "cuda") or str(self.device).startswith("cuda:"), "--device must be cpu or cuda")
        require(1 <= self.num_scales <= 4, "--num-scales must be 1 to 4")
        require(0.0 <= self.val_fraction < 1.0, "--val-fraction must be in [0, 1)")
        require(self.log_every > 0 and self.checkpoint_every > 0, "--log-every and --checkpoint-every must be positive")
        require(self.threads is None or self.threads > 0, "--threads must be positive")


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

    def __init__(self, arn: bool = False):
        super().__init__()
        self.depth_net = DispResNet()
        self.pose_net = PoseResNet()
        self.rotation_net = RotationNet() if arn else None


def resolve_device(name: str | None) -> torch.device:
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but CUDA is not available")
    return torch.device(name)


def training_losses(model: SCDepth, img0: torch.Tensor, img1: torch.Tensor, K: torch.Tensor, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """The weighted loss and each term for a batch of pairs ((B, 3, H, W) in [0, 1], K (B, 3, 3))."""
    terms: dict[str, torch.Tensor] = {}
    valid1 = None
    if model.rotation_net is not None:
        # ARN: rotate frame 1 onto frame 0's orientation before the depth and pose losses. Then the
        # rotation left between 0 and the warped 1 must be smaller (triplet), and the rotation from
        # the warped 1 back to 1 must be the one applied (consistency).
        rot = model.rotation_net(img0, img1)
        img1_rect, valid1 = rotation_warp(img1, euler2mat(rot), K)
        left, of_warp = model.rotation_net(torch.cat([img0, img1_rect]), torch.cat([img1_rect, img1])).chunk(2)
        terms["rot_triplet"] = losses.rotation_triplet_loss(rot, left, cfg.rot_triplet_margin)
        terms["rot_consistency"] = losses.rotation_consistency_loss(rot, of_warp)
        img1 = img1_rect
    b = img0.shape[0]
    disps = model.depth_net(torch.cat([img0, img1]))
    poses = model.pose_net(torch.cat([img0, img1]), torch.cat([img1, img0]))
    pose01, pose10 = pose_vec2mat(poses[:b]), pose_vec2mat(poses[b:])
    photo = geometry = smooth = img0.new_zeros(())
    h, w = img0.shape[-2:]
    for s in range(cfg.num_scales):
        depth0, depth1 = (1.0 / disps[s]).split(b)
        hs, ws = depth0.shape[-2:]
        if (hs, ws) == (h, w):
            i0, i1, Ks, v1 = img0, img1, K, valid1
        else:
            i0, i1 = (F.interpolate(x, size=(hs, ws), mode="area") for x in (img0, img1))
            Ks = scale_intrinsics(K, ws / w, hs / h)
            v1 = None if valid1 is None else (F.interpolate(valid1, size=(hs, ws), mode="area") > 0.999).to(i0.dtype)
        p, g = losses.photo_and_geometry_loss(
            i0, i1, depth0, depth1, pose01, pose10, Ks, valid1=v1,
            use_ssim=cfg.ssim, use_auto_mask=cfg.auto_mask, use_dynamic_mask=cfg.dynamic_mask,
        )
        photo = photo + p / cfg.num_scales
        geometry = geometry + g / cfg.num_scales
        smooth = smooth + (losses.smoothness_loss(depth0, i0) + losses.smoothness_loss(depth1, i1)) / (2 * cfg.num_scales)
    terms.update(photo=photo, geometry=geometry, smooth=smooth)
    total = cfg.photo_weight * photo + cfg.geometry_weight * geometry + cfg.smooth_weight * smooth
    if model.rotation_net is not None:
        total = total + cfg.rot_triplet_weight * terms["rot_triplet"] + cfg.rot_consistency_weight * terms["rot_consistency"]
    terms["loss"] = total
    return terms


def build_config(values: dict[str, Any] | None = None, **overrides: Any) -> TrainConfig:
    """A validated TrainConfig (unknown keys raise ConfigError)."""
    return merge(TrainConfig, values, **overrides)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint written by ``train`` (raises InputError when it is not one)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError) as exc:
        raise InputError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ckpt, dict) or not {"model", "step", "config"} <= set(ckpt):
        raise InputError(f"{path} is not a weakrect training checkpoint")
    return ckpt


def _dataset_fingerprints(datasets: list[str]) -> list[dict[str, str]]:
    return [{"path": str(Path(d).resolve()), "fingerprint": fingerprint(shards.load_manifest(d))} for d in datasets]


def _identity(config: dict[str, Any]) -> dict[str, Any]:
    """The settings that define what a run learns (all but the runtime ones and the dataset paths)."""
    return {k: v for k, v in config.items() if k not in RUNTIME_KEYS and k != "datasets"}


def _check_resumable(ckpt: dict[str, Any], cfg: TrainConfig, datasets: list[dict[str, str]]) -> None:
    old, new = _identity(ckpt["config"]), _identity(to_dict(cfg))
    changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if changed:
        detail = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)
        raise ConfigError(f"--resume with different training settings ({detail}); use the run's own settings or a new --out")
    if [d["fingerprint"] for d in ckpt.get("datasets", [])] != [d["fingerprint"] for d in datasets]:
        raise ConfigError("--resume with other datasets than the run was trained on")


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".partial")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


@torch.no_grad()
def _validate(model: SCDepth, dataset: PairDataset, cfg: TrainConfig, device: torch.device) -> dict[str, float]:
    """Mean loss terms over the validation pairs (no augmentation, networks in eval mode)."""
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    for batch in make_loader(dataset, cfg.batch_size, 0, len(dataset)):
        terms = training_losses(model, batch["img0"].to(device), batch["img1"].to(device), batch["K"].to(device), cfg)
        n = batch["img0"].shape[0]
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * n
        count += n
    model.train()
    return {k: v / count for k, v in sums.items()}


class _StopFlag:
    """SIGINT handler: the first Ctrl-C asks the loop to stop after the current step, a second one
    interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> "_StopFlag":
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc: Any) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)


def train(cfg: TrainConfig, *, on_step: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train SC-Depth on ``cfg.datasets`` into the run folder ``cfg.out`` (see the module docstring).

    ``on_step(step, terms)`` is called after every optimiser step. Raises ConfigError for a clash with
    an existing run, DatasetError for unreadable data, WeakrectError for a non-finite loss, and
    KeyboardInterrupt after saving on Ctrl-C.
    ``cfg.threads`` holds only while training (torch's thread count is restored afterwards).
    """
    cfg.validate()
    previous_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, on_step)
    finally:
        torch.set_num_threads(previous_threads)


def _train(cfg: TrainConfig, on_step: Callable[[int, dict[str, float]], None] | None) -> TrainResult:
    run = Path(cfg.out)
    ckpt_dir = run / CHECKPOINT_DIR
    last = ckpt_dir / LAST
    device = resolve_device(cfg.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True

    datasets = _dataset_fingerprints(cfg.datasets)
    ckpt = None
    if cfg.resume:
        if not last.is_file():
            raise ConfigError(f"--resume: {last} does not exist")
        ckpt = load_checkpoint(last)
        _check_resumable(ckpt, cfg, datasets)
    elif last.exists() or (run / "config.json").exists():
        raise ConfigError(f"{run} already holds a training run; pass --resume to continue it or choose another --out")

    train_refs, val_refs = split_pairs(list_pairs(cfg.datasets), cfg.val_fraction)
    size = (cfg.width, cfg.height) if cfg.width is not None and cfg.height is not None else None
    train_set = PairDataset(train_refs, size, Augmentation() if cfg.augment else None, cfg.seed)
    val_set = PairDataset(val_refs, train_set.size, None, cfg.seed, shuffle=False) if val_refs else None
    total = cfg.steps or math.ceil((cfg.epochs or DEFAULT_EPOCHS) * len(train_set) / cfg.batch_size)

    torch.manual_seed(cfg.seed)
    model = SCDepth(cfg.arn)
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        start = int(ckpt["step"])
    elif cfg.pretrained:
        nets = [model.depth_net, model.pose_net] + ([model.rotation_net] if model.rotation_net is not None else [])
        init_from_imagenet(load_torchvision_state(cfg.pretrained), *nets)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999))
    if ckpt is not None and "optimizer" in ckpt:
        optimizer.load_state_dict(ckpt["optimizer"])
    del ckpt

    ckpt_dir.mkdir(parents=True, exist_ok=True)
    info = {
        "config": to_dict(cfg),
        "device": str(device),
        "size": list(train_set.size),
        "num_train_pairs": len(train_set),
        "num_val_pairs": len(val_set) if val_set is not None else 0,
        "total_steps": total,
        "datasets": datasets,
        "weakrect_version": __version__,
    }
    _write_json(run / "config.json", info)

    def save(step: int) -> Path:
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "step": step,
            "config": to_dict(cfg),
            "size": list(train_set.size),
            "datasets": datasets,
            "weakrect_version": __version__,
        }
        _atomic_torch_save(state, last)
        if cfg.keep_checkpoints:
            _atomic_torch_save(state, ckpt_dir / f"step_{step:07d}.pt")
        return last

    step = start
    first_loss = last_loss = None
    t0 = time.perf_counter()
    progress = Progress(total, start, enabled=cfg.progress)
    if start >= total:
        progress.enabled = False
    loader = make_loader(
        train_set, cfg.batch_size, start * cfg.batch_size, total * cfg.batch_size,
        cfg.num_workers, cfg.worker_start_method, pin_memory=device.type == "cuda",
    )
    model.train()
    with _StopFlag() as stop, open(run / "metrics.jsonl", "a") as metrics:
        try:
            for batch in loader:
                img0, img1, K = (batch[k].to(device, non_blocking=True) for k in ("img0", "img1", "K"))
                terms = training_losses(model, img0, img1, K, cfg)
                values = {k: float(v.detach()) for k, v in terms.items()}
                loss = values["loss"]
                if not math.isfinite(loss):
                    raise WeakrectError(f"the loss is {loss} at step {step + 1}; the last checkpoint is {last}")
                optimizer.zero_grad(set_to_none=True)
                terms["loss"].backward()
                optimizer.step()
                step += 1
                first_loss = loss if first_loss is None else first_loss
                last_loss = loss
                if step % cfg.log_every == 0 or step == start + 1 or step == total:
                    record = {"step": step, "split": "train", **values,
                              "epoch": step * cfg.batch_size / len(train_set),
                              "lr": optimizer.param_groups[0]["lr"],
                              "steps_per_s": progress.rate(step), "time": time.time()}
                    metrics.write(json.dumps(record) + "\n")
                    metrics.flush()
                    progress.update(step, loss, force=True)
                else:
                    progress.update(step, loss)
                if on_step is not None:
                    on_step(step, values)
                if stop.requested:
                    break
                if step % cfg.checkpoint_every == 0 and step < total:
                    save(step)
                    if val_set is not None:
                        metrics.write(json.dumps({"step": step, "split": "val", **_validate(model, val_set, cfg, device)}) + "\n")
            save(step)
            if val_set is not None and not stop.requested and step > start:
                metrics.write(json.dumps({"step": step, "split": "val", **_validate(model, val_set, cfg, device)}) + "\n")
        finally:
            progress.close()
    if stop.requested:
        print(f"interrupted at step {step}; checkpoint written to {last}", file=sys.stderr)
        raise KeyboardInterrupt
    seconds = time.perf_counter() - t0
    return TrainResult(
        run=run, checkpoint=last, start_step=start, step=step, first_loss=first_loss, last_loss=last_loss,
        seconds=seconds, steps_per_s=(step - start) / seconds if seconds > 0 else 0.0,
        batch_size=cfg.batch_size, size=train_set.size, num_pairs=len(train_set),
    )
