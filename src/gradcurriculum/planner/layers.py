"""Attention and transformer blocks, written as explicit math.

Why not ``nn.MultiheadAttention`` / ``nn.TransformerEncoderLayer``: their eval-mode fast
paths and the flash / memory-efficient SDPA kernels have no forward-mode AD, and TracIn
scores every scenario with ``torch.func.jvp`` (DESIGN.md, "TracIn without a backward
pass"). The parameter layout is nevertheless ``nn.MultiheadAttention``'s (``in_proj_weight``
(3d, d), ``in_proj_bias`` (3d), ``out_proj`` Linear(d, d)): 4d^2 + 4d parameters, 263,168
at d = 256, so counts and state-dict names match the release.

Masks here follow the data contract: ``True`` = valid (attend to it), never the
"True = padding" convention of ``key_padding_mask``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class MultiHeadAttention(nn.Module):
    def __init__(self, d_model: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        # The same initialisation as nn.MultiheadAttention.
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: torch.Tensor, key: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """query (B, Lq, d), key = value (B, Lk, d), key_valid (B, Lk) or (B, Lq, Lk) bool -> (B, Lq, d).

        Every query must see at least one valid key (softmax over an empty set is NaN).
        """
        B, Lq, d = query.shape
        Lk = key.shape[1]
        H, hd = self.heads, d // self.heads
        w, b = self.in_proj_weight, self.in_proj_bias
        if query is key:  # self-attention: one matmul for q, k and v
            q, k, v = F.linear(query, w, b).chunk(3, dim=-1)  # 3 x (B, L, d)
        else:
            q = F.linear(query, w[:d], b[:d])  # (B, Lq, d)
            k, v = F.linear(key, w[d:], b[d:]).chunk(2, dim=-1)  # 2 x (B, Lk, d)
        # Scale q rather than the logits: (Lq, hd) elements instead of (Lq, Lk).
        q = (q * (1.0 / math.sqrt(hd))).view(B, Lq, H, hd).transpose(1, 2)  # (B, H, Lq, hd)
        k = k.view(B, Lk, H, hd).transpose(1, 2)  # (B, H, Lk, hd)
        v = v.view(B, Lk, H, hd).transpose(1, 2)  # (B, H, Lk, hd)

        if key_valid.dim() == 2:
            key_valid = key_valid[:, None, None, :]  # (B, 1, 1, Lk)
        else:
            key_valid = key_valid[:, None, :, :]  # (B, 1, Lq, Lk)
        # An additive 0 / -inf mask: one pass over the logits instead of masked_fill's copy and
        # fill, and a constant, so forward-mode AD passes the logits' tangent through untouched.
        mask = torch.where(key_valid, 0.0, float("-inf")).to(q.dtype)  # (B, 1, 1 or Lq, Lk)
        logits = q @ k.transpose(-2, -1) + mask  # (B, H, Lq, Lk)
        attn = F.dropout(logits.softmax(dim=-1), self.dropout, self.training)  # (B, H, Lq, Lk)
        out = (attn @ v).transpose(1, 2).reshape(B, Lq, d)  # (B, Lq, d)
        return self.out_proj(out)


class FeedForward(nn.Module):
    """Linear -> GELU -> dropout -> Linear -> dropout (the residual branch of a block)."""

    def __init__(self, d_model: int, ff: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(d_model, ff), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff, d_model), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SelfAttentionBlock(nn.Module):
    """Post-norm transformer layer: x = LN(x + attn(x)); x = LN(x + FF(x)).

    The fusion encoder's layer (same math as ``nn.TransformerEncoderLayer(norm_first=False,
    activation=gelu)``) and the level-k agent interaction block. 789,760 parameters at d = 256.
    """

    def __init__(self, d_model: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = MultiHeadAttention(d_model, heads, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, ff, dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """x (B, L, d), valid (B, L) bool -> (B, L, d). Padded tokens are computed but never attended to."""
        x = self.norm1(x + self.drop(self.attn(x, x, valid)))
        return self.norm2(x + self.ff(x))


class CrossAttentionBlock(nn.Module):
    """GameFormer's cross block: y = LN(attn(q, kv)) (no residual from the query), y = LN(y + FF(y)).

    Dropping the query residual is the release's choice: the decoded content is what the
    query finds in the scene, not the query itself. 789,760 parameters at d = 256.
    """

    def __init__(self, d_model: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = MultiHeadAttention(d_model, heads, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, ff, dropout)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, query: torch.Tensor, kv: torch.Tensor, kv_valid: torch.Tensor) -> torch.Tensor:
        """query (B, Lq, d), kv (B, Lk, d), kv_valid (B, Lk) or (B, Lq, Lk) bool -> (B, Lq, d)."""
        y = self.norm1(self.attn(query, kv, kv_valid))
        return self.norm2(y + self.ff(y))


def mlp(*widths: int, act: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """Linear layers of the given widths with ``act`` between them and none after the last."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        if i:
            layers.append(act())
        layers.append(nn.Linear(a, b))
    return nn.Sequential(*layers)
