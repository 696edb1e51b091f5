"""Timing primitives of the benchmarks: the seconds of one call with the device synchronised before
and after it (CUDA runs asynchronously), their median over repeats, and the measured device's name."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable

import torch


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA); nothing on the CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device) -> float:
    """Wall-clock seconds of one call of `fn`, the device synchronised before and after."""
    synchronize(device)
    t0 = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - t0


def median_seconds(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """The median of `repeats` timed calls of `fn`."""
    return statistics.median(timed(fn, device) for _ in range(repeats))


def device_name(device: torch.device) -> str:
    """The GPU's name for CUDA, else the CPU's processor (or machine) name."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()
