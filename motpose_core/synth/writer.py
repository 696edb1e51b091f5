"""Write one generated sequence in the SynPick / BOP on-disk format.

rgb/NNNNNN.jpg, depth/NNNNNN.png (16-bit, depth_mm = value * depth_scale), mask_visib/NNNNNN_KKKKKK.png
(0/255, one per scene_gt entry), scene_gt.json (cam_R_m2c row-major, cam_t_m2c in mm, obj_id),
scene_camera.json (cam_K, depth_scale, cam_R_w2c, cam_t_w2c), scene_gt_info.json (bbox_obj,
bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract) and log.txt ("NNNNNN: ...").
Frame keys are unpadded decimal strings, as in SynPick.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from motpose_core.synth.render import Camera, FrameRender, Silhouette, mask_bbox

PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]
PNG_BILEVEL = [cv2.IMWRITE_PNG_BILEVEL, 1]  # 1-bit masks: 4x faster to write; read back as 0/255


@dataclass
class GtEntry:
    """One scene_gt entry: an object (or the gripper) with its pose in the camera frame."""

    key: int  # the instance key used in the render's label image
    obj_id: int
    R: np.ndarray  # (3, 3) model -> camera
    t: np.ndarray  # (3,) metres
    silhouette: Silhouette


class SequenceWriter:
    """Accumulates the JSON of a sequence while writing its images; `close()` writes the JSON."""

    def __init__(self, path: Path, camera: Camera, depth_scale: float, jpeg_quality: int = 95) -> None:
        self.path = Path(path)
        self.camera = camera
        self.depth_scale = float(depth_scale)
        self.jpeg = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        for sub in ("rgb", "depth", "mask_visib"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        self.scene_gt: dict[str, list] = {}
        self.scene_camera: dict[str, dict] = {}
        self.scene_gt_info: dict[str, list] = {}
        self.log_lines: list[str] = []

    def log(self, im_id: int, text: str) -> None:
        self.log_lines.append(f"{im_id:06d}: {text}")

    def add_frame(self, im_id: int, frame: FrameRender, entries: list[GtEntry]) -> None:
        name = f"{im_id:06d}"
        bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(self.path / "rgb" / f"{name}.jpg"), bgr, self.jpeg)
        depth = np.rint(frame.depth * 1000.0 / self.depth_scale)
        depth = np.where(depth <= 65535, depth, 0).astype(np.uint16)  # out of range: invalid (0)
        cv2.imwrite(str(self.path / "depth" / f"{name}.png"), depth, PNG_FAST)
        H, W = frame.labels.shape
        gts, infos = [], []
        for k, e in enumerate(entries):
            sil = e.silhouette
            visible = (sil.window(frame.labels) == e.key) & sil.mask  # (h, w) in the silhouette's window
            full = np.zeros((H, W), dtype=np.uint8)
            sil.window(full)[visible] = 255
            cv2.imwrite(str(self.path / "mask_visib" / f"{name}_{k:06d}.png"), full, PNG_BILEVEL)
            gts.append({"cam_R_m2c": [float(v) for v in e.R.reshape(9)],
                        "cam_t_m2c": [float(v) * 1000.0 for v in e.t], "obj_id": int(e.obj_id)})
            px_all, px_visib = sil.px_count, int(np.count_nonzero(visible))
            infos.append({"bbox_obj": list(sil.bbox), "bbox_visib": list(mask_bbox(visible, sil.x0, sil.y0)),
                          "px_count_all": px_all,
                          "px_count_valid": int(np.count_nonzero(sil.mask & (sil.window(depth) > 0))),
                          "px_count_visib": px_visib,
                          "visib_fract": px_visib / px_all if px_all > 0 else 0.0})
        cam = self.camera
        self.scene_gt[str(im_id)] = gts
        self.scene_gt_info[str(im_id)] = infos
        self.scene_camera[str(im_id)] = {"cam_K": [float(v) for v in cam.K.reshape(9)],
                                         "depth_scale": self.depth_scale,
                                         "cam_R_w2c": [float(v) for v in cam.R_w2c.reshape(9)],
                                         "cam_t_w2c": [float(v) * 1000.0 for v in cam.t_w2c]}

    def close(self) -> None:
        for name, data in (("scene_gt", self.scene_gt), ("scene_camera", self.scene_camera),
                           ("scene_gt_info", self.scene_gt_info)):
            _write_json(self.path / f"{name}.json", data)
        (self.path / "log.txt").write_text("\n".join(self.log_lines) + "\n")


def _write_json(path: Path, data: dict) -> None:
    """One frame per line, as the BOP toolkit writes it (readable, diff-able)."""
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in data.items()]
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n")
