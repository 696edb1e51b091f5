"""DETR encoder-decoder transformer (post-norm), batch-first.

The encoder runs self-attention over the flattened feature map (positional encoding added to
queries and keys of every layer); the decoder turns N learned object queries into N object
embeddings and returns every layer's (normed) output for the auxiliary losses. `encode` and
`decode` are the two halves, for decoders whose queries come from the encoder (query selection).
"""

from __future__ import annotations

import torch
from torch import nn


class EncoderLayer(nn.Module):
    def __init__(self, d_model: int, nheads: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, src: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        q = k = src + pos
        src = self.norm1(src + self.dropout1(self.self_attn(q, k, src, need_weights=False)[0]))
        ffn = self.linear2(self.dropout(torch.relu(self.linear1(src))))
        return self.norm2(src + self.dropout2(ffn))


class DecoderLayer(nn.Module):
    def __init__(self, d_model: int, nheads: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d_model, nheads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, tgt: torch.Tensor, memory: torch.Tensor, pos: torch.Tensor,
                query_pos: torch.Tensor) -> torch.Tensor:
        q = k = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout1(self.self_attn(q, k, tgt, need_weights=False)[0]))
        attn = self.cross_attn(tgt + query_pos, memory + pos, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.dropout2(attn))
        ffn = self.linear2(self.dropout(torch.relu(self.linear1(tgt))))
        return self.norm3(tgt + self.dropout3(ffn))


class Transformer(nn.Module):
    """(B, d, h, w) features + (B, d, h, w) position + (N, d) queries -> (L, B, N, d) per decoder layer."""

    def __init__(self, d_model: int, nheads: int, enc_layers: int, dec_layers: int,
                 dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.encoder = nn.ModuleList(EncoderLayer(d_model, nheads, dim_feedforward, dropout)
                                     for _ in range(enc_layers))
        self.decoder = nn.ModuleList(DecoderLayer(d_model, nheads, dim_feedforward, dropout)
                                     for _ in range(dec_layers))
        self.decoder_norm = nn.LayerNorm(d_model)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, features: torch.Tensor, pos: torch.Tensor, query_embed: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """features and pos (B, d, h, w), query_embed (N, d) -> decoder outputs of every layer
        (L, B, N, d) and the encoder output (B, hw, d)."""
        memory, pos = self.encode(features, pos)
        query_pos = query_embed[None].expand(memory.shape[0], -1, -1)  # (B, N, d)
        return self.decode(torch.zeros_like(query_pos), memory, pos, query_pos), memory

    def encode(self, features: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """features and pos (B, d, h, w) -> encoder output and position, both flattened (B, hw, d)."""
        src = features.flatten(2).transpose(1, 2)  # (B, hw, d)
        pos = pos.flatten(2).transpose(1, 2)  # (B, hw, d)
        for layer in self.encoder:
            src = layer(src, pos)
        return src, pos

    def decode(self, tgt: torch.Tensor, memory: torch.Tensor, pos: torch.Tensor,
               query_pos: torch.Tensor) -> torch.Tensor:
        """Query content and position (B, N, d), memory and its position (B, hw, d) -> (L, B, N, d)."""
        outputs = []
        for layer in self.decoder:
            tgt = layer(tgt, memory, pos, query_pos)
            outputs.append(self.decoder_norm(tgt))
        return torch.stack(outputs)
