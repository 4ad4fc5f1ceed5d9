"""The spectral prior of the pose basis and the Wiener filter built on it (ModelConfig.prediction "x0_wiener").

A fixed basis of the data's principal directions (`fit_basis`) carries the motion in latent_dim coordinates; each
direction's DCT spectrum over a window, fitted with it, makes a Gaussian prior of x0, and `wiener` is the linear
least-squares estimate of x0 from x_t under it. The prior can follow the style (a mean posture, per-band gains
and a low-rank correlation between axes) and the speech in time (an amplitude envelope); `prior_nll` is its
likelihood, which training minimises. GestureDiT inherits this module so the checkpoint's tensor names stay flat.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

_MATRICES: dict = {}


def _group_means(x: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
    """Each row of x (n, ...) replaced by the mean of the rows in its group (groups (n,) integer labels)."""
    _, inv = torch.unique(groups, return_inverse=True)
    sums = torch.zeros((int(inv.max()) + 1, *x.shape[1:]), dtype=x.dtype).index_add_(0, inv, x)
    counts = torch.bincount(inv).to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
    return (sums / counts)[inv]


def dct_matrix(n: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Orthonormal DCT-II matrix (n, n): coef = D @ x along time, x = D.T @ coef."""
    key = (n, dtype, str(device))
    if key not in _MATRICES:
        t = torch.arange(n, dtype=torch.float64)
        d = torch.cos(math.pi * (t[None] + 0.5) * t[:, None] / n) * math.sqrt(2.0 / n)
        d[0] /= math.sqrt(2.0)
        if len(_MATRICES) > 16:
            _MATRICES.clear()
        _MATRICES[key] = d.to(device=device, dtype=dtype)
    return _MATRICES[key]


