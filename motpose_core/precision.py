"""Numeric precision of the model's compute: `auto`, `fp32`, `bf16` or `fp16` (CUDA only).

The weights always stay fp32; a lower precision runs the matmuls and convolutions under
`torch.autocast`, while losses and geometry stay fp32 (`decode_pose`, the criterion), and so do the
small output heads and TOFM (`full_precision`): a bf16 output has an 8-bit mantissa, so a
normalised keypoint near 0.5 would be rounded to steps of 1/512 of the image (1.25 px at 640 px).
`auto` chooses bf16 where the hardware computes it natively and fp32 elsewhere:
- CPU: bf16 when the processor has bf16 matrix units (AMX-BF16 or AVX512-BF16, read from the
  kernel's CPU flags). Without them oneDNN emulates bf16, which is slower than fp32 (measured on a
  Skylake Xeon: 0.4x the fp32 matmul rate), so `auto` stays fp32 there;
- CUDA: bf16 where the GPU supports it, else fp16.
`bf16` on a CPU without bf16 units still runs, with a warning that it is emulated and slow.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])
PRECISIONS = ("auto", "fp32", "bf16", "fp16")  # fp16 autocast (training: with a grad scaler) is CUDA-only
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
CPUINFO = Path("/proc/cpuinfo")


def cpu_flags() -> frozenset[str]:
    """The processor's feature flags from /proc/cpuinfo (empty where the file does not exist)."""
    try:
        text = CPUINFO.read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


@functools.cache
def cpu_has_bf16() -> bool:
    """True when this CPU has native bf16 matrix units (AMX-BF16 or AVX512-BF16) and oneDNN uses them."""
    if not torch.backends.mkldnn.is_available():
        return False
    return any(flag in cpu_flags() for flag in CPU_BF16_FLAGS)


def check_precision(precision: str) -> str:
    """`precision` if it is one of PRECISIONS, else a ValueError naming the choices."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def autocast_dtype(precision: str, device: torch.device | str) -> torch.dtype | None:
    """The autocast dtype for `precision` on `device`; None = plain fp32 (no autocast)."""
    check_precision(precision)
    device = torch.device(device)
    if precision == "fp32":
        return None
    if device.type == "cuda":
        if precision == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if precision == "bf16" else torch.float16
    if precision == "fp16":
        raise ValueError("precision 'fp16' needs a CUDA device; use auto, fp32 or bf16 on the CPU")
    if precision == "auto":
        return torch.bfloat16 if cpu_has_bf16() else None
    if not cpu_has_bf16():
        warnings.warn("precision 'bf16' on a CPU without bf16 units (amx_bf16 / avx512_bf16): emulated, "
                      "slower than fp32", stacklevel=2)
    return torch.bfloat16


def checkpoint_precision(requested: str, recorded: str | None, device: torch.device | str) -> str:
    """The precision to run a checkpoint at: `requested` (a node parameter, a `--precision` flag)
    unless it is `auto`; then the one the checkpoint was exported for (`motpose export --precision`,
    its `extra["precision"]`), or `auto` when it records none or records fp16 for a device without
    CUDA (with a warning: an fp16 export runs on a CPU robot too)."""
    check_precision(requested)
    if requested != "auto" or recorded is None:
        return requested
    check_precision(recorded)
    if recorded == "fp16" and torch.device(device).type != "cuda":
        warnings.warn("the checkpoint was exported for fp16, which needs CUDA; running at auto on the CPU",
                      stacklevel=2)
        return "auto"
    return recorded


def precision_name(dtype: torch.dtype | None) -> str:
    """The resolved precision as reported in logs and benchmark JSON: fp32, bf16 or fp16."""
    return {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[dtype]


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """Autocast to `dtype` on `device`'s type; a no-op context for None (fp32)."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def full_precision(method: F) -> F:
    """Run a module method in fp32 under any autocast: tensor arguments are cast to float32."""
    @functools.wraps(method)
    def wrapper(self, *args: Any, **kwargs: Any) -> Any:
        cast = lambda v: v.float() if torch.is_tensor(v) and v.is_floating_point() else v  # noqa: E731
        device = next((v.device.type for v in (*args, *kwargs.values()) if torch.is_tensor(v)), "cpu")
        with torch.autocast(device, enabled=False):
            return method(self, *map(cast, args), **{k: cast(v) for k, v in kwargs.items()})
    return wrapper  # type: ignore[return-value]
