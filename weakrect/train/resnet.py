"""ResNet-18 in plain torch, with torchvision's module and state-dict names.

torchvision cannot be installed beside this project's torch, so the encoder is written here; its
parameter names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ...) match
torchvision's ``resnet18`` so that an ImageNet state dict saved from torchvision loads as it is.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import torch
from torch import nn

from ..errors import InputError

log = logging.getLogger("weakrect")

# Channels of the five feature maps the encoder returns (strides 2, 4, 8, 16, 32).
ENCODER_CHANNELS = (64, 64, 128, 256, 512)

# The input normalisation of monodepth2 and SC-Depth, for images in [0, 1]: the data pipeline applies
# it (weakrect.train.data.normalize); the encoder applies it again only for the networks that weakrect
# trained that way by mistake (``renormalise``, below).
INPUT_MEAN = 0.45
INPUT_STD = 0.225


class BasicBlock(nn.Module):
    """torchvision's two-convolution residual block."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, 1, stride, bias=False), nn.BatchNorm2d(channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """ResNet-18 without its classifier, returning the five feature maps of a (B, C, H, W) image.

    Input: images normalised as the data pipeline gives them (``(x - 0.45) / 0.225`` of RGB in
    [0, 1], :func:`weakrect.train.data.normalize`), ``in_channels`` = 3 x number of stacked images;
    the encoder takes them as they are, as both references' encoders do. ``renormalise = True``
    normalises them a second time, as weakrect's encoder did from 2026-12-15 to 2026-12-18: only for
    networks trained that way (``trainer.trained_renormalised``).
    Output: a list of (B, 64, H/2, W/2), (B, 64, H/4, W/4), (B, 128, H/8, W/8),
    (B, 256, H/16, W/16), (B, 512, H/32, W/32) (sizes rounded up, any H and W are accepted).
    """

    def __init__(self, in_channels: int = 3):
        super().__init__()
        self.in_channels = in_channels
        self.renormalise = False
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if self.renormalise:
            x = (x - INPUT_MEAN) / INPUT_STD
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


def _looks_saved_by_torch(path: str | os.PathLike) -> bool:
    """Whether a file starts as torch.save writes: a zip archive, or (before torch 1.6) a pickle."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return True  # unreadable: the error itself says why
    return head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"


def read_torch_file(path: str | os.PathLike, what: str) -> Any:
    """``torch.load`` of tensors and plain containers only (``weights_only``: a file cannot run code);
    InputError naming ``what`` when the file is missing or is something else: text, a truncated
    file, or a whole pickled model (``torch.save(model)``), which only its own code can read."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises what its unpickler meets: UnpicklingError, KeyError, ...
        # torch's own text is left out where it would mislead: its advice for a weights-only failure
        # is to load with weights_only=False, which runs whatever code the file holds
        if not _looks_saved_by_torch(path):
            raise InputError(f"cannot read {what} {path}: it is not a file torch.save wrote") from exc
        if "weights_only" in str(exc) or "Weights only load failed" in str(exc):
            raise InputError(
                f"cannot read {what} {path}: it pickles objects, not only tensors: save the model's state_dict() "
                f"instead"
            ) from exc
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = first if len(first) <= 300 else first[:300] + "..."
        raise InputError(f"cannot read {what} {path} ({type(exc).__name__}: {first})") from exc


# where trainers keep a state dict in the file they save ({"state_dict": ...}: Lightning and many
# others; {"model": ...}; a weakrect run's model.pt: {"weights": ...})
_STATE_KEYS = ("state_dict", "model", "weights")


def load_torchvision_state(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a torchvision ``resnet18`` state dict: a bare one, one under "state_dict", "model" or
    "weights", and one whose ResNet keys carry a prefix (``module.`` of DataParallel, the
    ``encoder.encoder.`` of SC-Depth's depth network, ``depth_net.encoder.`` of a weakrect run): of the
    prefixes under which a whole ResNet stem lies, one with a 3-channel conv1 (a single image's, not a
    pose network's) and then the shortest is taken, and said in the log."""
    state = read_torch_file(path, "pretrained weights")
    for key in _STATE_KEYS:
        if isinstance(state, dict) and "conv1.weight" not in state and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise InputError(f"{path} is not a ResNet-18 state dict in torchvision's format (not a dict of tensors)")
    stems = [k[: -len("conv1.weight")] for k in state if isinstance(k, str) and k.endswith("conv1.weight")]
    stems = [p for p in stems if f"{p}bn1.weight" in state and f"{p}layer1.0.conv1.weight" in state]
    if not stems:
        raise InputError(
            f"{path} is not a ResNet-18 state dict in torchvision's format: no conv1.weight beside bn1 and "
            f"layer1 under any prefix (its first keys: {', '.join(map(str, list(state)[:4]))})"
        )
    # a single image's ResNet first (a pose network's takes two), then the outermost, then file order
    prefix = min(stems, key=lambda p: (getattr(state[f"{p}conv1.weight"], "shape", (0, 0))[1:2] != (3,), len(p)))
    if prefix:
        log.info("pretrained weights: the ResNet-18 under %r in %s", prefix, path)
        state = {k[len(prefix) :]: v for k, v in state.items() if isinstance(k, str) and k.startswith(prefix)}
    return state


def load_pretrained(encoder: ResNet18Encoder, state: dict[str, torch.Tensor]) -> None:
    """Copy ImageNet weights into ``encoder``; a first layer over n stacked images gets the
    3-channel kernel repeated n times and divided by n (monodepth2's rule), so a stack of n equal
    images gives the pretrained response. Raises InputError when the weights do not fit."""
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    conv1 = state["conv1.weight"]
    if conv1.shape[1] != 3:
        raise InputError(f"pretrained conv1 has {conv1.shape[1]} input channels; expected 3")
    if encoder.in_channels != 3:
        if encoder.in_channels % 3:
            raise InputError(f"cannot spread a 3-channel conv1 over {encoder.in_channels} channels")
        n = encoder.in_channels // 3
        state = dict(state, **{"conv1.weight": conv1.repeat(1, n, 1, 1) / n})
    try:
        missing, unexpected = encoder.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a tensor of the wrong shape
        raise InputError(f"pretrained weights do not fit ResNet-18: {exc}") from exc
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise InputError(
            "pretrained weights do not match ResNet-18: "
            f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}"
        )
