"""Device selection: CPU by default, CUDA when asked for and available, else a warning and CPU."""

from __future__ import annotations

import warnings

import torch


def resolve_device(name: str | torch.device | None = "cpu") -> torch.device:
    """'cpu', 'cuda', 'cuda:N' (or None = cpu) -> torch.device; unavailable CUDA warns and gives CPU."""
    if name is None:
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"unknown device {name!r}; use 'cpu', 'cuda' or 'cuda:N'") from exc
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise ValueError(f"unsupported device {name!r}; use 'cpu', 'cuda' or 'cuda:N'")
    if not torch.cuda.is_available():
        warnings.warn(f"device {name!r} requested but CUDA is not available; using the CPU", stacklevel=2)
        return torch.device("cpu")
    if device.index is not None and device.index >= torch.cuda.device_count():
        warnings.warn(f"device {name!r} requested but only {torch.cuda.device_count()} CUDA device(s) "
                      "exist; using cuda:0", stacklevel=2)
        return torch.device("cuda", 0)
    return device
