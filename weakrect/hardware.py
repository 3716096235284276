"""What this CPU runs natively, read from ``/proc/cpuinfo`` (Linux) without importing torch.

bf16 and int8 products are emulated on CPUs without the instructions below, and slower there than
float32: the trainer's ``--precision auto`` and preprocess's ``--matcher auto`` take them only where
the CPU has them (measured on a 2-core AMD EPYC with AVX2 alone: bf16 autocast and MKL's bf16
product both slower than fp32, oneDNN's int8 product inexact). MKL's bf16 product also needs an
Intel CPU: MKL picks its kernels by vendor, and on an AMD EPYC with AVX-512 BF16 it ran slower than
float32 (48.5 against 34.9 ms for one 4096 x 4096 ratio test) while oneDNN, which dispatches by
instruction set, ran the int8 product in 10.1 ms and bf16 autocast natively.
"""

from __future__ import annotations

import functools
from pathlib import Path

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
INT8_CPU_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni")


def usable_cores() -> int:
    """The cores this process may use, as joblib counts them for ``--jobs -1`` (affinity and cgroup
    quotas included: a container or a Slurm job of 4 CPUs on a 64-core host has 4)."""
    import joblib  # not at import time: preprocess workers import this module

    return max(1, int(joblib.cpu_count()))


def parse_cpuinfo(text: str) -> dict[str, str]:
    """The first processor's fields of a /proc/cpuinfo text ("vendor_id", "flags", ...)."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the end of the first processor's block
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    """This machine's first processor's fields (empty where /proc/cpuinfo cannot be read)."""
    try:
        return parse_cpuinfo(Path("/proc/cpuinfo").read_text())
    except OSError:
        return {}


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo cannot be read)."""
    return frozenset(_cpuinfo().get("flags", "").split())


def cpu_vendor() -> str:
    """``vendor_id`` of /proc/cpuinfo ("GenuineIntel", "AuthenticAMD"; "" where unknown)."""
    return _cpuinfo().get("vendor_id", "")


def cpu_has_native_bf16() -> bool:
    """AMX or AVX-512 BF16: bf16 products at a multiple of fp32's rate in libraries that dispatch by
    instruction set (oneDNN, torch's bf16 autocast); MKL's GEMM also needs ``mkl_has_native_bf16``."""
    return any(flag in cpu_flags() for flag in BF16_CPU_FLAGS)


def mkl_has_native_bf16() -> bool:
    """Whether MKL's bf16 GEMM runs natively: the instructions on an Intel CPU (MKL takes its
    generic kernels on other vendors' CPUs, slower there than its float32 product)."""
    return cpu_has_native_bf16() and cpu_vendor() == "GenuineIntel"


def cpu_has_native_int8() -> bool:
    """AMX or a VNNI extension: exact u8 x s8 dot products without saturation."""
    return any(flag in cpu_flags() for flag in INT8_CPU_FLAGS)
