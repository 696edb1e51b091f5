"""The model configuration: one validated dataclass shared by training, checkpoints and the node.

`ModelConfig.from_dict` is the only way configs from YAML / JSON enter the model; it rejects unknown
keys and wrong values with a `ValueError` naming the field (and the file when `source` is given).
Defaults are the paper's (ResNet-50, d=256, 8 heads, 6+6 layers, FFN 2048, N=30, T=8, 640x480).

`f_train` is the focal length in pixels, (fx + fy) / 2 at the model's input size `image_size`, of
the camera the model is trained with; at inference depth is rescaled by f / f_train, where f is the
same quantity of the current frame's K after rescaling to `image_size`. The default is the
YCB-V / SynPick camera at 640x480.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

BACKBONES = ("resnet18", "resnet34", "resnet50")
BACKBONE_NORMS = ("frozen_bn", "group")
BACKBONE_STAGES = (3, 4)
ROI_MAPS = ("layer2", "dense", "both")  # what the RoI reader samples (roi_map)


@dataclass
class ModelConfig:
    """Everything needed to build a `MOTPose` (weights come from a checkpoint)."""

    backbone: str = "resnet50"
    pretrained: str | None = None  # torchvision ImageNet (frozen_bn) or `motpose pretrain` (group) trunk file
    backbone_norm: str = "frozen_bn"  # "group": trainable GroupNorm, for training from scratch
    freeze_stem: bool = True  # stem + layer1 fixed (DETR); False trains them (from scratch)
    backbone_stages: int = 4  # ResNet stages used: 4 = stride 32 (DETR); 3 = up to layer3, stride 16
    d_model: int = 256
    nheads: int = 8
    enc_layers: int = 6
    dec_layers: int = 6
    dim_feedforward: int = 2048
    dropout: float = 0.1
    num_queries: int = 30
    num_classes: int = 21
    image_size: tuple[int, int] = (640, 480)  # (W, H) of the model input
    window: int = 8  # T, frames per window including the current one
    temporal_fusion: bool = True
    tefm: bool = True
    tofm_keypoints: bool = True
    tofm_pose: bool = True
    f_train: float = 1067.13  # pixels at image_size (see the module docstring)
    depth_prior: float = 1.0  # metres: the depth the zero-initialised translation head starts at
    # convergence aid (not in the paper): a class head on every encoder cell, trained with the loss
    # weight `enc_cls` to the class of the ground-truth box around the cell (criterion.encoder_class_loss)
    encoder_class_head: bool = False
    # convergence aid (not in the paper): the decoder's queries are the encoder cells with the highest
    # object probability and their proposed boxes (model.query_selection); needs encoder_class_head
    query_selection: bool = False
    # convergence aid (not in the paper; LayerScale, CaiT): the initial weight of TEFM's LayerNorm.
    # Below 1 the fused embeddings start near the single-frame ones instead of at a full-size offset.
    tefm_norm_init: float = 1.0
    # convergence aid (not in the paper): the keypoints are offsets from the centre of the query's
    # predicted box in units of its size, so their extent follows the box from the start
    keypoints_in_box: bool = False
    # not in the paper (a variant of the authors' prototype): the rotation MLP reads the object
    # embedding as well as the keypoints
    rotation_from_embedding: bool = False
    # length of the identity 6-D vectors the zero-initialised rotation head starts from (1 in the
    # method notes). The rotation is the Gram-Schmidt direction of the 6-D output, so a shorter start
    # turns further for the same change of the head's output: a convergence aid below 1
    rotation_init_norm: float = 1.0
    # convergence aid (not in the paper): every query's embedding also reads a grid sampled from the
    # stride-8 map inside its box (model.roi), the layout inside the object that attention pools away
    roi_features: bool = False
    # what model.roi samples: "layer2" (the trunk's stride-8 map), "dense" (a deviation, for
    # roi_features): the geometry of a DenseFPN head (model.dense_head), normalised object coordinates
    # and foreground probability per stride-8 cell, run at inference too and trained by the dense
    # losses (criterion dense_cls / dense_coords), or "both" (layer2's channels and the geometry's)
    roi_map: str = "layer2"
    # the DenseFPN weights of roi_map "dense" at the start: a `motpose pretrain` trunk_dense_head.pt
    # (written beside the trunk that `pretrained` loads); null = a fresh head
    dense_map_pretrained: str | None = None
    # convergence aid (not in the paper; needs roi_features and keypoints_in_box): a second reader of
    # the map roi_map names (model.keypoint_reader) whose MLP turns the patch inside each query's box
    # into keypoint offsets added to the keypoint head's, so the keypoint losses read the object's
    # layout directly instead of through the embedding the class and box heads share
    keypoint_reader: bool = False
    # with keypoint_reader (training only): the reader is trained on the true boxes of the supervised
    # frame (teacher forcing, as two-stage detectors train their RoI heads on matched proposals), by
    # its own loss (criterion reader_kp), and not by the query path's keypoint loss; at inference it
    # reads at the predicted boxes as before
    keypoint_reader_teacher: bool = False
    # the true boxes the teacher-forced reader and the RoI head read at are displaced as a detector's:
    # centres moved by this times the box size, sides scaled by exp(this x N(0, 1)); 0 = the true boxes
    reader_box_noise: float = 0.1
    # not in the paper; with loss.rotation_half_turns, whose rotation is right only up to a half turn
    # about a model axis: a head (model.half_turn_head) of 4 logits per query on the fused embedding,
    # which of the regressed rotation's half turns (the identity first) is the object's; the
    # detections' rotation is the regressed one turned by the most likely (postprocess)
    half_turn_class: bool = False
    # convergence aid (not in the paper): the RoI pose head (model.roi_head), two
    # convolutional readers of the map roi_map names: one refines each query's box, the other reads
    # the rotation and its half turn at the refined box. Trained on the supervised frame's true boxes
    # displaced by reader_box_noise, by its own losses (criterion roi_*); at inference its box,
    # rotation and half turn are the queries'
    roi_head: bool = False
    # with roi_head (training only): each true box is read this many times, each displaced anew, so the
    # RoI head sees as many samples per step (as R-CNN samples many proposals per object)
    roi_head_copies: int = 1
    # with roi_head (training only): the RoI head reads a detached map, so its losses train the head
    # but not the trunk (as a probe reads a frozen trunk); the trunk learns from the other losses
    roi_head_detach: bool = False
    # with roi_head: a third reader of the RoI head reads where each object's centre projects, as an
    # offset in units of the refined box (model.roi_head.centre_translation), trained by
    # loss.weights.roi_trans; at inference the queries' translation is that pixel's ray at the pose
    # head's depth
    roi_translation: bool = False
    # with roi_translation: a fourth reader of the RoI head reads each object's depth (the log of its
    # ratio to depth_prior x f / f_train, from the patch and the box's size; model.roi_head.read_depth),
    # trained by loss.weights.roi_depth; at inference the centre's ray is taken at that depth instead of
    # the pose head's
    roi_depth: bool = False
    # with roi_head: a last reader of the RoI head reads each object's class (as a two-stage detector's
    # RoI head classifies its proposals), trained by loss.weights.roi_cls; at inference a query keeps
    # the detector's no-object probability and the reader's class distribution shares out the rest
    roi_class: bool = False
    # convergence aid (not in the paper): a dense head (model.dense_head) on the backbone map of this
    # stride, trained per pixel to the class and normalised object coordinates (criterion dense_cls /
    # dense_coords); 0 = none. 8 = layer2's map; the backbone's output stride (16 with
    # backbone_stages 3, else 32) = the projected map the transformer reads. Training only.
    dense_stride: int = 0
    source: str = field(default="<memory>", compare=False, repr=False)

    def __post_init__(self) -> None:
        self.image_size = _size_pair(self.image_size, self.source)
        self.validate()

    # Derived switches: a fusion module exists only when temporal fusion is on and it is enabled.
    @property
    def use_tefm(self) -> bool:
        return self.temporal_fusion and self.tefm

    @property
    def use_tofm_keypoints(self) -> bool:
        return self.temporal_fusion and self.tofm_keypoints

    @property
    def use_tofm_pose(self) -> bool:
        return self.temporal_fusion and self.tofm_pose

    @property
    def dense_target_stride(self) -> int:
        """Stride of the per-pixel targets the dense losses need: dense_stride's head, or the stride-8
        DenseFPN of roi_map "dense" / "both"; 0 = no dense head."""
        return 8 if self.geometry_head else self.dense_stride

    @property
    def geometry_head(self) -> bool:
        """The RoI reader samples the DenseFPN's geometry (roi_map "dense" or "both")."""
        return self.roi_map != "layer2"

    @property
    def backbone_stride(self) -> int:
        """Stride of the backbone's output map: 16 with 3 stages, 32 with 4."""
        return 16 if self.backbone_stages == 3 else 32

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        where = self.source
        if self.backbone not in BACKBONES:
            _fail(where, "backbone", f"must be one of {', '.join(BACKBONES)}, got {self.backbone!r}")
        if self.pretrained is not None and not isinstance(self.pretrained, str):
            _fail(where, "pretrained", f"must be a file path or null, got {self.pretrained!r}")
        if self.backbone_norm not in BACKBONE_NORMS:
            _fail(where, "backbone_norm",
                  f"must be one of {', '.join(BACKBONE_NORMS)}, got {self.backbone_norm!r}")
        if isinstance(self.backbone_stages, bool) or self.backbone_stages not in BACKBONE_STAGES:
            _fail(where, "backbone_stages", f"must be 3 or 4, got {self.backbone_stages!r}")
        for name in ("d_model", "nheads", "enc_layers", "dec_layers", "dim_feedforward",
                     "num_queries", "num_classes", "window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                _fail(where, name, f"must be a positive integer, got {value!r}")
        if self.d_model % self.nheads != 0:
            _fail(where, "nheads", f"d_model {self.d_model} must be divisible by nheads {self.nheads}")
        if self.d_model % 2 != 0:
            _fail(where, "d_model", f"must be even (sine encodings), got {self.d_model}")
        if not isinstance(self.dropout, int | float) or not 0.0 <= float(self.dropout) < 1.0:
            _fail(where, "dropout", f"must be in [0, 1), got {self.dropout!r}")
        for name in ("freeze_stem", "temporal_fusion", "tefm", "tofm_keypoints", "tofm_pose",
                     "encoder_class_head", "query_selection", "keypoints_in_box",
                     "rotation_from_embedding", "roi_features", "keypoint_reader", "keypoint_reader_teacher",
                     "half_turn_class", "roi_head", "roi_head_detach", "roi_translation",
                     "roi_depth", "roi_class"):
            if not isinstance(getattr(self, name), bool):
                _fail(where, name, f"must be true or false, got {getattr(self, name)!r}")
        if self.query_selection and not self.encoder_class_head:
            _fail(where, "query_selection", "needs encoder_class_head: true (its scores select the queries)")
        if self.query_selection and self.d_model % 8 != 0:
            _fail(where, "d_model", f"must be divisible by 8 with query_selection (box sine encoding), "
                  f"got {self.d_model}")
        if isinstance(self.dense_stride, bool) or self.dense_stride not in (0, 8, self.backbone_stride):
            _fail(where, "dense_stride", f"must be 0 (no dense head), 8 (layer2) or the backbone's stride "
                  f"{self.backbone_stride}, got {self.dense_stride!r}")
        if self.roi_map not in ROI_MAPS:
            _fail(where, "roi_map", f"must be one of {', '.join(ROI_MAPS)}, got {self.roi_map!r}")
        if self.geometry_head and not self.roi_features:
            _fail(where, "roi_map", f"{self.roi_map} needs roi_features: true (the RoI reader samples the "
                  "dense map)")
        if self.keypoint_reader and not (self.roi_features and self.keypoints_in_box):
            _fail(where, "keypoint_reader", "needs roi_features: true (it reads the RoI map) and "
                  "keypoints_in_box: true (its offsets are in units of the box)")
        if isinstance(self.roi_head_copies, bool) or not isinstance(self.roi_head_copies, int) \
                or self.roi_head_copies < 1:
            _fail(where, "roi_head_copies", f"must be a whole number >= 1, got {self.roi_head_copies!r}")
        if self.roi_head_detach and not self.roi_head:
            _fail(where, "roi_head_detach", "needs roi_head: true (the head that reads the detached map)")
        if self.roi_translation and not self.roi_head:
            _fail(where, "roi_translation", "needs roi_head: true (the head whose reader it is)")
        if self.roi_depth and not self.roi_translation:
            _fail(where, "roi_depth", "needs roi_translation: true (the depth is taken on its centre's ray)")
        if self.roi_class and not self.roi_head:
            _fail(where, "roi_class", "needs roi_head: true (the head whose reader it is)")
        if self.roi_head and self.half_turn_class:
            _fail(where, "half_turn_class", "must be false with roi_head (the RoI head reads the half turn)")
        if self.keypoint_reader_teacher and not self.keypoint_reader:
            _fail(where, "keypoint_reader_teacher", "needs keypoint_reader: true (the reader it trains)")
        if (isinstance(self.reader_box_noise, bool) or not isinstance(self.reader_box_noise, int | float)
                or not 0.0 <= float(self.reader_box_noise) <= 1.0):
            _fail(where, "reader_box_noise", f"must be a number in [0, 1], got {self.reader_box_noise!r}")
        if self.geometry_head and self.dense_stride:
            _fail(where, "dense_stride", f"must be 0 with roi_map {self.roi_map} (its head is the dense "
                  f"head), got {self.dense_stride}")
        if self.dense_map_pretrained is not None and (not self.geometry_head
                                                      or not isinstance(self.dense_map_pretrained, str)):
            _fail(where, "dense_map_pretrained", f"must be null, or a file path with roi_map dense / both, "
                  f"got {self.dense_map_pretrained!r}")
        if self.temporal_fusion and self.window < 2:
            _fail(where, "window", f"must be >= 2 with temporal_fusion, got {self.window}")
        for name in ("f_train", "depth_prior", "tefm_norm_init", "rotation_init_norm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not float(value) > 0:
                _fail(where, name, f"must be a positive number, got {value!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> ModelConfig:
        """Build from a mapping (a YAML `model:` section or a checkpoint's JSON config)."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: model config must be a mapping, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
        for key in data:
            if key not in known:
                raise ValueError(f"{source}: unknown model config field '{key}' "
                                 f"(known: {', '.join(sorted(known))})")
        values = dict(data)
        for name in ("f_train", "depth_prior", "dropout", "tefm_norm_init", "rotation_init_norm"):
            if isinstance(values.get(name), int) and not isinstance(values[name], bool):
                values[name] = float(values[name])
        return cls(**values, source=source)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping; `from_dict(to_dict())` gives an equal config."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "source"}
        out["image_size"] = list(self.image_size)
        return out


def _fail(where: str, name: str, problem: str) -> None:
    raise ValueError(f"{where}: model config field '{name}' {problem}")


def _size_pair(value: Any, where: str) -> tuple[int, int]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        _fail(where, "image_size", f"must be [W, H], got {value!r}")
    w, h = value
    for v in (w, h):
        if isinstance(v, bool) or not isinstance(v, int) or v < 32:
            _fail(where, "image_size", f"must be two integers >= 32 ([W, H]), got {value!r}")
    return int(w), int(h)
