"""Diffusion Transformer over pose-feature sequences with adaLN-Zero conditioning (Peebles & Xie), plus the shared
attention / MLP / positional-encoding layers the other modules use.

Tokens are temporal patches of `patch` frames. Each token is conditioned on timestep embedding + the fusion
output c pooled over its patch, so the modulation is per token (B, N, H) rather than one vector per sample.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: LayerNorm output scaled and shifted by conditioning (all (B, N, H))."""
    return x * (1 + scale) + shift


def sincos_1d(n: int, dim: int, device=None, dtype=torch.float32, offset: int = 0) -> torch.Tensor:
    """Fixed sinusoidal positional encoding (n, dim) for positions offset..offset+n-1."""
    pos = torch.arange(offset, offset + n, device=device, dtype=torch.float32)[:, None]
    freqs = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)
    pe = torch.zeros(n, dim, device=device)
    pe[:, 0::2] = torch.sin(pos * freqs)
    pe[:, 1::2] = torch.cos(pos * freqs)[:, : dim // 2]
    return pe.to(dtype)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of (possibly fractional) timesteps t (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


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


_DCT_CACHE: dict = {}


def _group_means(x: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """Each row of x (n, ...) replaced by the mean of the rows in its group (groups (n,) integer labels)."""
    _, inv = torch.unique(groups, return_inverse=True)
    sums = torch.zeros((int(inv.max()) + 1, *x.shape[1:]), dtype=x.dtype).index_add_(0, inv, x)
    counts = torch.bincount(inv).to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
    return (sums / counts)[inv]


def dct_matrix(n: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Orthonormal DCT-II matrix (n, n): coef = D @ x along time, x = D.T @ coef."""
    key = (n, dtype, str(device))
    if key not in _DCT_CACHE:
        t = torch.arange(n, dtype=torch.float64)
        d = torch.cos(math.pi * (t[None] + 0.5) * t[:, None] / n) * math.sqrt(2.0 / n)
        d[0] /= math.sqrt(2.0)
        if len(_DCT_CACHE) > 16:
            _DCT_CACHE.clear()
        _DCT_CACHE[key] = d.to(device=device, dtype=dtype)
    return _DCT_CACHE[key]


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


# First DCT index (over psd_frames frames) of each band of the style prior's spectrum gains: octaves, so that
# tempo (where the power sits) and amplitude (how much there is) can both follow the style.
PRIOR_BANDS = (0, 1, 2, 4, 8, 16, 32, 64)
PRIOR_GAIN_BOUND = 4.0  # |log gain| <= 4: a style's power per band between 1/55 and 55 times the marginal
# The prior's linear output is multiplied by this, i.e. the head learns 10x faster than the rest under Adam: at
# the model's rate the gains moved 0.002 per step, measured, where a still style needs about -3
PRIOR_RATE = 10.0
# With prior_rank r: the factor U (k, r) per band is bounded to +-4 per entry; initial entries ~0.01 * PRIOR_RATE
PRIOR_FACTOR_BOUND = 4.0
PRIOR_FACTOR_INIT = 0.01
# speech_envelope: |log g| <= 2 (the prior's amplitude between 0.14 and 7.4 times its stationary value), and the
# per-frame log g is smoothed by a Gaussian of this many frames (sd) so the envelope cannot add jitter of its own
ENVELOPE_BOUND = 2.0
ENVELOPE_SMOOTH = 3.0
ENVELOPE_LEVELS = 5  # noise levels the Wiener filter is evaluated at (log g = -2, -1, 0, 1, 2)


class GestureDiT(nn.Module):
    """Denoiser over (B, T, pose_dim) with seed-frame channels; outputs eps or x0 (see ModelConfig.prediction).

    Input per frame: [x_t, seed * mask, mask] (2 P + 1), plus c_t through its own linear. A per-frame linear (`frame_dim`, a bottleneck that keeps
    the 1131-wide pose features cheap) is followed by patchify of `patch` frames into one token; the output
    mirrors it. T is padded to a multiple of `patch` and cropped back.

    With `latent_dim` k > 0 the frames are first projected onto a fixed basis (P, k) of the data's principal
    directions (`fit_basis`, stored as buffers in the checkpoint) and the output is mapped back through it, so
    the network reads and writes k coordinates that carry the motion instead of 1131 features of which most
    hardly vary (synthetic corpus: 160 of them hold 99% of the variance, 650 features vary by < 3% of their
    std); noise outside the subspace is dropped on the way in, and an x0 estimate always lies in the subspace.
    """

    def __init__(
        self,
        pose_dim: int,
        cond_dim: int,
        hidden: int = 256,
        depth: int = 4,
        heads: int = 4,
        patch: int = 4,
        frame_dim: int = 128,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        pos_embed: str = "sin",
        max_frames: int = 1024,
        latent_dim: int = 0,
        psd_frames: int = 160,
        output_floor: float = 0.0,
        style_dim: int = 0,
        band_prior: bool = False,
        prior_rank: int = 0,
        speech_envelope: bool = False,
    ):
        super().__init__()
        self.pose_dim, self.patch, self.hidden, self.pos_kind = pose_dim, patch, hidden, pos_embed
        self.max_tokens = math.ceil(max_frames / patch)
        self.latent_dim, self.output_floor = latent_dim, float(output_floor)
        if latent_dim:
            self.register_buffer("basis", torch.zeros(pose_dim, latent_dim))  # orthonormal columns once fitted
            self.register_buffer("basis_scale", torch.ones(()))  # coordinates / basis_scale ~ unit variance
            # variance of each direction's DCT-II coefficients over windows of psd_frames frames (k, psd_frames):
            # the temporal spectrum the built-in Wiener filter uses (flat = per-frame filter)
            self.register_buffer("basis_psd", torch.ones(latent_dim, psd_frames))
            if band_prior:  # per band of PRIOR_BANDS, the principal axes of the coefficients across directions
                self.register_buffer("band_rot", torch.eye(latent_dim).repeat(len(PRIOR_BANDS), 1, 1))
        self.band_prior = bool(band_prior and latent_dim)
        d_in = latent_dim or pose_dim
        self.frame_in = nn.Linear(2 * d_in + 1, frame_dim)
        self.cond_in = nn.Linear(cond_dim, frame_dim)  # c_t also enters each frame's token (see forward)
        self.x_embedder = nn.Linear(patch * frame_dim, hidden)
        self.t_embedder = TimestepEmbedder(hidden)
        self.c_embedder = nn.Sequential(nn.Linear(cond_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        if pos_embed == "learned":
            self.pos_embed = nn.Parameter(torch.zeros(1, self.max_tokens, hidden))
        elif pos_embed != "sin":
            raise ValueError(f"pos_embed must be 'sin' or 'learned', got {pos_embed!r}")
        self.blocks = nn.ModuleList([DiTBlock(hidden, heads, mlp_ratio, dropout) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden, patch * frame_dim)
        self.frame_out = nn.Linear(frame_dim, d_in)
        self.style_dim = style_dim
        if style_dim:  # style -> (mean, one log gain per band) per basis direction, see prior_terms()
            self.prior = nn.Linear(style_dim, latent_dim * (1 + len(PRIOR_BANDS)))
        self.prior_rank = int(prior_rank) if (style_dim and self.band_prior) else 0
        if self.prior_rank:  # style -> a low-rank correlation between each band's axes, see prior_terms()
            self.prior_factor = nn.Linear(style_dim, len(PRIOR_BANDS) * latent_dim * self.prior_rank)
        self.speech_envelope = bool(speech_envelope and latent_dim)
        if self.speech_envelope:  # c_t -> how much each direction moves at each frame, see prior_envelope()
            self.prior_envelope_head = nn.Linear(cond_dim, latent_dim)
        self.initialize_weights()

    @torch.no_grad()
    def fit_basis(self, frames: torch.Tensor, groups: list[slice] | None = None,
                  takes: torch.Tensor | None = None) -> float:
        """Fit the pose basis on normalised training motion; returns the share of variance it keeps.

        frames: (N, P) frames, or (n, W, P) windows with W = psd_frames, which also fit each direction's temporal
        spectrum (without windows it is flat). Directions are uncentred (the data are zero-mean by
        normalisation), and the sign of each is fixed so the fit is deterministic.

        groups: feature ranges that must not share a direction (the covariance between groups is dropped, so
        each direction lies in one group and the top directions are shared out by variance). Why: velocity
        features are rich in high frequencies that rotations do not have; in a joint direction the Wiener
        filter must keep those frequencies, and the noise it keeps lands in the rotations too (measured on
        the synthetic corpus, hand jerk of the Wiener estimate at t = 0: 5.4e4 with one joint PCA, 1.2e4
        with per-group directions, ground truth 5.1e3).

        band_prior: per band of PRIOR_BANDS the coefficients are rotated onto the principal axes of their covariance
        across directions, and the spectra are fitted on those axes. Why: the directions are uncorrelated frame by
        frame, not band by band, and a prior that draws them independently loses what holds joints together; on
        the synthetic corpus a Gaussian with independent directions and the fitted spectra moved the upper spine
        at 1.95 cm/s, the head at 5.7 and the feet at 1.3 (ground truth 0.36, 1.5, 0.11), band-rotated 0.35,
        1.6 and 0.63, and the generated motion had the first kind's numbers (1.9, 5.2, 1.6).

        takes: (n,) take index of each window; with band_prior the axes are then those of the coefficients' spread
        around their take's mean. Why: the style prior gives each take its mean posture, so the prior's spread is
        what the take itself varies, and the pooled axes of the window means mix the posture that differs between
        takes with the arm motion that differs within one; measured on the synthetic corpus with per-style
        variances on the lowest band's axes, the head's mean forward position in draws around the take's mean
        varied by 1.52 cm (sd) with pooled axes and 0.95 with within-take axes (ground truth's windows: 0.69).
        """
        if not self.latent_dim:
            raise ValueError("fit_basis needs latent_dim > 0")
        x = frames.double().reshape(-1, self.pose_dim)
        cov = x.T @ x / x.shape[0]
        if groups:
            keep = torch.zeros_like(cov, dtype=torch.bool)
            for g in groups:
                keep[g, g] = True
            cov = cov * keep
        evals, evecs = torch.linalg.eigh(cov)  # ascending
        top = evecs[:, -self.latent_dim :].flip(-1)
        top = top * torch.sign(top[top.abs().argmax(0), torch.arange(self.latent_dim)])
        kept = evals[-self.latent_dim :].flip(0).clamp_min(0)
        self.basis.copy_(top.to(self.basis.dtype))
        self.basis_scale.fill_(float(kept.mean().sqrt().clamp_min(1e-6)))
        n_psd = self.basis_psd.shape[1]
        if self.band_prior:
            self.band_rot.copy_(torch.eye(self.latent_dim, dtype=self.band_rot.dtype).expand_as(self.band_rot))
        if frames.dim() == 3 and frames.shape[1] == n_psd:
            z = frames.double() @ top  # (n, W, k), feature units
            coef = torch.einsum("jt,ntk->njk", dct_matrix(n_psd, torch.float64), z)
            if self.band_prior:
                spread = coef if takes is None else coef - _group_means(coef, takes)
                for b, lo, hi in self.band_ranges(n_psd):
                    c = spread[:, lo:hi].reshape(-1, self.latent_dim)
                    u = torch.linalg.eigh(c.T @ c / c.shape[0])[1].flip(-1)  # descending power
                    u = u * torch.sign(u[u.abs().argmax(0), torch.arange(self.latent_dim)])
                    self.band_rot[b].copy_(u.to(self.band_rot.dtype))
                    coef[:, lo:hi] = coef[:, lo:hi] @ u
            self.basis_psd.copy_(coef.pow(2).mean(0).T.clamp_min(1e-8).to(self.basis_psd.dtype))
        else:
            self.basis_psd.copy_(kept[:, None].expand_as(self.basis_psd).to(self.basis_psd.dtype))
        return float(kept.sum() / evals.clamp_min(0).sum().clamp_min(1e-12))

    def wiener(self, x_t: torch.Tensor, ab: torch.Tensor, style: torch.Tensor | None = None,
               cond: torch.Tensor | None = None, latent: bool = False) -> torch.Tensor:
        """Linear least-squares estimate of x0 (B, T, P) in the basis' span from x_t = sqrt(ab) x0 + sqrt(1-ab) eps
        (ab (B,)): each direction's DCT coefficients over the window are shrunk by sqrt(ab) S / (ab S + 1 - ab),
        S its fitted spectrum (orthonormal DCT: white noise stays white with variance 1 - ab); with band_prior the
        directions are each band's principal axes (fit_basis), orthonormal, so the noise stays white there too. So slow,
        large motion passes, and jitter the data never show is removed. Given a style (B, style_dim) and/or
        the per-frame condition (B, T, cond_dim), the prior is theirs (see `prior_terms`): the filter works on
        x0 - m around the prior's mean, with S scaled per band, and with prior_rank the axes of a band are
        correlated through the style's factor (the same estimate with the full covariance, solved in r x r).
        latent=True: x_t and the estimate are basis coordinates x @ basis (B, T, k) (see forward)."""
        n = x_t.shape[1]
        s = self.spectra(n, x_t.dtype)[None]  # (1, n, k)
        ab = ab.to(x_t.dtype).view(-1, 1, 1)
        mean, log_gain, factor = self.prior_terms(style, cond, n)
        s = s * log_gain.exp()
        z = (x_t if latent else x_t @ self.basis) - ab.sqrt() * mean
        back = (lambda y: y) if latent else (lambda y: y @ self.basis.T)  # noqa: E731
        env = self.prior_envelope(cond, n)
        if env is None:
            return back(self.dct_coefs(self.stationary_filter(self.dct_coefs(z), ab, 1 - ab, s, factor), inverse=True)
                        + mean)
        # with an envelope g (speech_envelope) the prior is x0 = mean + g * y, y stationary, so z / g = sqrt(ab) y plus
        # noise of variance (1 - ab) / g^2 that varies in time. Where g is steady over the filter's reach, the
        # stationary filter at that local noise level is the least-squares estimate: filter at ENVELOPE_LEVELS noise
        # levels and take, per frame and direction, the one of its own g (linear in log g between levels)
        levels = torch.linspace(-ENVELOPE_BOUND, ENVELOPE_BOUND, ENVELOPE_LEVELS, dtype=z.dtype, device=z.device)
        v = self.dct_coefs(z * torch.exp(-env))
        est = torch.cat([self.stationary_filter(v, ab, (1 - ab) * torch.exp(-2 * lv), s, factor) for lv in levels])
        ys = self.dct_coefs(est, inverse=True).view(ENVELOPE_LEVELS, *z.shape)  # one inverse for every level
        pos = ((env + ENVELOPE_BOUND) / (2 * ENVELOPE_BOUND) * (ENVELOPE_LEVELS - 1)).clamp(0, ENVELOPE_LEVELS - 1)
        lo = pos.floor().clamp(max=ENVELOPE_LEVELS - 2).long()
        frac = pos - lo
        y = (1 - frac) * ys.gather(0, lo[None])[0] + frac * ys.gather(0, lo[None] + 1)[0]
        return back(y * torch.exp(env) + mean)

    def stationary_filter(self, v, ab, noise, s, factor):
        """E[coefficients of y | v] for v = sqrt(ab) y + sqrt(noise) n in dct_coefs coordinates ((B, n, k)), y ~ the
        stationary prior of spectrum s (scaled, (B or 1, n, k)) and low-rank factor per band ((B, bands, k, r), or
        None); ab, noise (B, 1, 1)."""
        if factor is None:
            return ab.sqrt() * s / (ab * s + noise) * v
        # coefficients v = sqrt(ab) x + sqrt(noise) n with x ~ N(0, D^1/2 (I + U U^T) D^1/2), D = diag(s):
        # E[x | v] = sqrt(ab) D^1/2 (I + U U^T) A^-1 D^-1/2 v, A = L + ab U U^T, L = ab + noise / s (Woodbury).
        # U is shared by every coefficient of a band, so each band's products are plain batched matmuls
        s = s.clamp_min(1e-12)
        inv = 1.0 / (ab + noise / s)  # L^-1 (B, n, k)
        w0 = v / s.sqrt() * inv
        eye = torch.eye(self.prior_rank, dtype=v.dtype, device=v.device)
        out = []
        for b, lo, hi in self.band_ranges(v.shape[1]):
            u = factor[:, b]  # (B, k, r)
            uu = (u[..., :, None] * u[..., None, :]).flatten(-2)  # (B, k, r * r)
            g = eye + ab[..., None] * (inv[:, lo:hi] @ uu).unflatten(-1, (self.prior_rank,) * 2)  # (B, nb, r, r)
            sol = torch.linalg.solve(g, (w0[:, lo:hi] @ u)[..., None])[..., 0]  # (B, nb, r)
            w = w0[:, lo:hi] - ab * inv[:, lo:hi] * (sol @ u.transpose(-1, -2))
            out.append(w + (w @ u) @ u.transpose(-1, -2))
        return ab.sqrt() * s.sqrt() * torch.cat(out, 1)

    def prior_envelope(self, cond: torch.Tensor | None, n: int) -> torch.Tensor | None:
        """log g (B, n, k): how far each latent direction's prior amplitude is raised or lowered at each frame, linear in
        the per-frame condition c_t (B, n, cond_dim), bounded and smoothed over time; None without speech_envelope.
        Why: the stationary prior spreads the motion evenly over the window, in a silence as much as in speech; the
        envelope puts the prior's motion where the speech is and lets it rest where the speech stops, and its
        likelihood term teaches the audio path when that is (docs/design.md)."""
        if cond is None or not self.speech_envelope:
            return None
        h = PRIOR_RATE * self.prior_envelope_head(cond.to(self.prior_envelope_head.weight.dtype))  # (B, n, k)
        half = int(3 * ENVELOPE_SMOOTH)
        x = torch.arange(-half, half + 1, device=h.device, dtype=h.dtype)
        kernel = torch.exp(-0.5 * (x / ENVELOPE_SMOOTH) ** 2)
        kernel = (kernel / kernel.sum()).view(1, 1, -1)
        b, t, k = h.shape
        h = F.pad(h.transpose(1, 2).reshape(b * k, 1, t), (half, half), mode="replicate")
        h = F.conv1d(h, kernel).view(b, k, t).transpose(1, 2)
        return ENVELOPE_BOUND * torch.tanh(h / ENVELOPE_BOUND)

    def prior_terms(self, style: torch.Tensor | None, cond: torch.Tensor | None, n: int):
        """The Gaussian prior of x0's latent coordinates: (mean (B, 1 or n, k) in feature units, log spectrum gains
        (B or 1, n, k) for the DCT coefficients of n frames, factor (B, len(PRIOR_BANDS), k, r) or None: each band's,
        shared by its coefficients, coef_bands). Zero-initialised parts
        give the marginal prior.

        style (style_dim > 0): a mean posture and one gain per band of PRIOR_BANDS and direction (with band_prior:
        per axis of the band), linear in the style embedding, gains bounded to +-4 so one step cannot empty or
        flood the filter. With prior_rank r, also a factor U (k, r) per band: the coefficients' covariance on the
        band's axes is D^1/2 (I + U U^T) D^1/2 (D the scaled spectrum), a correlation between axes that follows
        the style. Why: with mirrored training data every band's axes are symmetric and antisymmetric left/right
        combinations, and per-axis gains cannot make one hand quiet and the other busy; that takes a covariance
        between the two kinds of axes whose sign is the example's dominant hand."""
        k = self.latent_dim
        mean = torch.zeros((), device=self.basis.device)
        log_gain = torch.zeros(1, n, k, device=self.basis.device)
        factor = None
        if style is not None and self.style_dim:
            b = style.shape[0]
            style = style.to(self.prior.weight.dtype)
            out = PRIOR_RATE * self.prior(style).view(b, 1 + len(PRIOR_BANDS), k)
            mean = out[:, :1] * self.basis_scale
            band = self.coef_bands(n, style.device)
            log_gain = (PRIOR_GAIN_BOUND * torch.tanh(out[:, 1:] / PRIOR_GAIN_BOUND))[:, band]
            if self.prior_rank:
                u = PRIOR_RATE * self.prior_factor(style).view(b, len(PRIOR_BANDS), k, self.prior_rank)
                factor = PRIOR_FACTOR_BOUND * torch.tanh(u / PRIOR_FACTOR_BOUND)
        return mean, log_gain, factor

    def prior_nll(self, x0: torch.Tensor, style: torch.Tensor | None, cond: torch.Tensor | None = None) -> torch.Tensor:
        """Gaussian negative log-likelihood per coefficient of x0's (B, T, P) latent DCT coefficients under the
        conditioned prior, minus the same under the marginal prior (0 at init, < 0 where it fits better).
        Training minimises it so the prior is a maximum-likelihood fit; the diffusion loss alone reaches the
        prior only where the filter's output matters and moved its gains by ~0.03 in 150 steps."""
        n = x0.shape[1]
        s = self.spectra(n, x0.dtype)[None].clamp_min(1e-8)  # float16 checkpoints store the smallest powers as 0
        z = x0 @ self.basis
        mean, log_gain, factor = self.prior_terms(style, cond, n)
        env = self.prior_envelope(cond, n)
        y = z - mean if env is None else (z - mean) * torch.exp(-env)  # with an envelope: x0 = mean + g * y
        coef, coef0 = self.dct_coefs(y), self.dct_coefs(z)
        fitted = coef.pow(2) / (s * log_gain.exp()) + log_gain
        nll = 0.5 * (fitted - coef0.pow(2) / s).mean() + (0.0 if env is None else env.mean())  # + log |dz/dy|
        if factor is None:
            return nll
        # covariance D^1/2 (I + U U^T) D^1/2: the quadratic form loses q^T U (I + U^T U)^-1 U^T q (q = D^-1/2 c),
        # the log-determinant gains log det(I + U^T U), per coefficient vector of k values
        q = coef / (s * log_gain.exp()).sqrt()
        eye = torch.eye(self.prior_rank, dtype=q.dtype, device=q.device)
        extra = q.new_zeros(())
        for b, lo, hi in self.band_ranges(n):
            u = factor[:, b]  # (B, k, r), one per band
            g = eye + u.transpose(-1, -2) @ u  # (B, r, r)
            uq = q[:, lo:hi] @ u  # (B, nb, r)
            corr = (uq * torch.linalg.solve(g[:, None], uq[..., None])[..., 0]).sum(-1)  # (B, nb)
            extra = extra + (torch.logdet(g)[:, None] - corr).sum()
        return nll + 0.5 * extra / (q.shape[0] * n * self.latent_dim)

    def output_filter(self, z: torch.Tensor) -> torch.Tensor:
        """Keep the network's latent output (B, T, k) out of the frequencies the data never show: each
        direction's DCT coefficients are scaled by S / (S + output_floor) (S its fitted spectrum, in the
        normalised feature units), so a DCT coefficient of the training windows with power well below the floor (e.g.
        10-30 Hz in a rotation) is removed, while whatever the motion really holds passes unchanged."""
        if not (self.latent_dim and self.output_floor > 0):
            return z
        s = self.spectra(z.shape[1], z.dtype)  # feature units; the ratio is the same for the scaled coordinates
        return self.spectral_gain(z, (s / (s + self.output_floor))[None])

    def spectra(self, n: int, dtype) -> torch.Tensor:
        """Fitted spectra (n, k) for windows of n frames: same physical frequencies, so coefficient j of n frames
        reads the fitted spectrum near j * W / n of W frames."""
        psd = self.basis_psd.to(dtype)
        if n != psd.shape[1]:
            psd = F.interpolate(psd[None], size=n, mode="linear", align_corners=True)[0]
        return psd.T

    def coef_bands(self, n: int, device=None) -> torch.Tensor:
        """(n,) band of PRIOR_BANDS of each DCT coefficient of n frames (coefficient j of n frames is the frequency of
        j * psd_frames / n of the fitted windows)."""
        j = torch.arange(n, device=device, dtype=torch.float64) * self.basis_psd.shape[1] / n
        edges = torch.tensor(PRIOR_BANDS, device=device, dtype=torch.float64)
        return torch.bucketize(j, edges, right=True) - 1

    def band_ranges(self, n: int) -> list[tuple[int, int, int]]:
        """(band, lo, hi) for each band that has coefficients among n frames: its contiguous coefficient range."""
        band = self.coef_bands(n).tolist()
        return [(b, band.index(b), len(band) - band[::-1].index(b)) for b in sorted(set(band))]

    def dct_coefs(self, z: torch.Tensor, inverse: bool = False) -> torch.Tensor:
        """DCT-II coefficients over time (B, n, k) of latent z (B, n, k), band-rotated with band_prior: the
        coordinates in which the prior's spectrum is diagonal. inverse=True maps such coefficients back to z."""
        d = dct_matrix(z.shape[1], z.dtype, z.device)
        if inverse and self.band_prior:
            z = torch.cat([z[:, lo:hi] @ self.band_rot[b].to(z.dtype).T for b, lo, hi in self.band_ranges(z.shape[1])], 1)
        if inverse:
            return torch.einsum("jt,bjk->btk", d, z)
        coef = torch.einsum("jt,btk->bjk", d, z)
        if not self.band_prior:
            return coef
        return torch.cat([coef[:, lo:hi] @ self.band_rot[b].to(z.dtype) for b, lo, hi in self.band_ranges(z.shape[1])], 1)

    def spectral_gain(self, z: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        """Scale each coefficient of dct_coefs(z) (z (B, n, k)) by gain (B or 1, n, k) and transform back."""
        return self.dct_coefs(gain * self.dct_coefs(z), inverse=True)

    def to_latent(self, x: torch.Tensor) -> torch.Tensor:
        """(…, P) normalised features -> (…, k) coordinates (identity without a basis)."""
        return x @ self.basis / self.basis_scale if self.latent_dim else x

    def from_latent(self, z: torch.Tensor) -> torch.Tensor:
        """(…, k) coordinates -> (…, P) features in the basis' span (identity without a basis)."""
        return (z * self.basis_scale) @ self.basis.T if self.latent_dim else z

    def initialize_weights(self):
        """Xavier linears; sincos learned pos; zero adaLN modulation and final layer (adaLN-Zero); the condition
        embedder's last layer is zero too, so c enters from nothing instead of as random modulation that
        training first has to suppress (measured with it random: the spread of c over samples fell 12x in
        250 steps while the timestep embedding grew 8x)."""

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
        if self.style_dim:
            nn.init.zeros_(self.prior.weight)
        if self.prior_rank:  # small, not zero: the likelihood is quadratic in the factor, so 0 is a saddle
            nn.init.normal_(self.prior_factor.weight, std=PRIOR_FACTOR_INIT / math.sqrt(self.style_dim))
            nn.init.zeros_(self.prior_factor.bias)
        if self.speech_envelope:  # zero: the stationary prior
            nn.init.zeros_(self.prior_envelope_head.weight)
            nn.init.zeros_(self.prior_envelope_head.bias)

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        c: torch.Tensor,
        seed: torch.Tensor | None = None,
        seed_mask: torch.Tensor | None = None,
        latent: bool = False,
    ) -> torch.Tensor:
        """x_t (B,T,P), t (B,), c (B,T,Dc), seed (B,T,P), seed_mask (B,T,1) -> eps_hat or x0_hat (B,T,P).

        latent=True (models with a basis): x_t, seed and the output are basis coordinates x @ basis (B, T, k)
        instead. The network reads and writes only those, so sampling can run in them: the features outside the
        basis' span are noise the network discards, and every x0 estimate lies in the span."""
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
        # c_t is added to the frame's input as well as modulating every block (adaLN-Zero): through modulation
        # alone its gradient is a product of zero-initialised layers and, measured, the conditioning had no
        # effect at all after 250 CPU steps; in the token it reaches the output at first order from the start.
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
