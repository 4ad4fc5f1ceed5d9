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
