"""The model's achieved FLOP rate next to the machine's matrix-multiply rate.

`measure_flops(checkpoint, ...)` counts the FLOPs of one single-frame forward with
torch.utils.flop_counter, divides them by its measured median time and sets the result beside
`matmul_gflops` in float32 and bfloat16 (torch.mm on square matrices); `model_over_peak` divides by
the faster of the two. `motpose bench`'s `flops` entry.
"""

from __future__ import annotations

from pathlib import Path

import torch

from motpose_core.bench.timing import median_seconds
from motpose_core.geometry import centred_pinhole


def matmul_gflops(size: int, repeats: int, device: torch.device, dtype: torch.dtype = torch.float32) -> dict:
    """The machine's matrix-multiply rate in `dtype`: median time of torch.mm on (size, size) matrices."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    torch.mm(a, b)  # warm-up
    seconds = median_seconds(lambda: torch.mm(a, b), repeats, device)
    return {"size": size, "dtype": str(dtype).removeprefix("torch."), "repeats": repeats,
            "ms_median": round(seconds * 1e3, 3), "gflops_per_s": round(2.0 * size**3 / seconds / 1e9, 2)}


def measure_flops(checkpoint: str | Path, device: str = "cpu", precision: str = "auto", repeats: int = 20,
                  matmul_size: int = 1024, matmul_repeats: int = 20) -> dict:
    """GFLOP per frame and GFLOP/s of the checkpoint's single-frame forward at `precision` (B = T = 1,
    no auxiliary outputs, preprocessing excluded) against the fp32 and bf16 matmul rates."""
    from torch.utils.flop_counter import FlopCounterMode

    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.device import resolve_device
    from motpose_core.precision import autocast, autocast_dtype, precision_name

    dev = resolve_device(device)
    dtype = autocast_dtype(precision, dev)
    model, cfg, _ = load_checkpoint(checkpoint, dev)
    w, h = cfg.image_size
    images = torch.rand(1, 1, 3, h, w, generator=torch.Generator().manual_seed(0)).to(dev)  # (B, T, 3, H, W)
    K = torch.tensor(centred_pinhole(cfg.f_train, (w, h)), dtype=torch.float32,
                     device=dev)[None, None]  # (B, T, 3, 3)

    def forward() -> dict:
        with autocast(dev, dtype):
            return model(images, K, aux=False)

    counter = FlopCounterMode(display=False)
    with counter:  # with autograd on: the counter's module tracking needs the autograd graph
        forward()
    flops = counter.get_total_flops()
    with torch.inference_mode():
        forward()  # warm-up
        seconds = median_seconds(forward, repeats, dev)
    model_rate = flops / seconds / 1e9
    mm = matmul_gflops(matmul_size, matmul_repeats, dev)
    mm_bf16 = matmul_gflops(matmul_size, matmul_repeats, dev, torch.bfloat16)
    peak = max(mm["gflops_per_s"], mm_bf16["gflops_per_s"])
    return {"what": "one single-frame forward (B = T = 1, no auxiliary outputs, preprocessing excluded)",
            "counted": "FLOPs of matmul, convolution and attention ops (torch.utils.flop_counter)",
            "device": str(dev), "torch_threads": torch.get_num_threads(), "image_size": [w, h],
            "precision": precision, "precision_used": precision_name(dtype),
            "backbone": cfg.backbone, "repeats": repeats, "gflop_per_frame": round(flops / 1e9, 4),
            "forward_ms_median": round(seconds * 1e3, 3), "model_gflops_per_s": round(model_rate, 2),
            "matmul": mm, "matmul_bf16": mm_bf16, "peak_gflops_per_s": peak,
            "model_over_matmul": round(model_rate / mm["gflops_per_s"], 4),
            "model_over_peak": round(model_rate / peak, 4)}
