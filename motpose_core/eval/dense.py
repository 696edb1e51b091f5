"""What a dense (per-cell) prediction knows about the objects of a frame: the diagnostics of
`motpose pretrain`.

Per frame, against its dense targets (`data.dense_targets`, the same grid):
- foreground accuracy: the share of object cells whose arg-max class is the object's;
- coordinate L1 (mean over the 3 axes) on the cells with valid coordinates, and the same of
  predicting zero everywhere (the level a net that learned nothing reaches);
- per object: the rotation that best aligns the predicted object points with the true ones at its
  cells (Kabsch, both in metres: coordinates times the half-extent), as the rotation the features
  hold. The error of R_gt composed with it is reported as geodesic and modulo a box's half turns
  (`eval.rotation`); predicted points that do not span a plane hold no rotation and count as
  infinitely wrong. An object counts when it is at least `min_visib` visible, has at least
  `MIN_CELLS` valid cells, is alone of its class in the frame and is not symmetric in the catalogue.
- per object, the same without depth, as an RGB camera would have it: the pose from PnP between the
  predicted object points and the pixels of those cells (OpenCV's EPnP in RANSAC, `PNP_REPROJECTION_PX`,
  then Levenberg-Marquardt on the inliers), its rotation error modulo half turns; a failed PnP counts
  as infinitely wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from motpose_core.catalog import ObjectCatalog
from motpose_core.data.dense_targets import cell_pixels
from motpose_core.data.types import Frame
from motpose_core.eval.rotation import rotation_error_deg, rotation_error_modulo_half_turns_deg
from motpose_core.model.pnp import refined_pose

MIN_CELLS = 6
PNP_REPROJECTION_PX = 8.0  # RANSAC inlier threshold of the depth-free fit, in on-disk pixels


@dataclass
class DenseScores:
    """Running sums of the diagnostics over frames; `summary()` gives the means and medians."""

    fg_cells: int = 0
    fg_correct: int = 0
    coord_cells: int = 0
    coord_error: float = 0.0
    zero_error: float = 0.0
    rotation_deg: list[float] = field(default_factory=list)
    rotation_half_turns_deg: list[float] = field(default_factory=list)
    pnp_half_turns_deg: list[float] = field(default_factory=list)

    def add(self, frame: Frame, labels: np.ndarray, coords: np.ndarray, targets: dict[str, np.ndarray],
            catalog: ObjectCatalog, min_visib: float) -> None:
        """One frame: predicted labels (h, w) int, coords (h, w, 3) and its dense targets (numpy)."""
        true, valid = targets["dense_labels"].astype(np.int64), targets["dense_coord_mask"]  # (h, w)
        goal = targets["dense_coords"].astype(np.float64)  # (h, w, 3)
        fg = true != catalog.num_classes
        self.fg_cells += int(fg.sum())
        self.fg_correct += int((labels[fg] == true[fg]).sum())
        self.coord_cells += int(valid.sum())
        self.coord_error += float(np.abs(coords[valid] - goal[valid]).mean(axis=1).sum())
        self.zero_error += float(np.abs(goal[valid]).mean(axis=1).sum())
        ids = [o.obj_id for o in frame.objects]
        symmetric = set(catalog.symmetric_ids())
        us, vs = cell_pixels(frame, (true.shape[1], true.shape[0]))  # (w,), (h,)
        pixels = np.stack(np.meshgrid(us, vs), axis=-1).astype(np.float64)  # (h, w, 2) as (u, v)
        for obj in frame.objects:
            if obj.visib_fract < min_visib or ids.count(obj.obj_id) > 1 or obj.obj_id in symmetric:
                continue
            cells = valid & (true == obj.obj_id - 1)  # (h, w)
            if cells.sum() < MIN_CELLS:
                continue
            half = catalog[obj.obj_id].size_m / 2.0  # (3,)
            points = coords[cells] * half  # (n, 3) predicted object points in metres
            R_pnp = pnp_rotation(points, pixels[cells], frame.K)
            self.pnp_half_turns_deg.append(np.inf if R_pnp is None else float(
                rotation_error_modulo_half_turns_deg(R_pnp[None], obj.R[None])[0]))
            rotation = fitted_rotation(points, goal[cells] * half)
            if rotation is None:
                self.rotation_deg.append(np.inf)
                self.rotation_half_turns_deg.append(np.inf)
                continue
            R, R_gt = (obj.R @ rotation)[None], obj.R[None]
            self.rotation_deg.append(float(rotation_error_deg(R, R_gt)[0]))
            self.rotation_half_turns_deg.append(float(rotation_error_modulo_half_turns_deg(R, R_gt)[0]))

    def summary(self) -> dict[str, float | int]:
        def median(values: list[float]) -> float:
            return float(np.median(values)) if values else float("nan")

        def under_30(values: list[float]) -> float:
            return float((np.asarray(values) < 30.0).mean()) if values else 0.0

        return {"fg_accuracy": self.fg_correct / max(self.fg_cells, 1),
                "coord_l1": self.coord_error / max(self.coord_cells, 1),
                "coord_l1_predict_zero": self.zero_error / max(self.coord_cells, 1),
                "objects": len(self.rotation_deg),
                "rotation_median_deg": median(self.rotation_deg),
                "rotation_half_turns_median_deg": median(self.rotation_half_turns_deg),
                "rotation_half_turns_under_30deg": under_30(self.rotation_half_turns_deg),
                "pnp_half_turns_median_deg": median(self.pnp_half_turns_deg),
                "pnp_half_turns_under_30deg": under_30(self.pnp_half_turns_deg)}


def fitted_rotation(predicted: np.ndarray, true: np.ndarray) -> np.ndarray | None:
    """(n, 3) predicted and true object points -> the (3, 3) rotation Q minimising
    |(true - mean) - Q (predicted - mean)| (Kabsch; the identity when the prediction is exact), or
    None when the predicted points do not span a plane (a constant prediction holds no rotation)."""
    a = true - true.mean(axis=0)
    b = predicted - predicted.mean(axis=0)
    singular = np.linalg.svd(b, compute_uv=False)  # (3,)
    if singular[1] <= 1e-9 * max(singular[0], 1e-12) or singular[0] == 0.0:
        return None
    rotation, _ = Rotation.align_vectors(a, b)
    return rotation.as_matrix()


def pnp_rotation(points: np.ndarray, pixels: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """(n, 3) predicted object points (metres) seen at (n, 2) pixels through K -> the (3, 3) rotation of
    the pose PnP fits (object to camera), or None when PnP finds none in front of the camera."""
    object_pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)
    image_pts = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, dtype=np.float64)
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(object_pts, image_pts, K, None, flags=cv2.SOLVEPNP_EPNP,
                                                     reprojectionError=PNP_REPROJECTION_PX,
                                                     iterationsCount=100)
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < 4:
        return None
    kept = inliers[:, 0]
    pose = refined_pose(object_pts[kept], image_pts[kept], K, rvec, tvec)
    return None if pose is None else pose[0]
