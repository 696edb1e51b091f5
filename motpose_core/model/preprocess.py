"""Image preprocessing shared by training, evaluation, the streaming predictor and the node.

`prepare_image` resizes an RGB uint8 image to the model input size and rescales K with
`geometry.scale_intrinsics`; it yields a float tensor in [0, 1] (the format of the training
windows). `normalize_images` applies the ImageNet normalisation; the model calls it on its input,
so every caller feeds [0, 1] images.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from motpose_core.geometry import scale_intrinsics

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def prepare_image(image_rgb: np.ndarray, K: np.ndarray,
                  size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    """(H0, W0, 3) uint8 RGB + K (3, 3) for it -> ((3, H, W) float32 in [0, 1], K (3, 3) for size (W, H))."""
    image = np.asarray(image_rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got shape {image.shape} "
                         f"dtype {image.dtype}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"expected a 3x3 camera matrix with positive focal lengths, got {K.tolist()}")
    w, h = size
    h0, w0 = image.shape[:2]
    if (w0, h0) != (w, h):
        interp = cv2.INTER_AREA if w < w0 else cv2.INTER_LINEAR
        image = cv2.resize(image, (w, h), interpolation=interp)
        K = scale_intrinsics(K, w / w0, h / h0)
    tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
    return tensor, K


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB in [0, 1] -> ImageNet-normalised."""
    mean = images.new_tensor(IMAGENET_MEAN)[:, None, None]
    std = images.new_tensor(IMAGENET_STD)[:, None, None]
    return (images - mean) / std
