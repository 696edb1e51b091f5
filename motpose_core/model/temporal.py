"""Temporal fusion modules: TEFM on object embeddings, TOFM on object outputs (MOTPose).

Past frames enter as their single-frame (unfused) embeddings / outputs, so a streaming predictor
can cache them. `past_rfe` (P, d) is the relative frame encoding of the P past frames' distances to
the current frame (1 = the previous frame; the model keeps them in a table); each module is a no-op
when P = 0 (start of a sequence).

- TEFM: each past embedding is concatenated with its relative frame encoding (RFE) and projected
  back to d; stacked over the past frames they are key and value of a cross-attention whose query
  is the current embeddings; LayerNorm; added to the current embeddings. The LayerNorm's weight
  starts at `norm_init` (1 as in PyTorch and the paper; a small value is LayerScale, CaiT).
- TOFM: a linear projection of each frame's output (P values) to d plus its RFE (offset 0 for the
  current frame), cross-attention, LayerNorm, projection back to P values, added to the current
  output. The back-projection starts small (our choice) so the fused output starts near the
  single-frame output.

The cross-attentions keep nn.MultiheadAttention's parameters but run through `cross_attention`:
the same computation (one packed key/value projection, scaled_dot_product_attention) without the
module's per-call argument handling, which on CPU costs more than the attention itself at these
sizes (N queries against P*N keys) and is paid on every streamed frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from motpose_core.model.position_encoding import relative_frame_encoding
from motpose_core.precision import full_precision

OUTPUT_PROJ_GAIN = 0.01


def cross_attention(attn: nn.MultiheadAttention, query: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
    """`attn(query, kv, kv)[0]` of a batch-first attention: query (B, Nq, d), kv (B, Nk, d) -> (B, Nq, d)."""
    b, nq, d = query.shape
    h = attn.num_heads
    w, bias = attn.in_proj_weight, attn.in_proj_bias
    q = F.linear(query, w[:d], bias[:d]).view(b, nq, h, d // h).transpose(1, 2)  # (B, h, Nq, d/h)
    k, v = F.linear(kv, w[d:], bias[d:]).view(b, -1, 2 * h, d // h).transpose(1, 2).chunk(2, dim=1)
    out = F.scaled_dot_product_attention(q, k, v, dropout_p=attn.dropout if attn.training else 0.0)
    return attn.out_proj(out.transpose(1, 2).reshape(b, nq, d))  # (B, Nq, d)


class TEFM(nn.Module):
    """Current (B, N, d) + past (B, P, N, d) embeddings with past_rfe (P, d) -> fused (B, N, d)."""

    def __init__(self, d_model: int, nheads: int, dropout: float, norm_init: float = 1.0) -> None:
        super().__init__()
        self.frame_proj = nn.Linear(2 * d_model, d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(d_model)
        nn.init.constant_(self.norm.weight, norm_init)

    def forward(self, current: torch.Tensor, past: torch.Tensor, past_rfe: torch.Tensor) -> torch.Tensor:
        b, p, n, d = past.shape
        if p == 0:
            return current
        rfe = past_rfe.to(past.dtype)[None, :, None, :].expand(b, p, n, d)  # (B, P, N, d)
        kv = self.frame_proj(torch.cat([past, rfe], dim=-1)).reshape(b, p * n, d)  # (B, P*N, d)
        return current + self.norm(cross_attention(self.cross_attn, current, kv))  # (B, N, d)


class TOFM(nn.Module):
    """Current (B, N, P_out) + past (B, P, N, P_out) outputs with past_rfe (P, d) -> fused (B, N, P_out)."""

    def __init__(self, out_dim: int, d_model: int, nheads: int, dropout: float) -> None:
        super().__init__()
        self.d_model = d_model
        self.in_proj = nn.Linear(out_dim, d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(d_model)
        self.out_proj = nn.Linear(d_model, out_dim)
        nn.init.xavier_uniform_(self.out_proj.weight, gain=OUTPUT_PROJ_GAIN)
        nn.init.zeros_(self.out_proj.bias)
        self.register_buffer("current_rfe", relative_frame_encoding(torch.zeros(1), d_model)[0],
                             persistent=False)  # (d,) offset 0

    @full_precision  # fuses keypoints and pose parameters: outputs, kept fp32 as the heads
    def forward(self, current: torch.Tensor, past: torch.Tensor, past_rfe: torch.Tensor) -> torch.Tensor:
        b, p, n, _ = past.shape
        if p == 0:
            return current
        q = self.in_proj(current) + self.current_rfe.to(current.dtype)  # (B, N, d)
        kv = self.in_proj(past) + past_rfe.to(past.dtype)[:, None, :]  # (B, P, N, d)
        fused = cross_attention(self.cross_attn, q, kv.reshape(b, p * n, self.d_model))  # (B, N, d)
        return current + self.out_proj(self.norm(fused))
