"""Layers shared by the audio, style, fusion and DiT modules: attention, MLP, a pre-LN transformer block, the sinusoidal
positional encoding, and block-local attention windows."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sincos_1d(n: int, dim: int, device=None, dtype=torch.float32, offset: int = 0) -> torch.Tensor:
    """Fixed sinusoidal positional encoding (n, dim) for positions offset..offset+n-1."""
    pos = torch.arange(offset, offset + n, device=device, dtype=torch.float32)[:, None]
    freqs = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)
    pe = torch.zeros(n, dim, device=device)
    pe[:, 0::2] = torch.sin(pos * freqs)
    pe[:, 1::2] = torch.cos(pos * freqs)[:, : dim // 2]
    return pe.to(dtype)


class Attention(nn.Module):
    """Multi-head attention (self when kv is None) on batch-first tensors, via scaled_dot_product_attention."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        assert dim % heads == 0, f"dim {dim} not divisible by heads {heads}"
        self.heads, self.dropout, self.cross = heads, dropout, kv_dim is not None
        if self.cross:
            self.q = nn.Linear(dim, dim)
            self.kv = nn.Linear(kv_dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None):
        """x (B, N, D), kv (B, M, Dkv), mask (B, M) bool True = attend -> (B, N, D)."""
        b, n, d = x.shape
        if self.cross:
            q = self.q(x)
            k, v = self.kv(kv).chunk(2, dim=-1)
        else:
            q, k, v = self.qkv(x).chunk(3, dim=-1)
        q, k, v = (y.reshape(b, y.shape[1], self.heads, -1).transpose(1, 2) for y in (q, k, v))  # (B, h, *, d/h)
        attn_mask = None if mask is None else mask[:, None, None, :]
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    """Two-layer feed-forward network."""

    def __init__(self, dim: int, hidden: int, out: int | None = None, dropout: float = 0.0, approximate="none"):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, out or dim)
        self.act, self.drop = nn.GELU(approximate=approximate), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(self.act(self.fc1(x))))


class TransformerBlock(nn.Module):
    """Pre-LN transformer block (self-attention + MLP), the layout of ViT / AST."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, eps: float = 1e-6):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dropout=dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm1(x), mask=mask))
        return x + self.drop(self.mlp(self.norm2(x)))


def blocked(x: torch.Tensor, block: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Split (B, T, D) into non-overlapping blocks (B*nb, block, D) plus a validity mask, so attention is O(T)."""
    b, t, d = x.shape
    block = max(1, min(block, t))  # short inputs are one unpadded block
    nb = math.ceil(t / block)
    pad = nb * block - t
    xb = F.pad(x, (0, 0, 0, pad)).reshape(b * nb, block, d)
    valid = torch.arange(nb * block, device=x.device) < t
    return xb, valid.reshape(1, nb, block).expand(b, nb, block).reshape(b * nb, block), nb
