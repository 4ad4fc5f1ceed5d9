"""Gesture style encoder (paper Sec. 3.2): a VAE posterior q(z | style clip) from normalised ZeroEGGS features.

Conv1d layers (the second with stride 2, halving the tokens) -> attention-based feed-forward transformer
blocks -> masked mean pool -> mu, logvar -> e = mu + temperature * std * noise. Any clip length works; clips
longer than `block` tokens attend within blocks so the cost stays linear.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from gesture_core.models.layers import TransformerBlock, blocked, sincos_1d

INIT_LOGVAR = -4.0  # posterior std e^-2 = 0.14 at initialisation


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor, free_bits: float = 0.0) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over latent dims and averaged over the batch (scalar).

    free_bits > 0 (nats per dim, Kingma et al. 2016): each dim's batch-mean KL counts as at least that much,
    so a dim below it gets no gradient at all and the KL can only rein in a posterior that carries more.
    """
    per_dim = 0.5 * torch.mean(mu.pow(2) + logvar.exp() - 1.0 - logvar, dim=0)  # (d,)
    if free_bits > 0:
        per_dim = per_dim.clamp_min(free_bits)
    return per_dim.sum()


def reparameterize(mu, logvar, temperature: float = 1.0, generator: torch.Generator | None = None):
    """e = mu + temperature * exp(logvar / 2) * n, n ~ N(0, I); temperature 0 returns the mean."""
    noise = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    return mu + temperature * torch.exp(0.5 * logvar) * noise


class StyleEncoder(nn.Module):
    """(B, Ts, pose_dim) -> (e (B, d_style), mu, logvar)."""

    def __init__(
        self, pose_dim: int, d_style: int, hidden: int = 256, depth: int = 2, heads: int = 4, dropout=0.1, block=256
    ):
        super().__init__()
        self.hidden, self.block = hidden, block
        self.convs = nn.Sequential(
            nn.Conv1d(pose_dim, hidden, 3, padding=1),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Conv1d(hidden, hidden, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Dropout(dropout),
        )
        self.blocks = nn.ModuleList([TransformerBlock(hidden, heads, 4.0, dropout) for _ in range(depth)])
        self.norm = nn.LayerNorm(hidden)
        self.to_stats = nn.Linear(hidden, 2 * d_style)
        self.initialize_weights()

    def initialize_weights(self):
        """Xavier everywhere; small posterior head with logvar starting at INIT_LOGVAR.

        A prior-like start (std 1) drowns the clip's information in sampling noise, so the denoiser learns to
        ignore e before the encoder can learn anything (posterior collapse, measured: std 0.98 after 760
        steps); a narrow start lets e carry the clip from step 0 and the annealed KL widens it where useful.
        """
        for m in self.modules():
            if isinstance(m, nn.Linear | nn.Conv1d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.to_stats.weight, std=0.01)
        nn.init.constant_(self.to_stats.bias[self.to_stats.out_features // 2 :], INIT_LOGVAR)

    def forward(self, style: torch.Tensor, sample: bool = True, temperature: float = 1.0, generator=None):
        """style (B, Ts, P) normalised features; sample=False returns e = mu."""
        b = style.shape[0]
        x = self.convs(style.transpose(1, 2)).transpose(1, 2)  # (B, Ts', H)
        xb, valid, nb = blocked(x, self.block)  # (B*nb, block, H)
        xb = xb + sincos_1d(xb.shape[1], self.hidden, x.device, x.dtype)
        mask = None if bool(valid.all()) else valid
        for blk in self.blocks:
            xb = blk(xb, mask=mask)
        xb = self.norm(xb)
        w = valid.to(xb.dtype)[..., None]  # masked mean over the valid tokens of all blocks
        pooled = (xb * w).reshape(b, nb * xb.shape[1], -1).sum(1) / w.reshape(b, -1).sum(1, keepdim=True)
        mu, logvar = self.to_stats(pooled).chunk(2, dim=-1)
        logvar = logvar.clamp(-20.0, 10.0)
        e = reparameterize(mu, logvar, temperature, generator) if sample else mu
        return e, mu, logvar