def smoothing_matrix(n: int, sd: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """(n, n) Gaussian smoothing over time (sd frames, cut at 3 sd, edges replicated): G @ h smooths h (B, n, k)
    along its frames; one matmul is several times faster than a convolution over B * k channels."""
    key = ("smooth", n, sd, dtype, str(device))
    if key not in _MATRICES:
        half = int(3 * sd)
        taps = torch.arange(-half, half + 1, dtype=torch.float64)
        kernel = torch.exp(-0.5 * (taps / sd) ** 2)
        kernel = kernel / kernel.sum()
        rows = torch.arange(n)[:, None].expand(n, len(taps))
        cols = (rows + taps.long()[None]).clamp(0, n - 1)  # replicate padding: taps past an end read the end frame
        g = torch.zeros(n, n, dtype=torch.float64).index_put_((rows, cols), kernel.expand(n, -1), accumulate=True)
        if len(_MATRICES) > 16:
            _MATRICES.clear()
        _MATRICES[key] = g.to(device=device, dtype=dtype)
    return _MATRICES[key]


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


class SpectralPrior(nn.Module):
    """Pose basis, its spectra, and the conditioned Gaussian prior of x0 in it; the identity without a basis."""

    def __init__(self, pose_dim: int, latent_dim: int = 0, psd_frames: int = 160, output_floor: float = 0.0,
                 band_prior: bool = False, style_dim: int = 0, prior_rank: int = 0, cond_dim: int = 0,
                 speech_envelope: bool = False):
        super().__init__()
        self.pose_dim, self.latent_dim, self.output_floor = pose_dim, latent_dim, float(output_floor)
        if latent_dim:
            self.register_buffer("basis", torch.zeros(pose_dim, latent_dim))  # orthonormal columns once fitted
            self.register_buffer("basis_scale", torch.ones(()))  # coordinates / basis_scale ~ unit variance
            # variance of each direction's DCT-II coefficients over windows of psd_frames frames (k, psd_frames)
            self.register_buffer("basis_psd", torch.ones(latent_dim, psd_frames))
            if band_prior:  # per band of PRIOR_BANDS, the principal axes of the coefficients across directions
                rot = torch.zeros(len(PRIOR_BANDS), latent_dim, latent_dim)
                rot.diagonal(dim1=-2, dim2=-1).fill_(1.0)  # identity per band (torch.eye is slow on the meta device)
                self.register_buffer("band_rot", rot)
        self.band_prior = bool(band_prior and latent_dim)
        self.style_dim = style_dim
        if style_dim:  # style -> (mean, one log gain per band) per basis direction, see prior_terms()
            self.prior = nn.Linear(style_dim, latent_dim * (1 + len(PRIOR_BANDS)))
        self.prior_rank = int(prior_rank) if (style_dim and self.band_prior) else 0
        if self.prior_rank:  # style -> a low-rank correlation between each band's axes, see prior_terms()
            self.prior_factor = nn.Linear(style_dim, len(PRIOR_BANDS) * latent_dim * self.prior_rank)
        self.speech_envelope = bool(speech_envelope and latent_dim)
        if self.speech_envelope:  # c_t -> how much each direction moves at each frame, see prior_envelope()
            self.prior_envelope_head = nn.Linear(cond_dim, latent_dim)
        self.initialize_prior()

    def initialize_prior(self):
        """The marginal prior: zero style and envelope heads; the factor small, not zero (the likelihood is quadratic
        in it, so 0 is a saddle)."""
        if self.style_dim:
            nn.init.zeros_(self.prior.weight)
            nn.init.zeros_(self.prior.bias)
        if self.prior_rank:
            nn.init.normal_(self.prior_factor.weight, std=PRIOR_FACTOR_INIT / math.sqrt(self.style_dim))
            nn.init.zeros_(self.prior_factor.bias)
        if self.speech_envelope:
            nn.init.zeros_(self.prior_envelope_head.weight)
            nn.init.zeros_(self.prior_envelope_head.bias)

    @torch.no_grad()
    def fit_basis(self, frames: torch.Tensor, groups: list[slice] | None = None,
                  takes: torch.Tensor | None = None) -> float:
        """Fit the pose basis on normalised training motion; returns the share of variance it keeps.

        frames: (N, P) frames, or (n, W, P) windows with W = psd_frames, which also fit each direction's temporal
        spectrum (without windows it is flat). Directions are uncentred (the data are zero-mean by
        normalisation), and the sign of each is fixed so the fit is deterministic.

        groups: feature ranges that must not share a direction (the covariance between groups is dropped), so that
        the Wiener filter keeps the velocities' high frequencies out of the rotations. band_prior: per band of
        PRIOR_BANDS the coefficients are rotated onto the principal axes of their covariance across directions, so
        the prior keeps what holds joints together. takes: (n,) take index of each window; with band_prior the axes
        are then those of the coefficients' spread around their take's mean (the spread the style prior leaves).
        Measurements behind each choice: docs/design.md, "The denoiser predicts x0 through a fixed pose basis" and
        "The prior keeps the covariance between pose directions per band".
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
            est = self.stationary_filter(self.dct_coefs(z), ab, (1 - ab)[None], s, factor)[0]
            return back(self.dct_coefs(est, inverse=True) + mean)
        # with an envelope g (speech_envelope) the prior is x0 = mean + g * y, y stationary, so z / g = sqrt(ab) y plus
        # noise of variance (1 - ab) / g^2 that varies in time. Where g is steady over the filter's reach, the
        # stationary filter at that local noise level is the least-squares estimate: filter at ENVELOPE_LEVELS noise
        # levels and take, per frame and direction, the one of its own g (linear in log g between levels)
        pos = ((env + ENVELOPE_BOUND) / (2 * ENVELOPE_BOUND) * (ENVELOPE_LEVELS - 1)).clamp(0, ENVELOPE_LEVELS - 1)
        lo = pos.floor().clamp(max=ENVELOPE_LEVELS - 2).long()
        frac = pos - lo
        first, last = int(lo.min()), int(lo.max()) + 1  # only the levels some frame reads are filtered
        levels = torch.linspace(-ENVELOPE_BOUND, ENVELOPE_BOUND, ENVELOPE_LEVELS, dtype=z.dtype, device=z.device)
        noise = (1 - ab) * torch.exp(-2 * levels[first : last + 1]).view(-1, 1, 1, 1)  # (levels, B, 1, 1)
        est = self.stationary_filter(self.dct_coefs(z * torch.exp(-env)), ab, noise, s, factor)  # (levels, B, n, k)
        ys = self.dct_coefs(est.flatten(0, 1), inverse=True).view(est.shape)  # one inverse for every level
        lo = (lo - first)[None]
        y = (1 - frac) * ys.gather(0, lo)[0] + frac * ys.gather(0, lo + 1)[0]
        return back(y * torch.exp(env) + mean)

    def stationary_filter(self, v, ab, noise, s, factor):
        """E[coefficients of y | v] for v = sqrt(ab) y + sqrt(noise) n in dct_coefs coordinates ((B, n, k)), y ~ the
        stationary prior of spectrum s (scaled, (B or 1, n, k)) and low-rank factor per band ((B, bands, k, r), or
        None); ab (B, 1, 1), noise (levels, B, 1, 1): one estimate per noise level, (levels, B, n, k)."""
        if factor is None:
            return ab.sqrt() * s / (ab * s + noise) * v
        # coefficients v = sqrt(ab) x + sqrt(noise) n with x ~ N(0, D^1/2 (I + U U^T) D^1/2), D = diag(s):
        # E[x | v] = sqrt(ab) D^1/2 (I + U U^T) A^-1 D^-1/2 v, A = L + ab U U^T, L = ab + noise / s (Woodbury).
        # U is shared by every coefficient of a band, so each band's products are plain batched matmuls; what does
        # not depend on the noise level is computed once for all levels
        s = s.clamp_min(1e-12).expand_as(v)
        root = s.sqrt()
        signal, scale = ab * s, ab.sqrt() * root
        v_root = v * root
        eye = torch.eye(self.prior_rank, dtype=v.dtype, device=v.device)
        bands = []
        for b, lo, hi in self.band_ranges(v.shape[1]):
            u = factor[:, b]  # (B, k, r)
            bands.append((lo, hi, u, u.transpose(-1, -2), (u[..., :, None] * u[..., None, :]).flatten(-2)))
        out = []
        for nl in noise:
            a = signal + nl
            inv = s / a  # L^-1 (B, n, k)
            w0 = v_root / a  # L^-1 D^-1/2 v
            level = []
            for lo, hi, u, ut, uu in bands:
                g = eye + ab[..., None] * (inv[:, lo:hi] @ uu).unflatten(-1, (self.prior_rank,) * 2)  # (B, nb, r, r)
                sol = torch.linalg.solve(g, (w0[:, lo:hi] @ u)[..., None])[..., 0]  # (B, nb, r)
                w = torch.addcmul(w0[:, lo:hi], ab * inv[:, lo:hi], sol @ ut, value=-1)
                level.append(torch.baddbmm(w, w @ u, ut))
            out.append(torch.cat(level, 1) * scale)
        return torch.stack(out)

    def prior_envelope(self, cond: torch.Tensor | None, n: int) -> torch.Tensor | None:
        """log g (B, n, k): how far each latent direction's prior amplitude is raised or lowered at each frame, linear in
        the per-frame condition c_t (B, n, cond_dim), bounded and smoothed over time; None without speech_envelope.
        Why: the stationary prior spreads the motion evenly over the window, in a silence as much as in speech; the
        envelope puts the prior's motion where the speech is and lets it rest where the speech stops, and its
        likelihood term teaches the audio path when that is (docs/design.md)."""
        if cond is None or not self.speech_envelope:
            return None
        h = PRIOR_RATE * self.prior_envelope_head(cond.to(self.prior_envelope_head.weight.dtype))  # (B, n, k)
        h = smoothing_matrix(n, ENVELOPE_SMOOTH, h.dtype, h.device) @ h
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
        if not inverse:
            z = d @ z
        if self.band_prior:  # each band's coefficients onto (or back from) its principal axes
            rot = [(self.band_rot[b].to(z.dtype), lo, hi) for b, lo, hi in self.band_ranges(z.shape[1])]
            z = torch.cat([z[:, lo:hi] @ (r.T if inverse else r) for r, lo, hi in rot], 1)
        return d.T @ z if inverse else z

    def spectral_gain(self, z: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        """Scale each coefficient of dct_coefs(z) (z (B, n, k)) by gain (B or 1, n, k) and transform back."""
        return self.dct_coefs(gain * self.dct_coefs(z), inverse=True)

    def to_latent(self, x: torch.Tensor) -> torch.Tensor:
        """(…, P) normalised features -> (…, k) coordinates (identity without a basis)."""
        return x @ self.basis / self.basis_scale if self.latent_dim else x

    def from_latent(self, z: torch.Tensor) -> torch.Tensor:
        """(…, k) coordinates -> (…, P) features in the basis' span (identity without a basis)."""
        return (z * self.basis_scale) @ self.basis.T if self.latent_dim else z
