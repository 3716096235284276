"""The whole configuration of `weakrect train`, by section; one field per setting
(``weakrect.config.setting``), so its flag, its config-file key and its ``config.json`` entry agree."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from ..config import (
    check,
    deep_update,
    load_preset,
    merge,
    preset_names,
    require,
    section_fields,
    setting,
    to_dict,
    validate_sections,
)
from ..errors import ConfigError

DEFAULT_EPOCHS = 20
PRECISIONS = ("auto", "fp32", "bf16")  # weakrect.train.precision


@dataclass(frozen=True)
class DataConfig:
    """What the networks see."""

    SECTION: ClassVar[str] = "data"

    batch_size: int = setting(8, "Pairs per optimiser step.")
    width: int | None = setting(None, "Training width in pixels (default: the stored images').")
    height: int | None = setting(None, "Training height in pixels (default: the stored images').")
    augment: bool = setting(
        True,
        "Random flip and scale-and-crop (x and y zoomed apart in [1, 1.15], as both references; K kept consistent).",
    )
    # not in either reference (they train on NYUv2's ~200k frames): without it the rectified arm of
    # the 7-Scenes excerpt (75 pairs, 300 steps of batch 16) overfits, 0.2429 / 0.2318 against 0.1879
    colour_jitter: float = setting(
        0.2,
        "With --augment: brightness, contrast and saturation factors each drawn in [1 - v, 1 + v] (0: none, "
        "as both references; weakrect's 0.2 keeps small datasets from overfitting).",
    )
    val_fraction: float = setting(0.0, "Share of sequences held out for validation losses.")

    def validate(self) -> None:
        check(self, "batch_size", self.batch_size > 0, "must be positive")
        require((self.width is None) == (self.height is None), "give both --width and --height, or neither")
        check(self, "width", self.width is None or self.width >= 32, "must be >= 32")
        check(self, "height", self.height is None or self.height >= 32, "must be >= 32")
        check(self, "val_fraction", 0.0 <= self.val_fraction < 1.0, "must be in [0, 1)")
        check(self, "colour_jitter", 0.0 <= self.colour_jitter < 1.0, "must be in [0, 1)")


@dataclass(frozen=True)
class ModelConfig:
    """The networks."""

    SECTION: ClassVar[str] = "model"

    arn: bool = setting(False, "Auto-Rectify Network: learn and remove the pair's rotation (for unrectified pairs).")
    pretrained: str = setting(
        "auto",
        "Encoder initialisation: imagenet (torchvision's ResNet-18 weights from the torch hub cache, fetched "
        "once online; fails fast offline), auto (imagenet when it can be had, else random, saying so), none, or "
        "a torchvision ResNet-18 state-dict file.",
        metavar="auto|imagenet|none|FILE",
    )
    pose_scale: float = setting(
        0.01,
        "Factor on the pose network's output (radians and translation units); the references' 0.01 makes a "
        "5 deg turn a raw output of about 9.",
    )
    rotation_gain: float = setting(
        1.0,
        "Extra factor on the pose network's three rotation outputs alone, on top of pose_scale (1, the "
        "references'). Where the depth starts (disparity about 5, depth 0.2 in the network's unit) a raw "
        "translation output moves a pixel five times as far as a raw rotation output does; 5 evens that.",
    )
    pose_rotation: str = setting(
        "learned",
        "The rotation the losses warp with: learned (the pose network's, as the references) or stored (the "
        "dataset's own, R1 R R0^T: the estimated rotation of a raw dataset's pair, about the identity in a "
        "rectified one; the pose network then learns the translation alone). A check of how much of the raw "
        "arm's failure is learning the rotation; not with the ARN.",
        choices=("learned", "stored"),
    )

    upsample: str = setting(
        "nearest",
        "The depth decoder's upsampling: nearest (SC-SfMLearner's DispResNet) or bilinear (sc_depth_pl's DepthNet).",
        choices=("nearest", "bilinear"),
    )

    def validate(self) -> None:
        check(self, "pose_scale", self.pose_scale > 0, "must be positive")
        check(self, "rotation_gain", self.rotation_gain > 0, "must be positive")
        check(self, "pose_rotation", not (self.arn and self.pose_rotation == "stored"), "stored cannot go with the ARN")


@dataclass(frozen=True)
class LossConfig:
    """The training objective. The defaults are SC-SfMLearner's pair recipe (V1: its ``train.py`` and
    ``scripts/train_nyu.sh``); sc_depth_pl's SC-DepthV2 (ARN) recipe differs in ``ssim_window``,
    ``auto_mask_clamp``, ``dynamic_mask_detach``, ``min_optimize`` and ``smooth_both_frames``."""

    SECTION: ClassVar[str] = "loss"

    photo_weight: float = setting(1.0, "Photometric loss weight.")
    smooth_weight: float = setting(0.1, "Edge-aware smoothness loss weight.")
    geometry_weight: float = setting(0.5, "Geometry-consistency loss weight.")
    rot_triplet_weight: float = setting(0.5, "ARN rotation-triplet loss weight.")
    rot_triplet_margin: float = setting(0.05, "ARN rotation-triplet margin, radians.")
    rot_triplet_detach: bool = setting(
        False,
        "ARN triplet: the rotation before rectification is a fixed reference (no gradient), so the hinge "
        "cannot be met by inflating the predicted rotation (sc_depth_pl lets the gradient in).",
    )
    rot_consistency_weight: float = setting(0.1, "ARN rotation-consistency loss weight.")
    rot_consistency_min: float = setting(
        0.02, "ARN consistency is on while the predicted rotations' mean |angle| (radians) exceeds this."
    )
    rot_consistency_max: float | None = setting(None, "Upper end of that band, radians (default: none).")
    rot_consistency_detach: bool = setting(
        False, "ARN consistency target (the predicted rotation and the image warped by it) passes no gradient."
    )
    rot_consistency_fallback: str = setting(
        "constant",
        "Outside the band: a constant loss (rot_consistency_min), or recover a known random rotation.",
        choices=("constant", "random"),
    )
    rot_random_max: float = setting(0.05, "Largest angle of the random fallback rotation, radians (uniform).")
    num_scales: int = setting(
        1,
        "Disparity scales in the loss: each coarser one upsampled to the images' size, its photometric and "
        "geometry terms added; smoothness on scale 0 (SC-SfMLearner's multi-scale loss; SC-Depth's releases use 1).",
    )
    ssim: bool = setting(True, "0.15 L1 + 0.85 SSIM (else L1) photometric error.")
    ssim_window: int = setting(3, "SSIM window size in pixels (odd; SC-SfMLearner 3, sc_depth_pl 7).")
    auto_mask: bool = setting(True, "Drop pixels that match better unwarped.")
    auto_mask_clamp: bool = setting(
        True, "Auto-mask compares the L1 clamped to 1 (SC-SfMLearner) with the unwarped error."
    )
    dynamic_mask: bool = setting(True, "Weight the photometric loss by the self-discovered mask.")
    dynamic_mask_detach: bool = setting(
        False, "The self-discovered mask is a weight only (sc_depth_pl), no gradient path into the depths."
    )
    min_optimize: bool = setting(False, "Per pixel, keep only the direction with the lower colour error (sc_depth_pl).")
    smooth_both_frames: bool = setting(
        True, "Smoothness on both frames' depths (SC-SfMLearner), else on frame 0's only (sc_depth_pl)."
    )

    def validate(self) -> None:
        check(self, "num_scales", 1 <= self.num_scales <= 4, "must be 1 to 4")
        check(self, "ssim_window", self.ssim_window >= 3 and self.ssim_window % 2 == 1, "must be odd and >= 3")
        check(self, "rot_consistency_min", self.rot_consistency_min >= 0, "must be >= 0")
        check(
            self,
            "rot_consistency_max",
            self.rot_consistency_max is None or self.rot_consistency_max > self.rot_consistency_min,
            "must be above rot_consistency_min",
        )
        check(self, "rot_random_max", self.rot_random_max > 0, "must be positive")
        check(
            self,
            "rot_consistency_fallback",
            self.rot_consistency_fallback in ("constant", "random"),
            "must be constant or random",
        )


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser and how long it runs."""

    SECTION: ClassVar[str] = "optim"

    lr: float = setting(1e-4, "Adam learning rate.")
    steps: int | None = setting(
        None, "Total optimiser steps (default: the recipe's length: sc-v2-arn 100,000 steps, sc-pairs 50 epochs)."
    )
    epochs: int | None = setting(
        None,
        f"Passes over the training pairs (default: the recipe's length, as --steps; {DEFAULT_EPOCHS} where "
        "no recipe sets one, as in the Python API's bare TrainConfig).",
    )
    seed: int = setting(0, "Seed of initialisation, sampling and augmentation.")

    def validate(self) -> None:
        check(self, "lr", self.lr > 0, "must be positive")
        require(not (self.steps is not None and self.epochs is not None), "give --steps or --epochs, not both")
        check(self, "steps", self.steps is None or self.steps > 0, "must be positive")
        check(self, "epochs", self.epochs is None or self.epochs > 0, "must be positive")


