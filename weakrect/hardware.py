"""What this CPU runs natively, read from ``/proc/cpuinfo`` (Linux) without importing torch.

bf16 and int8 products are emulated on CPUs without the instructions below, and slower there than
float32: the trainer's ``--precision auto`` and preprocess's ``--matcher auto`` take them only where
the CPU has them (measured on a 2-core AMD EPYC with AVX2 alone: bf16 autocast and MKL's bf16
product both slower than fp32, oneDNN's int8 product inexact).
"""

from __future__ import annotations

import functools
from pathlib import Path

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
INT8_CPU_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni")


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo cannot be read)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def cpu_has_native_bf16() -> bool:
    """AMX or AVX-512 BF16: bf16 products at a multiple of fp32's rate."""
    return any(flag in cpu_flags() for flag in BF16_CPU_FLAGS)


def cpu_has_native_int8() -> bool:
    """AMX or a VNNI extension: exact u8 x s8 dot products without saturation."""
    return any(flag in cpu_flags() for flag in INT8_CPU_FLAGS)
