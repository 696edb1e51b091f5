"""The MOTPose network: YOLOPose single-frame path + temporal fusion (TEFM, TOFM1, TOFM2).

Single-frame path, per frame: image -> ResNet -> 1x1 projection + sine position -> DETR
encoder / decoder with N object queries -> embeddings (N, d) (with `roi_features` plus the RoI
features of each query's box, `motpose_core.model.roi`) -> class, box, keypoints ->
pose parameters (rotation, translation) from the keypoints.

Fused path for the current (last) frame of a window, with the P = T-1 earlier frames contributing
their own single-frame (unfused, hence cacheable) embeddings, keypoints and pose parameters:
    emb_fused       = TEFM(emb_t, past embeddings)
    logits, boxes, keypoints_t = heads(emb_fused)
    keypoints_fused = TOFM1(keypoints_t, past keypoints)
    pose_t          = pose heads(keypoints_fused)
    pose_fused      = TOFM2(pose_t, past pose parameters)  -> R, t with the current frame's K
A disabled module is the identity; with no past frame the result is the single-frame output.

`forward(images (B, T, 3, H, W) in [0, 1], K (B, T, 3, 3))` returns, for the last frame:
    pred_logits (B, N, C+1), pred_boxes (B, N, 4) cxcywh normalised, pred_keypoints (B, N, 32, 2)
    normalised (fused), pred_rot6d (B, N, 6), pred_R (B, N, 3, 3), pred_t (B, N, 3) metres,
    pred_uvz (B, N, 3) projected centre in pixels + depth in metres, embeddings (B, N, d) (after
    TEFM), aux_outputs (list over the earlier decoder layers of dicts with the same pred_* keys
    and embeddings, fused with the same past frames), frame_embeddings (B, T, N, d) single-frame
    last-layer embeddings of every frame (for the temporal-consistency loss; with query selection
    also frame_references (B, T, N, 4), their reference boxes), and with the config's
    `encoder_class_head` enc_logits (B, T, h, w, C+1): a class per encoder cell of every frame (a
    training aid, and with query selection the score that selects the queries); with
    `query_selection` also enc_boxes (B, T, h, w, 4), the box each encoder cell proposes (cxcywh).
    With the config's `dense_stride`, in training mode only: dense_logits (B, T, h, w, C+1) and
    dense_coords (B, T, h, w, 3), the dense head's class and normalised object coordinates per cell
    of the backbone map of that stride (a training aid; inference never runs the head). With
    `roi_map: dense` the dense head is a `DenseFPN` on layer2 + the last stage that runs at inference
    too: the RoI reader samples its geometry (coordinates + foreground, detached, so only the dense
    losses train it; with `both`, beside layer2's channels), and in training mode its dense_logits /
    dense_coords are output as above. With `keypoint_reader` a second reader of the same RoI map
    turns the patch inside each query's predicted box into keypoint offsets (box units) that are
    added to the keypoint head's (`motpose_core.model.keypoint_reader`); they are per frame, like
    the reference boxes, so the fused keypoints of a frame use its own reader's offsets. With
    `keypoint_reader_teacher`, in training mode, `forward(..., boxes=)` takes the true boxes of the
    supervised frame and outputs teacher_keypoints (K, 32, 2), the reader's keypoints at those boxes
    (displaced by `reader_box_noise`) in the targets' order, for the criterion's reader loss; the
    query path then uses the reader's offsets without gradient, so only that loss trains the reader.
With `half_turn_class` (for a rotation trained up to a half turn, `loss.rotation_half_turns`)
pred_half_turn (B, N, 4) holds the logits of which half turn of pred_R about the model axes
(`HALF_TURNS`, the identity first) is the object's, read from the fused embeddings; pred_R stays
the regressed rotation and `postprocess.turned_rotations` turns it. With `roi_head` the RoI head's
read inside each query's box gives pred_boxes, pred_rot6d, pred_R and pred_half_turn out of training
mode, and with `roi_translation` also pred_t (`roi_head.centre_translation`: its centre read at the
pose head's depth, or with `roi_depth` at its own depth read), and with `roi_class` pred_logits
(`roi_head.class_logits`: the detector's no-object probability, the reader's classes); in training mode, with
`forward(..., boxes=)`, teacher_roi holds its read at the true boxes for the criterion's roi losses.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.geometry import HALF_TURNS
from motpose_core.model.backbone import Backbone
from motpose_core.model.config import ModelConfig
from motpose_core.model.dense_head import GEOMETRY_CHANNELS, DenseFPN, DenseHead, geometry_map
from motpose_core.model.heads import MLP, POSE_DIM, DetectionHeads, PoseHeads, decode_pose
from motpose_core.model.keypoint_reader import KeypointReader
from motpose_core.model.position_encoding import PositionEmbeddingSine, relative_frame_encoding
from motpose_core.model.preprocess import normalize_images
from motpose_core.model.query_selection import QuerySelection
from motpose_core.model.roi import RoIFeatures, displaced_boxes
from motpose_core.model.roi_head import RoIHead, centre_translation, class_logits, read_depth, unpack
from motpose_core.model.temporal import TEFM, TOFM
from motpose_core.model.transformer import Transformer
from motpose_core.torchfile import read_torch_file

# A frame's cached single-frame state: "embeddings" (B, N, d), "keypoints" (B, N, 32, 2),
# "pose" (B, N, 9); stacked over past frames in time order they get a P axis after B.
FrameState = dict[str, torch.Tensor]


class MOTPose(nn.Module):
    def __init__(self, cfg: ModelConfig, load_pretrained: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.backbone = Backbone(cfg.backbone, d, cfg.pretrained if load_pretrained else None,
                                 cfg.backbone_norm, cfg.freeze_stem, cfg.backbone_stages)
        self.position = PositionEmbeddingSine(d)
        self.transformer = Transformer(d, cfg.nheads, cfg.enc_layers, cfg.dec_layers,
                                       cfg.dim_feedforward, cfg.dropout)
        self.encoder_class_head = nn.Linear(d, cfg.num_classes + 1) if cfg.encoder_class_head else None
        if cfg.query_selection:
            self.query_selection = QuerySelection(d, cfg.num_queries)
        else:
            self.query_embed = nn.Embedding(cfg.num_queries, d)
        self.heads = DetectionHeads(d, cfg.num_classes, cfg.keypoints_in_box)
        self.pose_heads = PoseHeads(d, cfg.depth_prior, cfg.rotation_from_embedding, cfg.rotation_init_norm)
        geometry = cfg.geometry_head
        roi_channels = {"layer2": self.backbone.body.stride8_channels, "dense": GEOMETRY_CHANNELS,
                        "both": self.backbone.body.stride8_channels + GEOMETRY_CHANNELS}[cfg.roi_map]
        self.roi = RoIFeatures(roi_channels, d) if cfg.roi_features else None
        self.tefm = TEFM(d, cfg.nheads, cfg.dropout, cfg.tefm_norm_init) if cfg.use_tefm else None
        self.tofm_keypoints = TOFM(64, d, cfg.nheads, cfg.dropout) if cfg.use_tofm_keypoints else None
        self.tofm_pose = TOFM(POSE_DIM, d, cfg.nheads, cfg.dropout) if cfg.use_tofm_pose else None
        # RFE of the offsets T-1, ..., 1 (oldest past frame first); P past frames use the last P rows.
        offsets = torch.arange(cfg.window - 1, 0, -1)
        self.register_buffer("past_rfe", relative_frame_encoding(offsets, d), persistent=False)  # (T-1, d)
        # Built last, so that every other module starts as in the same model without it (same seed).
        self.dense_head = None
        if geometry:
            body = self.backbone.body
            self.dense_head = DenseFPN(body.stride8_channels, body.num_channels, cfg.num_classes)
            if load_pretrained and cfg.dense_map_pretrained is not None:
                _load_dense_map(self.dense_head, cfg.dense_map_pretrained)
        elif cfg.dense_stride:
            channels = self.backbone.body.stride8_channels if cfg.dense_stride == 8 else d
            self.dense_head = DenseHead(channels, cfg.num_classes)
        self.keypoint_reader = KeypointReader(roi_channels) if cfg.keypoint_reader else None
        self.half_turn_head = None
        if cfg.half_turn_class:
            self.half_turn_head = MLP(d, d, len(HALF_TURNS), 3)
            self.half_turn_head.zero_last()  # ties: the identity, the regressed rotation unturned
        self.roi_head = RoIHead.from_config(roi_channels, cfg) if cfg.roi_head else None

    # ---- single-frame path -------------------------------------------------------------------
    def encode_frames(self, images: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        """(M, 3, H, W) images in [0, 1] -> decoder outputs of every layer (L, M, N, d), with query
        selection the queries' reference boxes (M, N, 4) cxcywh, with the keypoint reader its
        offsets (L, M, N, 32, 2), with the RoI head out of training mode the map it reads
        (M, C, h8, w8), for `predict` (each None without)."""
        hs, dense, reference, read = self._encode(images, dense_outputs=False)
        return hs, reference, read, dense.get("roi_map")

    def _encode(self, images: torch.Tensor, dense_outputs: bool
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor | None, torch.Tensor | None]:
        """(M, 3, H, W) -> decoder outputs (L, M, N, d), the dense encoder outputs ("enc_logits"
        (M, h, w, C+1), with query selection "enc_boxes" (M, h, w, 4); empty without the encoder
        class head, and without `dense_outputs` unless query selection needs them), the reference
        boxes (M, N, 4) or None and the keypoint reader's offsets (L, M, N, 32, 2) or None. With
        `dense_outputs` in training mode the dense head's outputs join them (`_pixel_outputs`), and
        "roi_map" (M, C, h8, w8) where a reader trained on true boxes or the RoI head at inference
        reads it (`_with_roi_map`)."""
        pixel_head = dense_outputs and self.training and self.dense_head is not None
        features, fine, pixel = self._backbone_maps(normalize_images(images), pixel_head)
        pos = self.position(features)
        if not self.cfg.query_selection:
            hs, memory = self.transformer(features, pos, self.query_embed.weight)  # learned queries
            dense = dict(pixel)
            if dense_outputs and self.encoder_class_head is not None:
                dense["enc_logits"] = self.encoder_class_head(memory.unflatten(1, features.shape[-2:]))
            hs, read = self._read_queries(hs, fine, None)
            return hs, self._with_roi_map(dense, fine, dense_outputs), None, read
        memory, pos = self.transformer.encode(features, pos)  # (M, hw, d) each
        memory_grid = memory.unflatten(1, features.shape[-2:])  # (M, h, w, d)
        dense = {"enc_logits": self.encoder_class_head(memory_grid),
                 "enc_boxes": self.query_selection.proposals(memory_grid), **pixel}
        tgt, query_pos, reference = self.query_selection(memory_grid, dense["enc_logits"], dense["enc_boxes"])
        hs = self.transformer.decode(tgt, memory, pos, query_pos)
        hs, read = self._read_queries(hs, fine, reference)
        return hs, self._with_roi_map(dense, fine, dense_outputs), reference, read

    @property
    def _teacher(self) -> bool:
        """The keypoint reader is trained on true boxes (training mode only)."""
        return self.training and self.keypoint_reader is not None and self.cfg.keypoint_reader_teacher

    @property
    def _roi_teacher(self) -> bool:
        """The RoI head is trained on true boxes (training mode only)."""
        return self.training and self.roi_head is not None

    def _with_roi_map(self, dense: dict[str, torch.Tensor], fine: torch.Tensor | None,
                      dense_outputs: bool) -> dict[str, torch.Tensor]:
        """The dense outputs plus "roi_map" (M, C, h8, w8) where something reads it after the queries:
        a reader trained on true boxes (training, with `dense_outputs`), the RoI head at inference."""
        teachers = dense_outputs and (self._teacher or self._roi_teacher)
        return {**dense, "roi_map": fine} if teachers or self._roi_inference else dense

    @property
    def _roi_inference(self) -> bool:
        """The RoI head reads inside the predicted boxes (out of training mode)."""
        return not self.training and self.roi_head is not None

    @torch.no_grad()
    def read_keypoints(self, images: torch.Tensor, boxes: list[torch.Tensor]) -> torch.Tensor:
        """The keypoint reader's own keypoints inside given boxes (a diagnostic of what it reads at the
        true boxes): images (M, 3, H, W) in [0, 1], boxes per image (M tensors (G_m, 4) cxcywh) ->
        (sum G_m, 32, 2) normalised, each box's centre + its size x the reader's offsets."""
        if self.keypoint_reader is None:
            raise ValueError("read_keypoints needs a model with keypoint_reader: true")
        fine = self._backbone_maps(normalize_images(images), pixel_head=False)[1]  # (M, C, h8, w8)
        return self._boxed_keypoints(fine, boxes, 0.0)

    @torch.no_grad()
    def read_roi(self, images: torch.Tensor, boxes: list[torch.Tensor], K: torch.Tensor | None = None
                 ) -> dict[str, torch.Tensor]:
        """The RoI head's read inside given boxes (a diagnostic of what it reads at the true boxes, what
        its training fits): images (M, 3, H, W) in [0, 1], boxes per image (M tensors (G_m, 4)
        cxcywh) (and their cameras K (M, 3, 3)) -> `boxed_roi`'s read, (sum G_m, ...) in the order of
        the boxes."""
        if self.roi_head is None:
            raise ValueError("read_roi needs a model with roi_head: true")
        return self.boxed_roi(self.roi_map(images), boxes, 0.0, K)

    def roi_map(self, images: torch.Tensor) -> torch.Tensor:
        """Images (M, 3, H, W) in [0, 1] -> the map the RoI readers sample (M, C, h8, w8)."""
        fine = self._backbone_maps(normalize_images(images), pixel_head=False)[1]
        if fine is None:
            raise ValueError("roi_map needs a model with roi_features, keypoint_reader or roi_head")
        return fine

    def _boxed_keypoints(self, fine: torch.Tensor, boxes: list[torch.Tensor], noise: float) -> torch.Tensor:
        """The reader on maps (B, C, h8, w8) at boxes per map (B tensors (G_b, 4) cxcywh), displaced by
        `noise` (`displaced_boxes`) -> keypoints (sum G_b, 32, 2) normalised, in the order of the boxes."""
        shown, counts = _padded_boxes(fine, boxes, noise)  # (B, G, 4)
        offsets = self.keypoint_reader(fine, shown[None])[0].float()  # (B, G, 32, 2) box units
        keypoints = shown[..., None, :2] + shown[..., None, 2:] * offsets  # (B, G, 32, 2)
        return torch.cat([keypoints[b, :n] for b, n in enumerate(counts)])

    def boxed_roi(self, fine: torch.Tensor, boxes: list[torch.Tensor], noise: float,
                  K: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The RoI head on maps (B, C, h8, w8) at boxes per map (B tensors (G_b, 4) cxcywh), displaced
        by `noise` -> `roi_head.unpack` of its read (sum G_b, ...) in the order of the boxes, with
        "shown" (sum G_b, 4), the displaced boxes it read at; with a depth reader and the maps' cameras
        K (B, 3, 3) at the model input size, "depth" (sum G_b,) in metres (`roi_head.read_depth`)."""
        shown, counts = _padded_boxes(fine, boxes, noise)  # (B, G, 4)
        packed = self.roi_head(fine, shown)  # (B, G, PACKED ...)
        flat = torch.cat([packed[b, :n] for b, n in enumerate(counts)])
        shown = torch.cat([shown[b, :n] for b, n in enumerate(counts)])  # (sum G_b, 4)
        out = {**unpack(flat, self.roi_head.classes), "shown": shown}
        if "log_depth" in out and K is not None:
            cameras = torch.cat([K[b].expand(n, 3, 3) for b, n in enumerate(counts)]).to(flat)
            out["depth"] = read_depth(out["log_depth"], cameras, self.cfg.depth_prior, self.cfg.f_train)
        return out

    def _backbone_maps(self, normalized: torch.Tensor, pixel_head: bool
                       ) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, torch.Tensor]]:
        """Normalised images (M, 3, H, W) -> the projected map (M, d, h, w), the map the RoI reader
        samples (layer2's (M, C2, h8, w8); with roi_map dense the geometry (M, 4, h8, w8), with both
        (M, C2 + 4, h8, w8); None when nothing needs it) and, with `pixel_head`, the dense outputs."""
        if not self.cfg.geometry_head:
            if self.roi is None and self.roi_head is None and not (pixel_head and self.cfg.dense_stride == 8):
                features, fine = self.backbone(normalized), None
            else:
                features, fine = self.backbone.forward_with_stride8(normalized)  # ..., (M, C2, h8, w8)
            return features, fine, self._pixel_outputs(features, fine) if pixel_head else {}
        features, fine, last = self.backbone.forward_maps(normalized)  # ..., (M, C, h, w)
        logits, coords = self.dense_head(fine, last)  # (M, h8, w8, C+1), (M, h8, w8, 3)
        geometry = geometry_map(logits, coords).detach()  # (M, 4, h8, w8)
        sampled = geometry if self.cfg.roi_map == "dense" else torch.cat([fine, geometry.to(fine.dtype)], 1)
        return features, sampled, {"dense_logits": logits, "dense_coords": coords} if pixel_head else {}

    def _pixel_outputs(self, features: torch.Tensor, fine: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """The dense head's "dense_logits" (M, h, w, C+1) and "dense_coords" (M, h, w, 3) on the map of
        `dense_stride`: layer2's (M, C2, h8, w8) for 8, else the projected map (M, d, h, w)."""
        logits, coords = self.dense_head(fine if self.cfg.dense_stride == 8 else features)
        return {"dense_logits": logits, "dense_coords": coords}

    def _read_queries(self, hs: torch.Tensor, fine: torch.Tensor | None, reference: torch.Tensor | None
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Decoder outputs (L, M, N, d) plus, with `roi_features`, the RoI features of the boxes
        they predict on the stride-8 map (M, C2, h8, w8) (with roi_map dense the geometry map
        (M, 4, h8, w8), with both their channels side by side); and with `keypoint_reader` its
        offsets (L, M, N, 32, 2) read on the same map inside the boxes the new embeddings predict."""
        if self.roi is None:
            return hs, None
        hs = hs + self.roi(fine, self.heads.boxes(hs, reference))
        if self.keypoint_reader is None:
            return hs, None
        read = self.keypoint_reader(fine, self.heads.boxes(hs, reference))  # (L, M, N, 32, 2)
        return hs, read.detach() if self._teacher else read

    @property
    def _state_has_keypoints(self) -> bool:
        """Frame states carry keypoints for TOFM1 and TOFM2 (the pose heads' input), pose for TOFM2."""
        return self.tofm_keypoints is not None or self.tofm_pose is not None

    def frame_state(self, embeddings: torch.Tensor, reference: torch.Tensor | None = None,
                    read: torch.Tensor | None = None) -> FrameState:
        """Single-frame (unfused) values that later frames fuse: (..., N, d) with the reference boxes
        (..., N, 4) of query selection and the keypoint reader's offsets (..., N, 32, 2) -> FrameState."""
        state = {"embeddings": embeddings}
        if self._state_has_keypoints:
            keypoints = self.heads.keypoints(embeddings, reference, read=read)
            state["keypoints"] = keypoints
            if self.tofm_pose is not None:
                state["pose"] = self.pose_heads(keypoints, embeddings)
        return state

    # ---- fusion and outputs for the current frame ----------------------------------------------
    def predict(self, emb: torch.Tensor, past: FrameState | None, K: torch.Tensor,
                reference: torch.Tensor | None = None, read: torch.Tensor | None = None,
                with_state: bool = False, roi_map: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Current embeddings (B, N, d), past states (B, P, ...) or None, K (B, 3, 3), with query
        selection the current reference boxes (B, N, 4), with the keypoint reader the current
        frame's offsets (B, N, 32, 2) -> outputs. With `roi_map` (B, C, h8, w8), the current frame's
        map the RoI head reads (`encode_frames`), its read inside the predicted boxes gives the
        outputs' boxes, rotations and half-turn logits.

        `with_state` also returns "frame_state", the current frame's own `frame_state(emb)` for a
        streaming cache, computed in the same head passes as the fused outputs (one batched call
        per head instead of two).
        """
        p = 0 if past is None else past["embeddings"].shape[1]
        rfe = self.past_rfe[self.past_rfe.shape[0] - p:]  # (P, d) offsets P..1, oldest first
        state_kp = with_state and self._state_has_keypoints
        fused = self.tefm(emb, past["embeddings"], rfe) if self.tefm is not None and p else emb
        out, own = _paired(self.heads, fused, emb if state_kp else None, reference, read)
        keypoints = out["pred_keypoints"]  # (B, N, 32, 2)
        if self.tofm_keypoints is not None and p:
            flat = self.tofm_keypoints(keypoints.flatten(-2), past["keypoints"].flatten(-2), rfe)
            keypoints = flat.unflatten(-1, (32, 2))
        own_kp = own["pred_keypoints"] if own is not None else None
        # The embeddings go to the pose heads only when their rotation reads them (no needless copy).
        with_emb = self.cfg.rotation_from_embedding
        pose_in = (keypoints, fused) if with_emb else keypoints
        own_in = None
        if own_kp is not None and self.tofm_pose is not None:
            own_in = (own_kp, emb) if with_emb else own_kp
        pose, own_pose = _paired(self.pose_heads, pose_in, own_in)
        if self.tofm_pose is not None and p:
            pose = self.tofm_pose(pose, past["pose"], rfe)
        out["pred_keypoints"] = keypoints
        out.update(decode_pose(pose, K, self.cfg.image_size, self.cfg.f_train))
        out["embeddings"] = fused
        if self.half_turn_head is not None:
            out["pred_half_turn"] = self.half_turn_head(fused).float()  # (B, N, 4)
        if roi_map is not None:
            read_out = unpack(self.roi_head(roi_map, out["pred_boxes"]), self.roi_head.classes)
            if "class_logits" in read_out:  # the detector's no-object probability, the reader's classes
                out["pred_logits"] = class_logits(out["pred_logits"], read_out["class_logits"])
            out.update(pred_boxes=read_out["boxes"], pred_rot6d=read_out["rot6d"], pred_R=read_out["R"],
                       pred_half_turn=read_out["half_turn"])
            if "centre" in read_out:  # its centre at its own depth read, else at the pose head's
                if "log_depth" in read_out:
                    depth = read_depth(read_out["log_depth"], K[:, None], self.cfg.depth_prior,
                                       self.cfg.f_train)  # (B, N)
                else:
                    depth = out["pred_uvz"][..., 2]  # (B, N)
                out["pred_t"] = centre_translation(read_out["boxes"], read_out["centre"], depth, K[:, None],
                                                   self.cfg.image_size)
        if with_state:
            own_state = (("embeddings", emb), ("keypoints", own_kp), ("pose", own_pose))
            out["frame_state"] = {key: value for key, value in own_state if value is not None}
        return out

    def forward(self, images: torch.Tensor, K: torch.Tensor, aux: bool = True,
                all_frames: bool = False, boxes: list[torch.Tensor] | None = None) -> dict:
        """Window (B, T, 3, H, W) in [0, 1] with K (B, T, 3, 3) -> outputs for frame T-1 (module doc).

        With `all_frames`, `frame_outputs` also holds the outputs of frames 0..T-2, each fused with
        its own earlier frames of the window only (as streaming would produce them). `boxes`, the
        true boxes of frame T-1 (B tensors (G_b, 4) cxcywh), are read only by the teacher-forced
        keypoint reader in training mode (and needed there).
        """
        b, t = self._check_inputs(images, K)
        if (self._teacher or self._roi_teacher) and boxes is None:
            raise ValueError("keypoint_reader_teacher / roi_head: training needs the true boxes, "
                             "forward(..., boxes=)")
        hs, dense, reference, read = self._encode(images.flatten(0, 1), dense_outputs=True)  # (L, B*T, N, d)
        roi_map = dense.pop("roi_map", None)
        if roi_map is not None:
            roi_map = roi_map.unflatten(0, (b, t))  # (B, T, C, h8, w8)
        hs = hs.unflatten(1, (b, t))  # (L, B, T, N, d)
        if reference is not None:
            reference = reference.unflatten(0, (b, t))  # (B, T, N, 4)
        if read is not None:
            read = read.unflatten(1, (b, t))  # (L, B, T, N, 32, 2)
        frame_embeddings = hs[-1]  # (B, T, N, d)
        fuse = self.cfg.temporal_fusion and t > 1
        states = None
        if fuse:
            past_reference = None if reference is None else reference[:, :-1]  # (B, T-1, N, 4)
            past_read = None if read is None else read[-1, :, :-1]  # (B, T-1, N, 32, 2)
            states = self.frame_state(frame_embeddings[:, :-1], past_reference, past_read)
        frames = range(t) if all_frames else [t - 1]
        roi = roi_map if self._roi_inference else None
        outputs = [self._frame_output(hs, states, K[:, k], k, aux, reference, read, roi) for k in frames]
        out = outputs[-1]
        if all_frames:
            out["frame_outputs"] = outputs[:-1]
        out["frame_embeddings"] = frame_embeddings
        if reference is not None:
            out["frame_references"] = reference  # (B, T, N, 4)
        out.update({key: value.unflatten(0, (b, t)) for key, value in dense.items()})  # (B, T, h, w, ...)
        if roi_map is not None and self.training:
            last = roi_map[:, -1]  # (B, C, h8, w8)
            noise = float(self.cfg.reader_box_noise)
            if self._teacher:
                out["teacher_keypoints"] = self._boxed_keypoints(last, boxes, noise)
            if self._roi_teacher:
                copies = self.cfg.roi_head_copies  # each true box read this many times, displaced anew
                seen = last.detach() if self.cfg.roi_head_detach else last  # its losses train the trunk?
                read = self.boxed_roi(seen, [box.repeat(copies, 1) for box in boxes], noise, K[:, -1])
                out["teacher_roi"] = {**read, "copies": copies}
        return out

    def _frame_output(self, hs: torch.Tensor, states: FrameState | None, K: torch.Tensor, k: int,
                      aux: bool, reference: torch.Tensor | None, read: torch.Tensor | None,
                      roi: torch.Tensor | None = None) -> dict:
        """Outputs of window frame k from decoder outputs hs (L, B, T, N, d) (and reference boxes
        (B, T, N, 4), the keypoint reader's offsets (L, B, T, N, 32, 2), the map the RoI head reads at
        the last layer's boxes (B, T, C, h8, w8)), fused with frames < k."""
        past = None if states is None or k == 0 else {key: v[:, :k] for key, v in states.items()}
        ref = None if reference is None else reference[:, k]

        def layer(i: int) -> dict:
            return self.predict(hs[i, :, k], past, K, ref, None if read is None else read[i, :, k],
                                roi_map=None if roi is None or i != -1 else roi[:, k])

        out = layer(-1)
        if aux:
            out["aux_outputs"] = [layer(i) for i in range(hs.shape[0] - 1)]
        return out

    def _check_inputs(self, images: torch.Tensor, K: torch.Tensor) -> tuple[int, int]:
        w, h = self.cfg.image_size
        if images.dim() != 5 or images.shape[2] != 3 or tuple(images.shape[-2:]) != (h, w):
            raise ValueError(f"images must be (B, T, 3, {h}, {w}) for image_size [{w}, {h}], "
                             f"got {tuple(images.shape)}")
        b, t = images.shape[:2]
        if t > self.cfg.window:
            raise ValueError(f"window of {t} frames is longer than the configured window {self.cfg.window}")
        if tuple(K.shape) != (b, t, 3, 3):
            raise ValueError(f"K must be (B, T, 3, 3) = ({b}, {t}, 3, 3), got {tuple(K.shape)}")
        return b, t


def _padded_boxes(fine: torch.Tensor, boxes: list[torch.Tensor], noise: float
                  ) -> tuple[torch.Tensor, list[int]]:
    """Boxes per map of fine (B, C, h8, w8) (B tensors (G_b, 4) cxcywh) -> (B, G, 4) float, displaced
    by `noise` (`displaced_boxes`), padded to the most boxes of a map (at least one slot, so a map
    without objects still samples), and the counts G_b."""
    if len(boxes) != fine.shape[0]:
        raise ValueError(f"RoI readers: {len(boxes)} box sets for {fine.shape[0]} images")
    counts = [len(b) for b in boxes]
    padded = fine.new_full((len(boxes), max([*counts, 1]), 4), 0.5, dtype=torch.float32)  # (B, G, 4)
    for b, box in enumerate(boxes):
        padded[b, :counts[b]] = box.float()
    return displaced_boxes(padded, noise), counts


def _load_dense_map(head: DenseFPN, path: str) -> None:
    """Load a `motpose pretrain` dense head file (DenseFPN names) into `head`; a missing or mismatched
    file is a ValueError naming the config field."""
    what = "dense head file (config field 'dense_map_pretrained')"
    state = read_torch_file(path, what, missing=FileNotFoundError)
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a DenseFPN state dict ({what}), got {type(state).__name__}")
    try:
        head.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: does not match the model's dense head (dense_map_pretrained; a trunk "
                         f"of the same backbone and catalogue is needed): {exc}") from exc


def _paired(fn, x, extra, *shared: torch.Tensor | None):
    """(fn(*x, *shared), fn(*extra, *shared)) with one call on both stacked along the batch (None for
    a missing extra; one call when they are the same tensors). x and extra are tensors or tuples of
    tensors; fn returns a tensor or a dict of tensors."""
    xs = x if isinstance(x, tuple) else (x,)
    if extra is None:
        return fn(*xs, *shared), None
    es = extra if isinstance(extra, tuple) else (extra,)
    if all(a is e for a, e in zip(xs, es, strict=True)):
        y = fn(*xs, *shared)
        return y, y
    b = xs[0].shape[0]
    stacked = (torch.cat([a, e]) for a, e in zip(xs, es, strict=True))  # (2B, ...)
    y = fn(*stacked, *(None if s is None else torch.cat([s, s]) for s in shared))
    if isinstance(y, dict):
        return {k: v[:b] for k, v in y.items()}, {k: v[b:] for k, v in y.items()}
    return y[:b], y[b:]
