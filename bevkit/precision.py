"""Mixed precision: one rule for every model bevkit trains or runs.

CUDA always runs under autocast (bfloat16 where the GPU has it, else float16). On the CPU,
bfloat16 is opt-in (`--bf16`) and refused where the CPU has no native bfloat16 arithmetic
(AVX512-BF16 or AMX): emulated, it is several times slower than float32 and changes the numbers.
"""
from __future__ import annotations

import torch


def cpu_bf16_native() -> bool:
    """Whether this CPU computes bfloat16 natively (as torch's own dispatch detects it)."""
    detectors = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in detectors)


def check_cpu_bf16(bf16: bool) -> None:
    """Refuse bfloat16 on a CPU without native support, in one line with the fix."""
    if bf16 and not cpu_bf16_native():
        raise ValueError("bf16: this CPU has no native bfloat16 (AVX512-BF16 or AMX), where it is several times "
                         "slower than float32; leave out --bf16")


def autocast(device: torch.device, bf16: bool = False) -> torch.autocast:
    """The autocast context of a forward pass on `device` (`bf16`: on the CPU too)."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16)
    check_cpu_bf16(bf16)
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)


__all__ = ["autocast", "check_cpu_bf16", "cpu_bf16_native"]