@dataclass(frozen=True)
class RuntimeConfig:
    """Where and how a run executes. None of it changes what is learnt: a run may resume with other
    values."""

    SECTION: ClassVar[str] = "runtime"

    device: str | None = setting(None, "cpu or cuda (default: cuda when available, else cpu).")
    num_workers: int = setting(4, "Data-loading processes, at most the cores (0: load in the main process).")
    worker_start_method: str | None = setting(
        None, "How data-loading workers start (default: the platform's).", choices=("fork", "spawn", "forkserver")
    )
    threads: int | None = setting(None, "torch CPU threads (default: torch's).")
    log_every: int = setting(10, "Steps between metrics.jsonl lines.")
    checkpoint_every: int = setting(1000, "Steps between checkpoints (last.pt).")
    keep_checkpoints: bool = setting(False, "Also keep checkpoints/step_XXXXXXX.pt at each checkpoint.")
    progress: bool = setting(True, "Progress bar on stderr.")
    precision: str = setting(
        "auto",
        "bf16 autocast or fp32; auto takes bf16 on CUDA and on CPUs with AMX or AVX-512 BF16.",
        choices=PRECISIONS,
    )

    def validate(self) -> None:
        check(self, "num_workers", self.num_workers >= 0, "must be >= 0")
        check(
            self,
            "worker_start_method",
            self.worker_start_method in (None, "fork", "spawn", "forkserver"),
            "must be fork, spawn or forkserver",
        )
        check(
            self,
            "device",
            self.device in (None, "cpu", "cuda") or str(self.device).startswith("cuda:"),
            "must be cpu or cuda",
        )
        check(self, "threads", self.threads is None or self.threads > 0, "must be positive")
        check(self, "log_every", self.log_every > 0, "must be positive")
        check(self, "checkpoint_every", self.checkpoint_every > 0, "must be positive")


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``train`` needs: the datasets, the run folder, and the settings by section."""

    datasets: list[str] = setting(default_factory=list, cli=False)
    out: str = setting("", cli=False)
    resume: bool = setting(False, "Continue the run in --out from checkpoints/last.pt.", cli=False)
    data: DataConfig = setting(default_factory=DataConfig)
    model: ModelConfig = setting(default_factory=ModelConfig)
    loss: LossConfig = setting(default_factory=LossConfig)
    optim: OptimConfig = setting(default_factory=OptimConfig)
    runtime: RuntimeConfig = setting(default_factory=RuntimeConfig)

    def validate(self) -> None:
        require(bool(self.datasets), "train needs at least one dataset")
        require(bool(self.out), "train needs an output folder (--out)")
        validate_sections(self)

    def sections(self) -> dict[str, Any]:
        """The settings by section, as config files and ``config.json`` hold them."""
        values = to_dict(self)
        return {name: values[name] for name in section_fields(type(self))}

    def identity(self) -> dict[str, Any]:
        """The settings that define what a run learns: all but ``runtime``, the length of the run and
        the initialisation (a resumed run may change those)."""
        values = self.sections()
        values.pop("runtime")
        values["optim"] = {k: v for k, v in values["optim"].items() if k not in ("steps", "epochs")}
        values["model"] = {k: v for k, v in values["model"].items() if k != "pretrained"}
        return values


def _section_of() -> dict[str, str]:
    owner = {}
    for section, cls in section_fields(TrainConfig).items():
        for f in dataclasses.fields(cls):
            owner[f.name] = section
    return owner


def sectioned(values: Mapping[str, Any]) -> dict[str, Any]:
    """Flat settings (``batch_size=8``, as weakrect 0.1's runs stored them) moved into their sections;
    sections and the root fields pass through. Unknown keys raise ConfigError."""
    owner = _section_of()
    roots = {f.name for f in dataclasses.fields(TrainConfig)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key in roots:
            if isinstance(value, Mapping):
                out.setdefault(key, {}).update(value)
            else:
                out[key] = value
        elif key in owner:
            out.setdefault(owner[key], {})[key] = value
        else:
            raise ConfigError(f"unknown training setting {key!r}")
    return out


def build_config(values: Mapping[str, Any] | None = None, **overrides: Any) -> TrainConfig:
    """A validated TrainConfig from sections and/or flat settings (``steps=3``, ``batch_size=2``)."""
    return merge(TrainConfig, sectioned({**(values or {}), **overrides}))


# --- recipes (presets) ------------------------------------------------------------------------

PAIR_RECIPE = "sc-pairs"  # the default for rectified datasets
ARN_RECIPE = "sc-v2-arn"  # the default for raw datasets (preprocess --no-rectify)


def recipes() -> list[str]:
    """The names of the shipped training recipes (``presets/<name>.toml``)."""
    return preset_names(__package__)


def recipe_for(datasets: list[str]) -> str:
    """The reference recipe for ``datasets``: the ARN recipe when every one is raw (made with
    ``--no-rectify``), else the pair recipe. Datasets without a readable manifest get the pair recipe;
    training reports them properly."""
    raw = []
    for dataset in datasets:
        try:
            manifest = json.loads((Path(dataset) / "manifest.json").read_text())
        except (OSError, ValueError):
            return PAIR_RECIPE
        raw.append(manifest.get("config", {}).get("rectify", {}).get("rectify", True) is False)
    return ARN_RECIPE if raw and all(raw) else PAIR_RECIPE


def resolve_train_config(recipe: str | None, *layers: Mapping[str, Any] | None) -> TrainConfig:
    """The defaults, then the recipe (``auto``: :func:`recipe_for` the datasets), then ``layers``
    (the root fields, a config file, ``--set``, flags). The length of a run is one choice: a layer that
    sets ``optim.steps`` drops the ``optim.epochs`` of the layers before it, and the other way round."""
    root = next((layer for layer in layers if layer and "datasets" in layer), {})
    if recipe == "auto":
        recipe = recipe_for(list(root.get("datasets", [])))
    values: dict[str, Any] = {}
    for layer in [load_preset(__package__, recipe) if recipe else None, *layers]:
        if not layer:
            continue
        length = set((layer.get("optim") or {}).keys()) & {"steps", "epochs"}
        if length and "optim" in values:
            values["optim"] = {k: v for k, v in values["optim"].items() if k not in ("steps", "epochs")}
        values = deep_update(values, layer)
    return merge(TrainConfig, values)
