"""The spectral prior and its Wiener filter (gesture_core.models.prior) on small cases solved directly."""

from __future__ import annotations

import torch

from gesture_core.models.prior import PRIOR_BANDS, SpectralPrior, dct_matrix


def _prior(k=3, pose_dim=5, n=8, style_dim=0, seed=0) -> SpectralPrior:
    """A band prior on n-frame windows with a random orthonormal basis, spectra and band axes."""
    g = torch.Generator().manual_seed(seed)
    p = SpectralPrior(pose_dim, latent_dim=k, psd_frames=n, band_prior=True, style_dim=style_dim)
    with torch.no_grad():
        p.basis.copy_(torch.linalg.qr(torch.randn(pose_dim, k, generator=g, dtype=torch.float64))[0].float())
        p.basis_psd.copy_(torch.rand(k, n, generator=g) * 2 + 0.05)
        for b in range(len(PRIOR_BANDS)):
            p.band_rot[b].copy_(torch.linalg.qr(torch.randn(k, k, generator=g, dtype=torch.float64))[0].float())
    return p


def _covariance(p: SpectralPrior, n: int) -> torch.Tensor:
    """Covariance (n k, n k) of the latent window z (n, k), flattened frame-major, under the (unconditioned) prior:
    coefficient j of the DCT is R_b diag(S_j) R_b^T across directions (R_b its band's axes), independent over j."""
    d = dct_matrix(n, torch.float64)
    s = p.spectra(n, torch.float64)  # (n, k)
    band = p.coef_bands(n).tolist()
    cov = torch.zeros(n * p.latent_dim, n * p.latent_dim, dtype=torch.float64)
    for j in range(n):
        r = p.band_rot[band[j]].double()
        cov += torch.kron(torch.outer(d[j], d[j]), r @ torch.diag(s[j]) @ r.T)
    return cov


def test_the_filter_is_the_least_squares_estimate_a_covariance_solve_gives():
    """wiener(x_t, ab) = E[x0 | x_t] for Gaussian x0 with the prior's covariance: sqrt(ab) C (ab C + (1 - ab) I)^-1 y,
    y the latent coordinates of x_t, at light and heavy noise."""
    n, k = 8, 3
    p = _prior(k=k, n=n)
    cov = _covariance(p, n)
    g = torch.Generator().manual_seed(1)
    x_t = torch.randn(2, n, p.pose_dim, generator=g)
    ab = torch.tensor([0.9, 0.05])
    got = p.wiener(x_t, ab) @ p.basis  # (2, n, k)
    for i in range(2):
        a = float(ab[i])
        y = (x_t[i] @ p.basis).double().reshape(-1)
        want = a**0.5 * cov @ torch.linalg.solve(a * cov + (1 - a) * torch.eye(n * k, dtype=torch.float64), y)
        torch.testing.assert_close(got[i].double().reshape(-1), want, atol=1e-5, rtol=1e-4)


def test_the_prior_likelihood_prefers_data_drawn_from_it_to_data_paired_with_another_style():
    """Two styles whose per-band gains are opposite (one slow, one fast): windows drawn from one style's prior have a
    lower prior_nll with that style than with the other, and lower than under the marginal prior (nll < 0)."""
    n, k = 64, 3
    p = _prior(k=k, pose_dim=6, n=n, style_dim=2, seed=2)
    n_bands = len(PRIOR_BANDS)
    with torch.no_grad():
        w = p.prior.weight.view(1 + n_bands, k, 2)
        ramp = torch.linspace(1.0, -1.0, n_bands)[:, None]  # log-gain slope over the bands
        w[1:, :, 0] = 0.2 * ramp  # style (1, 0): slow motion, (0, 1): fast motion
        w[1:, :, 1] = -0.2 * ramp
    styles = torch.eye(2)
    g = torch.Generator().manual_seed(3)

    def draw(style: torch.Tensor, count: int) -> torch.Tensor:
        _, log_gain, _ = p.prior_terms(style.expand(count, -1), None, n)
        q = torch.randn(count, n, k, generator=g) * (p.spectra(n, torch.float32)[None] * log_gain.exp()).sqrt()
        return p.dct_coefs(q, inverse=True) @ p.basis.T  # (count, n, pose_dim)

    with torch.no_grad():
        for i in range(2):
            x0 = draw(styles[i], 200)
            own = float(p.prior_nll(x0, styles[i].expand(200, -1)))
            other = float(p.prior_nll(x0, styles[1 - i].expand(200, -1)))
            assert own < -0.1 and other > own + 0.5, (i, own, other)


