"""Diffusion Transformer over pose-feature sequences with adaLN-Zero conditioning (Peebles & Xie).

Tokens are temporal patches of `patch` frames. Each token is conditioned on timestep embedding + the fusion
output c pooled over its patch, so the modulation is per token (B, N, H) rather than one vector per sample.
The pose basis, its spectral prior and the Wiener filter are models.prior.SpectralPrior, which this class extends.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from gesture_core.models.layers import Attention, Mlp, sincos_1d
from gesture_core.models.prior import SpectralPrior


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: LayerNorm output scaled and shifted by conditioning (all (B, N, H))."""
    return x * (1 + scale) + shift


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of (possibly fractional) timesteps t (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class TimestepEmbedder(nn.Module):
    """Sinusoidal timestep features -> MLP -> hidden."""

    def __init__(self, hidden: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(t, self.freq_dim))


class DiTBlock(nn.Module):
    """Transformer block whose LayerNorms are modulated (shift, scale) and residuals gated by the condition."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden, heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio), dropout=dropout, approximate="tanh")
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x, cond (B, N, H) -> (B, N, H); identity while adaLN_modulation is zero (gates = 0)."""
        sh1, sc1, g1, sh2, sc2, g2 = self.adaLN_modulation(cond).chunk(6, dim=-1)
        x = x + g1 * self.attn(modulate(self.norm1(x), sh1, sc1))
        return x + g2 * self.mlp(modulate(self.norm2(x), sh2, sc2))


class FinalLayer(nn.Module):
    """adaLN-modulated LayerNorm + linear back to patch features; zero-initialised so eps_hat starts at 0."""

    def __init__(self, hidden: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden, out)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(cond).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


class GestureDiT(SpectralPrior):
    """Denoiser over (B, T, pose_dim) with seed-frame channels; outputs eps or x0 (see ModelConfig.prediction).

    Per frame [x_t, seed * mask, mask] and c_t go through a `frame_dim` linear, `patch` frames make a token, and the
    output mirrors it. With latent_dim > 0 the network reads and writes the pose basis' coordinates (SpectralPrior).
    """

    def __init__(self, *, pose_dim: int, cond_dim: int, hidden: int = 256, depth: int = 4, heads: int = 4,
                 patch: int = 4, frame_dim: int = 128, mlp_ratio: float = 4.0, dropout: float = 0.0,
                 pos_embed: str = "sin", max_frames: int = 1024, latent_dim: int = 0, psd_frames: int = 160,
                 output_floor: float = 0.0, style_dim: int = 0, band_prior: bool = False, prior_rank: int = 0,
                 speech_envelope: bool = False):
        super().__init__(pose_dim, latent_dim, psd_frames, output_floor, band_prior, style_dim, prior_rank, cond_dim,
                         speech_envelope)
        if pos_embed not in ("sin", "learned"):
            raise ValueError(f"pos_embed must be 'sin' or 'learned', got {pos_embed!r}")
        self.patch, self.hidden, self.pos_kind = patch, hidden, pos_embed
        self.max_tokens = math.ceil(max_frames / patch)
        d_in = latent_dim or pose_dim
        self.frame_in = nn.Linear(2 * d_in + 1, frame_dim)
        self.cond_in = nn.Linear(cond_dim, frame_dim)  # c_t also enters each frame's token (see forward)
        self.x_embedder = nn.Linear(patch * frame_dim, hidden)
        self.t_embedder = TimestepEmbedder(hidden)
        self.c_embedder = nn.Sequential(nn.Linear(cond_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        if pos_embed == "learned":
            self.pos_embed = nn.Parameter(torch.zeros(1, self.max_tokens, hidden))
        self.blocks = nn.ModuleList([DiTBlock(hidden, heads, mlp_ratio, dropout) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden, patch * frame_dim)
        self.frame_out = nn.Linear(frame_dim, d_in)
        self.initialize_weights()

    def initialize_weights(self):
        """Xavier linears; zero adaLN modulation, final layer and condition embedder output (adaLN-Zero: c enters
        from nothing rather than as random modulation); the prior at its marginal (SpectralPrior.initialize_prior)."""

        def _basic(m):
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

        self.apply(_basic)
        if self.pos_kind == "learned":
            self.pos_embed.data.copy_(sincos_1d(self.max_tokens, self.hidden)[None])
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.adaLN_modulation[-1].weight)
            nn.init.zeros_(blk.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.linear.weight)
        nn.init.zeros_(self.final_layer.linear.bias)
        nn.init.zeros_(self.c_embedder[-1].weight)
        self.initialize_prior()

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        c: torch.Tensor,
        seed: torch.Tensor | None = None,
        seed_mask: torch.Tensor | None = None,
        latent: bool = False,
    ) -> torch.Tensor:
        """x_t (B,T,P), t (B,), c (B,T,Dc), seed (B,T,P), seed_mask (B,T,1) -> eps_hat or x0_hat (B,T,P); latent=True:
        x_t, seed and the output are basis coordinates x @ basis (B, T, k), so sampling can run in them."""
        b, n_frames, _ = x_t.shape
        p = self.patch
        if latent and not self.latent_dim:
            raise ValueError("latent=True needs a model with a pose basis (latent_dim > 0)")
        lat = (lambda v: v / self.basis_scale) if latent else self.to_latent  # noqa: E731
        if seed is None or seed_mask is None:
            seed_mask = x_t.new_zeros(b, n_frames, 1)
            z_seed = x_t.new_zeros(b, n_frames, self.latent_dim or self.pose_dim)
        else:
            seed_mask = seed_mask.to(x_t.dtype)
            z_seed = lat(seed * seed_mask)
        h = torch.cat([lat(x_t), z_seed, seed_mask], dim=-1)  # (B, T, 2k+1)
        pad = (-n_frames) % p
        # c_t also enters each frame's token: through the adaLN-Zero modulation alone its gradient starts as a
        # product of zero-initialised layers, in the token it reaches the output at first order from the start
        h = F.pad(self.frame_in(h) + self.cond_in(c), (0, 0, 0, pad))  # (B, T', F)
        c = F.pad(c, (0, 0, 0, pad), mode="replicate") if pad else c
        n = h.shape[1] // p
        if self.pos_kind == "learned" and n > self.max_tokens:
            raise ValueError(f"{n_frames} frames exceed the model's max_frames ({self.max_tokens * p})")
        x = self.x_embedder(h.reshape(b, n, -1))  # (B, N, H)
        x = x + (self.pos_embed[:, :n] if self.pos_kind == "learned" else sincos_1d(n, self.hidden, x.device, x.dtype))
        cond = self.t_embedder(t)[:, None] + self.c_embedder(c.reshape(b, n, p, -1).mean(2))  # (B, N, H)
        for blk in self.blocks:
            x = blk(x, cond)
        x = self.final_layer(x, cond).reshape(b, n * p, -1)  # (B, T', F)
        out = self.output_filter(self.frame_out(x)[:, :n_frames])
        return out * self.basis_scale if latent else self.from_latent(out)
