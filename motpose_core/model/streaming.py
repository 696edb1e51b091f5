"""Streaming inference: one new frame at a time, fused with cached earlier frames.

Each step runs the single-frame path on the new frame only, fuses it with the cached single-frame
states (embeddings, keypoints, pose parameters) of the previous T-1 frames, and then caches the
new frame's own single-frame state. The result equals `MOTPose.forward` on the window of the same
frames (eval mode). At the start of a sequence fewer frames are available; the first frame gets
the single-frame output (`frames_in_window` tells how many frames the last output used).

The window T is the model's trained window unless a shorter one is asked for (`window`); it is 1
(single-frame inference) when the model has no temporal fusion.

`precision` (auto | fp32 | bf16, `motpose_core.precision`) sets the compute precision of the
network; its outputs are always returned as fp32, and the pose geometry is computed in fp32.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterable

import numpy as np
import torch

from motpose_core.catalog import ObjectCatalog
from motpose_core.device import resolve_device
from motpose_core.model.motpose import FrameState, MOTPose
from motpose_core.model.pnp import apply_pnp
from motpose_core.model.postprocess import DUPLICATE_IOU, Detection, postprocess
from motpose_core.model.preprocess import prepare_image
from motpose_core.precision import autocast, autocast_dtype, precision_name

POSE_SOURCES = ("regressed", "pnp")


def _window(trained: int, temporal_fusion: bool, window: int | None) -> int:
    """Frames fused per output: `window` (None = the trained window), 1 without temporal fusion."""
    if window is None:
        window = trained
    elif isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive integer (None: the trained window), got {window!r}")
    elif window > trained:
        raise ValueError(f"window {window} exceeds the model's trained window {trained}")
    return window if temporal_fusion else 1


class StreamingPredictor:
    """Frame-by-frame MOTPose inference with a cache of the last T-1 single-frame states.

    `window` (T, None = `model.cfg.window`) may be shorter than the trained window, never longer;
    `score_threshold`, `duplicate_iou` (same-class boxes overlapping more are one detection, None:
    every query; `postprocess`) and `set_known_objects` may change between steps. `precision` is one of
    `motpose_core.precision.PRECISIONS`; `self.precision` is what it resolved to on this device.
    """

    def __init__(self, model: MOTPose, catalog: ObjectCatalog, device: str | torch.device = "cpu",
                 score_threshold: float = 0.5, pose_source: str = "regressed",
                 known_objects: Iterable[int | str] | None = None, window: int | None = None,
                 precision: str = "auto", duplicate_iou: float | None = DUPLICATE_IOU) -> None:
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"pose_source must be one of {', '.join(POSE_SOURCES)}, got {pose_source!r}")
        if catalog.num_classes != model.cfg.num_classes:
            raise ValueError(f"catalogue {catalog.source} has {catalog.num_classes} objects, "
                             f"the model {model.cfg.num_classes} classes")
        self.window = _window(model.cfg.window, model.cfg.temporal_fusion, window)
        self.device = resolve_device(device)
        self.dtype = autocast_dtype(precision, self.device)
        self.precision = precision_name(self.dtype)
        self.model = model.to(self.device).eval()
        self.catalog = catalog
        self.score_threshold = float(score_threshold)
        self.duplicate_iou = duplicate_iou
        self.pose_source = pose_source
        self.known: Counter | None = None
        self.set_known_objects(known_objects)
        self._cache: deque[FrameState] = deque(maxlen=self.window - 1)
        self._frames_in_window = 0

    @property
    def frames_in_window(self) -> int:
        """Frames (cached past + current) the latest output fused; 0 before the first step."""
        return self._frames_in_window

    def reset(self) -> None:
        """Forget the cached frames (call at a new sequence or a camera jump)."""
        self._cache.clear()
        self._frames_in_window = 0

    def set_known_objects(self, ids: Iterable[int | str] | None) -> None:
        """Restrict detections to these objects (ids or names, repeated per instance), or None."""
        if ids is None:
            self.known = None
            return
        self.known = Counter(self.catalog.resolve(i) for i in ids)

    @torch.inference_mode()
    def step_raw(self, image_rgb: np.ndarray, K: np.ndarray) -> dict[str, torch.Tensor]:
        """Raw fused outputs (batch of 1, no aux_outputs) for a new (H, W, 3) uint8 frame with its K."""
        image, K_model = prepare_image(image_rgb, K, self.model.cfg.image_size)
        image = image[None].to(self.device)  # (1, 3, H, W)
        K_t = torch.as_tensor(K_model, dtype=torch.float32, device=self.device)[None]  # (1, 3, 3)
        with autocast(self.device, self.dtype):
            # (L, 1, N, d), (1, N, 4), (L, 1, N, 32, 2), (1, C, h8, w8)
            hs, reference, read, roi_map = self.model.encode_frames(image)
            past = None
            if self._cache:
                past = {k: torch.stack([s[k] for s in self._cache], dim=1) for k in self._cache[0]}
            read = None if read is None else read[-1]
            out = self.model.predict(hs[-1], past, K_t, reference, read, with_state=bool(self._cache.maxlen),
                                     roi_map=roi_map)
        self._frames_in_window = len(self._cache) + 1
        if self._cache.maxlen:
            self._cache.append(out.pop("frame_state"))
        return {k: v.float() for k, v in out.items()}

    def step(self, image_rgb: np.ndarray, K: np.ndarray) -> list[Detection]:
        """Detections for a new frame (pixels of the given image, metres)."""
        out = self.step_raw(image_rgb, K)
        h, w = np.asarray(image_rgb).shape[:2]
        detections = postprocess(out, (w, h), self.score_threshold, self.known, self.duplicate_iou)[0]
        if self.pose_source == "pnp":
            detections = apply_pnp(detections, np.asarray(K, dtype=np.float64), self.catalog)
        return detections
