"""Query selection: object queries taken from the encoder's best cells (a convergence aid, not in the paper).

The paper's decoder starts from N learned object queries, which DETR needs long schedules to
specialise. With `query_selection` (the two-stage variant of Deformable DETR, as DINO's query
selection) every encoder cell proposes a box and, through the encoder class head, a class; the N
cells with the highest object probability become the decoder's queries:
    content  = the cell's encoder output,
    position = a linear map of the sine encoding of the cell's proposed box (the reference box),
and the detection heads predict the box as a correction of the reference box in logit space and the
keypoints around its centre. Proposals start as boxes of side `BOX_PRIOR` centred on their cells;
they are trained densely (criterion `encoder_box_loss`), and the reference boxes are detached from
the decoder's losses, as in both papers.

The queries are ordered by encoder score, so query slot n holds no fixed object across frames;
TEFM and TOFM attend over all past objects and do not depend on the order.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.model.geometry import cell_centres, inverse_sigmoid
from motpose_core.model.heads import MLP
from motpose_core.model.position_encoding import box_sine_encoding

BOX_PRIOR = 0.1  # side of a cell's initial proposal, normalised to the image


def cell_anchors(h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
    """(h, w, 4) cxcywh boxes of side BOX_PRIOR centred on the cells of an h x w grid over the image."""
    cy, cx = torch.meshgrid(*cell_centres(h, w, device), indexing="ij")  # (h, w) each
    size = torch.full_like(cx, BOX_PRIOR)
    return torch.stack([cx, cy, size, size], dim=-1)


class QuerySelection(nn.Module):
    """Encoder output (M, h, w, d) + encoder class logits (M, h, w, C+1) -> proposals and queries."""

    def __init__(self, d_model: int, num_queries: int) -> None:
        super().__init__()
        self.num_queries = num_queries
        self.box_embed = MLP(d_model, d_model, 4, 3)
        self.box_embed.zero_last()  # proposals start as the cell anchors
        self.query_pos = nn.Linear(d_model, d_model)

    def proposals(self, memory: torch.Tensor) -> torch.Tensor:
        """(M, h, w, d) -> (M, h, w, 4) cxcywh normalised box proposed by every cell."""
        anchors = cell_anchors(memory.shape[1], memory.shape[2], memory.device)  # (h, w, 4)
        return (self.box_embed(memory) + inverse_sigmoid(anchors)).sigmoid()

    def forward(self, memory: torch.Tensor, enc_logits: torch.Tensor, proposals: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> content (M, N, d), query position (M, N, d), reference boxes (M, N, 4) (detached) of the
        N cells with the highest object probability (max over the object classes)."""
        h, w, d = memory.shape[1:]
        if h * w < self.num_queries:
            raise ValueError(f"query selection needs at least num_queries={self.num_queries} encoder "
                             f"cells, the feature map has {h}x{w}; use a larger image_size")
        scores = enc_logits.detach().float().softmax(-1)[..., :-1].amax(-1).flatten(1)  # (M, hw)
        top = scores.topk(self.num_queries, dim=1).indices  # (M, N)
        content = memory.flatten(1, 2).gather(1, top[..., None].expand(-1, -1, d))  # (M, N, d)
        reference = proposals.detach().flatten(1, 2).gather(1, top[..., None].expand(-1, -1, 4))  # (M, N, 4)
        position = self.query_pos(box_sine_encoding(reference, d))  # (M, N, d)
        return content, position, reference
