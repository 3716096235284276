"""Numeric precision of training and inference: bf16 autocast where the hardware runs it natively.

``auto`` takes bf16 on CUDA and on CPUs with AMX or AVX-512 BF16 (``weakrect.hardware``), fp32
elsewhere: on a CPU without them bf16 is emulated and slower than fp32.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from .. import hardware
from ..errors import ConfigError
from .config import PRECISIONS


def resolve_precision(name: str, device: torch.device) -> str:
    """``fp32`` or ``bf16`` for ``name`` (auto, fp32, bf16) on ``device``."""
    if name not in PRECISIONS:
        raise ConfigError(f"--precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    if name != "auto":
        return name
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if hardware.cpu_has_native_bf16() else "fp32"


@contextlib.contextmanager
def autocast(device: torch.device, precision: str) -> Iterator[None]:
    """bf16 autocast on ``device`` for ``precision == "bf16"`` (weights and the optimiser stay fp32);
    nothing for fp32."""
    if precision == "bf16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            yield
    else:
        yield
