"""Feed-forward prediction networks (FFPNs) on the object embeddings, and the pose decoding.

Per object embedding (d): class logits (C+1, last = no object), 2-D box (cx, cy, w, h normalised,
sigmoid), 32 IBB keypoints (normalised image coordinates, unbounded so points may leave the image).
With query selection each object also has a reference box: the box head then corrects it in logit
space and the keypoints are offsets from its centre (`motpose_core.model.query_selection`).
With `keypoints_in_box` (a convergence aid, not the paper's) the keypoints are offsets from the
predicted box's centre in units of its width and height.
From the flattened 64 keypoint values: rotation (6-D, Zhou et al.) and translation parameters.

Pose parameters, the 9 values per object that TOFM2 fuses: [a1 (3), a2 (3), u, v, log z_raw]
with (u, v) the projected object centre normalised by (W, H) and z_raw the depth in metres the
model would predict with the training camera. Decoding (`decode_pose`): R = rot6d(a1, a2),
z = z_raw * f / f_train (f = (fx + fy) / 2 of the frame's K at the model input size), and
t = (z (u W - cx) / fx, z (v H - cy) / fy, z).
The last layers of the rotation and translation MLPs start at zero, so the initial pose is the
identity rotation at `depth_prior` metres, centred on the keypoints' centroid.
The heads are small and always compute in fp32, also under bf16 autocast (`full_precision`).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from motpose_core.model import geometry
from motpose_core.precision import full_precision

NUM_KEYPOINTS = 32
POSE_DIM = 9  # 6-D rotation + (u, v, log z_raw)
CLASS_PRIOR = 0.01


class MLP(nn.Module):
    """Linear layers with ReLU between them (DETR's MLP)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, num_layers: int) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(dims))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x

    def zero_last(self) -> None:
        nn.init.zeros_(self.layers[-1].weight)
        nn.init.zeros_(self.layers[-1].bias)


class DetectionHeads(nn.Module):
    """Embeddings (..., N, d) -> logits (..., N, C+1), boxes (..., N, 4), keypoints (..., N, 32, 2)."""

    def __init__(self, d_model: int, num_classes: int, keypoints_in_box: bool = False) -> None:
        super().__init__()
        self.keypoints_in_box = keypoints_in_box
        self.class_embed = nn.Linear(d_model, num_classes + 1)
        self.bbox_embed = MLP(d_model, d_model, 4, 3)
        self.keypoint_embed = MLP(d_model, d_model, NUM_KEYPOINTS * 2, 3)
        # Softmax prior: every object class starts at probability CLASS_PRIOR, no-object gets the rest.
        prior = min(CLASS_PRIOR, 0.5 / num_classes)
        nn.init.constant_(self.class_embed.bias, math.log(prior))
        with torch.no_grad():
            self.class_embed.bias[-1] = math.log(1.0 - prior * num_classes)

    @full_precision
    def boxes(self, emb: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """(..., N, d) -> (..., N, 4) normalised cxcywh boxes, refining the reference boxes if given."""
        delta = self.bbox_embed(emb)  # (..., N, 4)
        if reference is not None:
            delta = delta + geometry.inverse_sigmoid(reference)
        return delta.sigmoid()

    @full_precision
    def keypoints(self, emb: torch.Tensor, reference: torch.Tensor | None = None,
                  boxes: torch.Tensor | None = None, read: torch.Tensor | None = None) -> torch.Tensor:
        """(..., N, d) -> (..., N, 32, 2) normalised keypoints: offsets from the image centre or from
        the centres of reference boxes (..., N, 4); with `keypoints_in_box`, from the centre of the
        predicted box (`boxes`, computed when not given) in units of its width and height, plus the
        keypoint reader's offsets `read` (..., N, 32, 2) in the same units when given."""
        offsets = self.keypoint_embed(emb).unflatten(-1, (NUM_KEYPOINTS, 2))  # (..., N, 32, 2)
        if read is not None:
            if not self.keypoints_in_box:
                raise ValueError("the keypoint reader's offsets need keypoints_in_box")
            offsets = offsets + read.float()
        if self.keypoints_in_box:
            boxes = self.boxes(emb, reference) if boxes is None else boxes
            return boxes[..., None, :2] + boxes[..., None, 2:] * offsets
        centre = 0.5 if reference is None else reference[..., None, :2]  # (..., N, 1, 2)
        return centre + offsets

    @full_precision
    def forward(self, emb: torch.Tensor, reference: torch.Tensor | None = None,
                read: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Embeddings (..., N, d), with query selection their reference boxes (..., N, 4) cxcywh, with
        the keypoint reader its offsets (..., N, 32, 2)."""
        boxes = self.boxes(emb, reference)
        return {
            "pred_logits": self.class_embed(emb),
            "pred_boxes": boxes,
            "pred_keypoints": self.keypoints(emb, reference, boxes, read),
        }


class PoseHeads(nn.Module):
    """Keypoints (..., N, 32, 2) normalised -> pose parameters (..., N, 9) (see the module docstring).

    `rotation_from_embedding` (not the paper's; a variant of the authors' prototype): the rotation
    MLP reads the object embedding (..., N, d) next to the keypoints, so it sees the image features
    and not only the 64 keypoint values. The rotation MLP's output is added to the identity 6-D
    vectors scaled to `rotation_init_norm`.
    """

    def __init__(self, d_model: int, depth_prior: float, rotation_from_embedding: bool = False,
                 rotation_init_norm: float = 1.0) -> None:
        super().__init__()
        self.rotation_from_embedding = rotation_from_embedding
        rotation_in = NUM_KEYPOINTS * 2 + (d_model if rotation_from_embedding else 0)
        self.rotation_embed = MLP(rotation_in, d_model, 6, 3)
        self.translation_embed = MLP(NUM_KEYPOINTS * 2, d_model, 3, 3)
        self.rotation_embed.zero_last()
        self.translation_embed.zero_last()
        offset = torch.tensor(geometry.IDENTITY_6D) * rotation_init_norm  # (6,)
        self.register_buffer("rot6d_offset", offset, persistent=False)
        self.log_depth_prior = math.log(depth_prior)

    @full_precision
    def forward(self, keypoints: torch.Tensor, emb: torch.Tensor | None = None) -> torch.Tensor:
        """Keypoints (..., N, 32, 2) and the object embeddings (..., N, d), read only with
        `rotation_from_embedding` -> pose parameters (..., N, 9)."""
        flat = keypoints.flatten(-2)  # (..., N, 64)
        rotation_in = flat
        if self.rotation_from_embedding:
            if emb is None:
                raise ValueError("rotation_from_embedding: the pose heads need the object embeddings")
            rotation_in = torch.cat([flat, emb], dim=-1)  # (..., N, 64 + d)
        rot6d = self.rotation_embed(rotation_in) + self.rot6d_offset  # (..., N, 6)
        delta = self.translation_embed(flat)  # (..., N, 3)
        uv = keypoints.mean(dim=-2) + delta[..., :2]  # (..., N, 2)
        log_z = self.log_depth_prior + delta[..., 2:]  # (..., N, 1)
        return torch.cat([rot6d, uv, log_z], dim=-1)


def decode_pose(pose: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int],
                f_train: float) -> dict[str, torch.Tensor]:
    """Pose parameters (B, N, 9) with K (B, 3, 3) at image_size (W, H) -> rot6d, R, uvz, t (metres)."""
    w, h = image_size
    pose, K = pose.float(), K.float()  # full precision for the geometry, also under autocast
    rot6d = pose[..., :6]  # (B, N, 6)
    uv = pose[..., 6:8] * pose.new_tensor([w, h]) - 0.5  # (B, N, 2) pixels; normalised = (u + 0.5) / W
    scale = geometry.mean_focal(K)[:, None] / f_train  # (B, 1)
    z = pose[..., 8].exp() * scale  # (B, N)
    t = geometry.backproject(uv, z, K[:, None])  # (B, N, 3)
    return {
        "pred_rot6d": rot6d,
        "pred_R": geometry.rot6d_to_matrix(rot6d),
        "pred_uvz": torch.cat([uv, z[..., None]], dim=-1),
        "pred_t": t,
    }