def test_envelope_smoothing_matrix_is_the_replicate_padded_gaussian():
    """smoothing_matrix(n, sd) @ h equals a Gaussian convolution (3 sd each side) over h's frames with the end frames
    repeated beyond the ends, the smoothing the envelope was trained with."""
    import torch.nn.functional as F

    from gesture_core.models.prior import smoothing_matrix

    g = torch.Generator().manual_seed(4)
    for n, sd in ((160, 3.0), (7, 3.0), (50, 1.5)):
        h = torch.randn(2, n, 5, generator=g, dtype=torch.float64)
        half = int(3 * sd)
        taps = torch.arange(-half, half + 1, dtype=torch.float64)
        kernel = torch.exp(-0.5 * (taps / sd) ** 2)
        kernel = (kernel / kernel.sum()).view(1, 1, -1)
        flat = F.pad(h.transpose(1, 2).reshape(10, 1, n), (half, half), mode="replicate")
        want = F.conv1d(flat, kernel).view(2, 5, n).transpose(1, 2)
        torch.testing.assert_close(smoothing_matrix(n, sd, torch.float64) @ h, want)


def test_envelope_estimate_interpolates_the_filter_at_the_bracketing_noise_levels():
    """With a speech envelope g the estimate is, per frame and direction, the stationary filter at noise
    (1 - ab) / g'^2 for the two levels g' bracketing g, interpolated linearly in log g: written out here level by
    level against wiener, which filters only the levels some frame reads and all of them in one batch."""
    from gesture_core.models.prior import ENVELOPE_BOUND, ENVELOPE_LEVELS

    n, k, cond_dim = 24, 4, 6
    g = torch.Generator().manual_seed(5)
    p = SpectralPrior(7, latent_dim=k, psd_frames=n, band_prior=True, style_dim=3, prior_rank=2, cond_dim=cond_dim,
                      speech_envelope=True)
    with torch.no_grad():
        p.basis.copy_(torch.linalg.qr(torch.randn(7, k, generator=g, dtype=torch.float64))[0].float())
        p.basis_psd.copy_(torch.rand(k, n, generator=g) * 2 + 0.05)
        for b in range(len(PRIOR_BANDS)):
            p.band_rot[b].copy_(torch.linalg.qr(torch.randn(k, k, generator=g, dtype=torch.float64))[0].float())
        for lin in (p.prior, p.prior_factor, p.prior_envelope_head):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.1)
    style = torch.randn(3, 3, generator=g)
    x_t = torch.randn(3, n, 7, generator=g)
    ab = torch.tensor([0.9, 0.3, 0.01])
    for scale in (3.0, 0.05):  # envelopes over every level, and over one pair only
        cond = torch.randn(3, n, cond_dim, generator=g) * scale
        with torch.no_grad():
            got = p.wiener(x_t, ab, style, cond)
            mean, log_gain, factor = p.prior_terms(style, cond, n)
            s = p.spectra(n, x_t.dtype)[None] * log_gain.exp()
            env = p.prior_envelope(cond, n)
            a = ab.view(-1, 1, 1)
            v = p.dct_coefs((x_t @ p.basis - a.sqrt() * mean) * torch.exp(-env))
            ys = [p.dct_coefs(p.stationary_filter(v, a, ((1 - a) * torch.exp(-2 * lv))[None], s, factor)[0],
                              inverse=True) for lv in torch.linspace(-ENVELOPE_BOUND, ENVELOPE_BOUND, ENVELOPE_LEVELS)]
            pos = (env + ENVELOPE_BOUND) / (2 * ENVELOPE_BOUND) * (ENVELOPE_LEVELS - 1)
            y = torch.zeros_like(env)
            for i, yl in enumerate(ys):
                y += torch.clamp(1 - (pos - i).abs(), min=0) * yl  # hat weights: linear between neighbours
            want = (y * torch.exp(env) + mean) @ p.basis.T
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
