"""Temporal fusion modules: TEFM on object embeddings, TOFM on object outputs (MOTPose).

Past frames enter as their single-frame (unfused) embeddings / outputs, so a streaming predictor
can cache them. `offsets` (P,) are the frame distances of the P past frames to the current frame
(1 = the previous frame); each module is a no-op when P = 0 (start of a sequence).

- TEFM: each past embedding is concatenated with its relative frame encoding (RFE) and projected
  back to d; stacked over the past frames they are key and value of a cross-attention whose query
  is the current embeddings; LayerNorm; added to the current embeddings.
- TOFM: a linear projection of each frame's output (P values) to d plus its RFE (offset 0 for the
  current frame), cross-attention, LayerNorm, projection back to P values, added to the current
  output. The back-projection starts small (our choice) so the fused output starts near the
  single-frame output.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.model.position_encoding import relative_frame_encoding

OUTPUT_PROJ_GAIN = 0.01


class TEFM(nn.Module):
    """Current (B, N, d) + past (B, P, N, d) embeddings -> fused (B, N, d)."""

    def __init__(self, d_model: int, nheads: int, dropout: float) -> None:
        super().__init__()
        self.d_model = d_model
        self.frame_proj = nn.Linear(2 * d_model, d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, current: torch.Tensor, past: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        b, p, n, d = past.shape
        if p == 0:
            return current
        rfe = relative_frame_encoding(offsets, d).to(past.dtype)  # (P, d)
        kv = self.frame_proj(torch.cat([past, rfe[None, :, None, :].expand(b, p, n, d)], dim=-1))
        kv = kv.reshape(b, p * n, d)  # (B, P*N, d)
        fused = self.cross_attn(current, kv, kv, need_weights=False)[0]  # (B, N, d)
        return current + self.norm(fused)


class TOFM(nn.Module):
    """Current (B, N, P_out) + past (B, P, N, P_out) outputs -> fused (B, N, P_out)."""

    def __init__(self, out_dim: int, d_model: int, nheads: int, dropout: float) -> None:
        super().__init__()
        self.d_model = d_model
        self.in_proj = nn.Linear(out_dim, d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(d_model)
        self.out_proj = nn.Linear(d_model, out_dim)
        nn.init.xavier_uniform_(self.out_proj.weight, gain=OUTPUT_PROJ_GAIN)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, current: torch.Tensor, past: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        b, p, n, _ = past.shape
        if p == 0:
            return current
        rfe = relative_frame_encoding(torch.cat([offsets.new_zeros(1), offsets]), self.d_model)
        rfe = rfe.to(past.dtype)  # (1 + P, d)
        q = self.in_proj(current) + rfe[0]  # (B, N, d)
        kv = (self.in_proj(past) + rfe[1:, None, :]).reshape(b, p * n, self.d_model)  # (B, P*N, d)
        fused = self.cross_attn(q, kv, kv, need_weights=False)[0]  # (B, N, d)
        return current + self.out_proj(self.norm(fused))
