"""Multimodal cross-attention fusion (paper Sec. 3.3): audio A (B,T,Da) + style e (B,Ds) -> c (B,T,Dc).

1. concat [A_t, e] per frame -> linear -> self-attention transformer encoder (joint features);
2. cross-attention layers sharing context both ways: frame tokens attend to K style tokens, and the style
   tokens attend to the frame tokens; a last readout lets the frames see the final style tokens. The style tokens are a learned projection of e (not the style clip's
   sequence), so everything downstream depends on the sampled VAE embedding only: temperature and the
   classifier-free-guidance null embedding act on one vector, and style is encoded once per generation;
3. FFN to the conditioning size.
Sequences longer than `window` frames are processed in non-overlapping blocks of `window` frames (generation
runs window by window anyway), so attention cost is linear in T.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from gesture_core.models.layers import Attention, Mlp, TransformerBlock, blocked, sincos_1d


class CrossLayer(nn.Module):
    """One round of two-way context sharing: frames <- style tokens, style tokens <- frames, then FFNs."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.nq, self.nkv = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.a2s = Attention(dim, heads, kv_dim=dim, dropout=dropout)  # audio frames query style tokens
        self.ns, self.nx = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.s2a = Attention(dim, heads, kv_dim=dim, dropout=dropout)  # style tokens query audio frames
        self.n_fx, self.n_fs = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn_x, self.ffn_s = Mlp(dim, 4 * dim, dropout=dropout), Mlp(dim, 4 * dim, dropout=dropout)

    def forward(self, x, s, mask=None):
        """x (B, T, D) frames, s (B, K, D) style tokens, mask (B, T) valid frames."""
        x = x + self.a2s(self.nq(x), self.nkv(s))
        s = s + self.s2a(self.ns(s), self.nx(x), mask=mask)
        return x + self.ffn_x(self.n_fx(x)), s + self.ffn_s(self.n_fs(s))


class CrossAttentionFusion(nn.Module):
    """Concat -> self-attention encoder -> two-way cross-attention -> FFN to d_cond."""

    def __init__(self, d_audio, d_style, d_cond, hidden=256, self_layers=2, cross_layers=2, heads=4, tokens=4,
                 window=160, dropout=0.1):  # fmt: skip
        super().__init__()
        self.hidden, self.tokens, self.window = hidden, tokens, window
        self.in_proj = nn.Linear(d_audio + d_style, hidden)
        self.style_proj = nn.Linear(d_style, tokens * hidden)
        self.style_tok = nn.Parameter(torch.zeros(1, tokens, hidden))
        self.self_blocks = nn.ModuleList([TransformerBlock(hidden, heads, 4.0, dropout) for _ in range(self_layers)])
        self.cross_blocks = nn.ModuleList([CrossLayer(hidden, heads, dropout) for _ in range(cross_layers)])
        self.read_q, self.read_kv = nn.LayerNorm(hidden), nn.LayerNorm(hidden)
        self.readout = Attention(hidden, heads, kv_dim=hidden, dropout=dropout)  # frames read the final style tokens
        self.norm = nn.LayerNorm(hidden)
        self.out = Mlp(hidden, 2 * hidden, d_cond)
        self.initialize_weights()

    def initialize_weights(self):
        """Xavier linears; small random learned style-token offsets."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.style_tok, std=0.02)

    def forward(self, audio: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        """audio (B, T, Da), style (B, Ds) -> c (B, T, Dc)."""
        b, t, _ = audio.shape
        x = self.in_proj(torch.cat([audio, style[:, None].expand(b, t, -1)], dim=-1))  # (B, T, H)
        xb, valid, nb = blocked(x, self.window)  # (B*nb, W, H)
        xb = xb + sincos_1d(xb.shape[1], self.hidden, x.device, x.dtype)
        mask = None if bool(valid.all()) else valid
        s = self.style_proj(style).view(b, self.tokens, self.hidden) + self.style_tok  # (B, K, H)
        s = s.repeat_interleave(nb, dim=0)  # (B*nb, K, H), block-major like xb
        for blk in self.self_blocks:
            xb = blk(xb, mask=mask)
        for blk in self.cross_blocks:
            xb, s = blk(xb, s, mask=mask)
        xb = xb + self.readout(self.read_q(xb), self.read_kv(s))
        c = self.out(self.norm(xb))  # (B*nb, W, Dc)
        return c.reshape(b, -1, c.shape[-1])[:, :t]
