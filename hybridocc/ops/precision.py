"""Does this device compute in bfloat16 natively? A warning where ``train.bf16`` / ``eval.bf16`` would be slow.

On CPU, torch's bf16 convolutions and matmuls are oneDNN kernels only where oneDNN has bf16 code for the CPU
(``torch.ops.mkldnn._is_mkldnn_bf16_supported()``: AVX-512 at least, native with AVX512-BF16 / AMX). Elsewhere
(AVX2-only CPUs) they fall back to scalar loops. Measured on a 2-core AVX2 AMD EPYC VM, 1 thread:
a 9216x64 @ 64x104 bf16 matmul 66 ms (float32: 0.1 ms), a 6x64x24x40 3x3 conv 52 ms, and the demo's whole
training step under ``train.bf16=true`` 6.2 s against 0.94 s in float32 (6.6x slower). bf16 is then no
speed-up but a large slow-down, so asking for it there gets a warning that names the setting. Nothing is
switched behind the user's back: the precision asked for is the one used.
"""

from __future__ import annotations

import functools
import os
import platform
import warnings
from pathlib import Path

import torch

__all__ = ["describe_machine", "machine_info", "native_reduced_precision", "warn_if_slow_bf16"]


@functools.lru_cache(maxsize=None)
def _cpu_native(dtype: torch.dtype) -> bool:
    probe = {torch.bfloat16: "_is_mkldnn_bf16_supported", torch.float16: "_is_mkldnn_fp16_supported"}.get(dtype)
    if probe is None:
        return True
    try:
        return bool(getattr(torch.ops.mkldnn, probe)())
    except (AttributeError, RuntimeError):
        return False


def native_reduced_precision(dtype: torch.dtype, device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` has native kernels for ``dtype`` (bf16 / fp16) convolutions and GEMMs.

    CPU: oneDNN's bf16 / fp16 support for this CPU (without it torch runs scalar fallbacks, module docstring).
    CUDA: ``torch.cuda.is_bf16_supported()`` for bf16 (Ampere and newer), fp16 always. Other devices and
    other dtypes: True (nothing known against them)."""
    device = torch.device(device)
    if device.type == "cpu":
        return _cpu_native(dtype)
    if device.type == "cuda" and dtype == torch.bfloat16:
        try:
            return bool(torch.cuda.is_bf16_supported())
        except (AssertionError, RuntimeError):  # no CUDA runtime: nothing to say
            return True
    return True


_WARNED: set[tuple[str, str]] = set()


def warn_if_slow_bf16(setting: str, device: torch.device | str, enabled: bool = True,
                      instead: str | None = None) -> str | None:
    """If ``enabled`` (the config's ``setting``, e.g. ``"train.bf16"``, is on) and ``device`` has no native
    bf16, warn once per process and setting (``warnings.warn``, RuntimeWarning) and return the message;
    else return None. The message names ``setting=true`` and the way back, ``instead`` (default
    ``setting=false``); a command-line flag passes both spelled out, e.g. ``"--precision bf16"``,
    ``instead="--precision fp32"``."""
    device = torch.device(device)
    if not enabled or native_reduced_precision(torch.bfloat16, device):
        return None
    if device.type == "cpu":
        why = ("this CPU has no native bfloat16 kernels (oneDNN needs AVX-512, native with AVX512-BF16 / AMX): "
               "bf16 convolutions and matmuls run in scalar fallbacks, many times slower than float32 "
               "(the demo's training step measured 6.6x slower on an AVX2 CPU)")
    else:
        why = f"{device.type} device without native bfloat16 (torch.cuda.is_bf16_supported() is False)"
    on, off = (setting, instead) if instead is not None else (f"{setting}=true", f"{setting}=false")
    message = f"{on}: {why}; use {off} for float32"
    key = (setting, device.type)
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    return message


# CPU flags that decide the speed of float32 / bf16 kernels here (as /proc/cpuinfo spells them)
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")


def machine_info(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> dict:
    """What a timing was taken on: ``{"cpu", "logical_cpus", "isa", "bf16_native", "torch", "cuda"}``.

    ``isa``: the :data:`ISA_FLAGS` the CPU reports (Linux ``/proc/cpuinfo``; empty where it cannot be read);
    ``bf16_native``: :func:`native_reduced_precision` for bf16 on CPU; ``cuda``: the first GPU's name or None.
    Benchmarks write it beside their numbers: the same code's ratios move with the CPU (docs/performance.md)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and value.strip():
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    cuda = None
    if torch.cuda.is_available():
        cuda = torch.cuda.get_device_name(0)
    return {"cpu": model, "logical_cpus": os.cpu_count(), "isa": [f for f in ISA_FLAGS if f in flags],
            "bf16_native": native_reduced_precision(torch.bfloat16, "cpu"), "torch": torch.__version__, "cuda": cuda}


def describe_machine(info: dict) -> str:
    """One line of :func:`machine_info` for a benchmark's header."""
    isa = ", ".join(info["isa"]) or "ISA unknown"
    if info["isa"] and "avx512f" not in info["isa"]:
        isa += " (no AVX-512)"
    gpu = f", GPU {info['cuda']}" if info.get("cuda") else ""
    return (f"{info['cpu']}, {info['logical_cpus']} logical CPUs, {isa}, native bf16: "
            f"{'yes' if info['bf16_native'] else 'no'}, torch {info['torch']}{gpu}")
