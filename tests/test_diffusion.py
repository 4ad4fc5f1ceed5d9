"""GaussianDiffusion: schedule, forward process eq. (2), and that every sampler fed the true noise recovers x0."""

from __future__ import annotations

import math

import pytest
import torch

from gesture_core.diffusion import GaussianDiffusion, guidance, make_betas
from gesture_core.errors import Cancelled, ConfigError


def test_linear_schedule_matches_paper():
    d = GaussianDiffusion()
    assert d.steps == 1000
    assert d.betas[0].item() == pytest.approx(1e-4) and d.betas[-1].item() == pytest.approx(0.1)
    assert torch.allclose(d.alphas_cumprod, torch.cumprod(1 - d.betas, 0))
    assert d.alphas_cumprod.dtype == torch.float64 and d.alphas_cumprod[-1] > 0  # float64 keeps ~e^-50


def test_cosine_schedule_and_bad_names():
    b = make_betas(100, "cosine")
    assert b.shape == (100,) and (b > 0).all() and (b <= 0.999).all()
    assert torch.all(torch.diff(torch.cumprod(1 - b, 0)) < 0)
    with pytest.raises(ConfigError, match="schedule"):
        make_betas(10, "quadratic")
    with pytest.raises(ConfigError, match="sampler"):
        GaussianDiffusion(10).sample(lambda x, t: x, (1, 2), sampler="euler")


def test_q_sample_statistics_match_eq2():
    d = GaussianDiffusion()
    g = torch.Generator().manual_seed(0)
    x0 = torch.tensor([1.5, -0.7, 0.2])
    n = 200_000
    for t_int in (0, 50, 200, 999):
        t = torch.full((n,), t_int, dtype=torch.long)
        xt = d.q_sample(x0.expand(n, 3), t, torch.randn(n, 3, generator=g))
        ab = d.alphas_cumprod[t_int].item()
        assert torch.allclose(xt.mean(0), math.sqrt(ab) * x0, atol=0.01)
        assert torch.allclose(xt.var(0), torch.full((3,), 1 - ab), atol=0.01)


def test_predict_x0_inverts_q_sample():
    d = GaussianDiffusion()
    x0, eps = torch.randn(4, 8, 5, dtype=torch.float64), torch.randn(4, 8, 5, dtype=torch.float64)
    t = torch.tensor([0, 10, 100, 300])
    xt = d.q_sample(x0, t, eps)
    assert torch.allclose(d.predict_x0(xt, t, eps), x0, atol=1e-8)
    assert torch.allclose(d.predict_eps(xt, t, x0), eps, atol=1e-8)


def _oracle(d, x0):
    """A perfect noise predictor for the single clean sample x0."""
    return lambda x_t, t: d.predict_eps(x_t, t, x0)


@pytest.mark.parametrize(
    "sampler, steps, eta, tol",
    [("ddim", 10, 0.0, 1e-4), ("ddim", 50, 0.0, 1e-4), ("dpmpp", 10, 0.0, 1e-4), ("dpmpp", 25, 0.0, 1e-4),
     ("ddim", 20, 1.0, 1e-3), ("ddpm", 20, 0.0, 1e-3), ("ddpm", None, 0.0, 1e-3)],
)  # fmt: skip
def test_samplers_recover_x0_with_true_noise(sampler, steps, eta, tol):
    d = GaussianDiffusion()
    x0 = torch.randn(2, 16, 7, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(1)
    out = d.sample(_oracle(d, x0), x0.shape, sampler=sampler, steps=steps, eta=eta, generator=g)
    assert (out - x0).abs().max().item() < tol


def test_uniform_spacing_also_works():
    d = GaussianDiffusion()
    x0 = torch.randn(1, 8, 3)
    out = d.sample(_oracle(d, x0), x0.shape, sampler="ddim", steps=10, spacing="uniform")
    assert (out - x0).abs().max().item() < 1e-4


def test_timesteps_decreasing_end_at_zero():
    d = GaussianDiffusion()
    for k in (1, 2, 10, 100, 999):
        for spacing in ("uniform", "logsnr"):
            ts = d.timesteps(k, spacing)
            assert ts[-1] == 0 and all(a > b for a, b in zip(ts, ts[1:])) and len(ts) <= k + 1
    assert d.timesteps(None) == list(range(999, -1, -1))
    assert d.log_snr[d.timesteps(10)[0]] >= -10.5  # few-step budgets are not spent on pure noise


def test_a_chain_can_stop_early_and_keep_its_clean_estimate():
    """end_t > 0: the steps are spread over steps-1 .. end_t, the model is never called below end_t, and every
    sampler returns the clean estimate of that last step (with an oracle: x0 itself)."""
    d = GaussianDiffusion(1000, 1e-4, 0.02)
    for k, spacing in ((12, "logsnr"), (5, "uniform"), (None, "logsnr"), (2000, "uniform")):
        ts = d.timesteps(k, spacing, end=40)
        assert ts[-1] == 40 and all(a > b for a, b in zip(ts, ts[1:]))
        assert len(ts) == (960 if k is None or k >= 960 else k)
    assert d.timesteps(12, end=40)[0] == d.timesteps(12)[0]  # the same start, so the same noise is read
    x0 = torch.randn(2, 16, 7, generator=torch.Generator().manual_seed(3))
    for sampler in ("ddpm", "ddim", "dpmpp"):
        seen = []

        def fn(x_t, t, _seen=seen):
            _seen.append(int(t[0]))
            return d.predict_eps(x_t, t, x0)

        out = d.sample(fn, x0.shape, sampler=sampler, steps=12, end_t=40, generator=torch.Generator().manual_seed(1))
        assert min(seen) == 40 and (out - x0).abs().max().item() < 1e-3, sampler
    # a model whose estimate depends on t: the output is its estimate at t = end_t, not at 0
    fn = lambda x_t, t: d.predict_eps(x_t, t, torch.full_like(x_t, float(t[0])))  # noqa: E731
    out = d.sample(fn, (1, 4, 2), sampler="dpmpp", steps=8, end_t=40)
    assert torch.allclose(out, torch.full_like(out, 40.0))
    for bad in (-1, 1000, 2.5, True, "40"):
        with pytest.raises(ConfigError, match="end_t must be a whole timestep in \\[0, 999\\]"):
            d.sample(fn, (1, 4, 2), steps=8, end_t=bad)


def test_sampling_is_seed_deterministic():
    d = GaussianDiffusion()
    fn = lambda x, t: 0.1 * x  # noqa: E731  any deterministic model
    for sampler in ("ddpm", "ddim", "dpmpp"):
        a = d.sample(fn, (2, 8, 3), sampler=sampler, steps=12, eta=0.5, generator=torch.Generator().manual_seed(7))
        b = d.sample(fn, (2, 8, 3), sampler=sampler, steps=12, eta=0.5, generator=torch.Generator().manual_seed(7))
        c = d.sample(fn, (2, 8, 3), sampler=sampler, steps=12, eta=0.5, generator=torch.Generator().manual_seed(8))
        assert torch.equal(a, b) and not torch.allclose(a, c)


def test_progress_and_cancel():
    d = GaussianDiffusion()
    seen = []
    d.sample(lambda x, t: x * 0, (1, 4, 2), sampler="dpmpp", steps=8, progress=lambda i, n: seen.append((i, n)))
    assert seen[-1][0] == seen[-1][1] == len(seen) and [s[0] for s in seen] == list(range(1, len(seen) + 1))
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(Cancelled):
        d.sample(lambda x, t: x * 0, (1, 4, 2), sampler="ddim", steps=8, cancel=cancel)
    assert len(calls) == 4


def test_known_frames_are_reimposed():
    d = GaussianDiffusion()
    known = torch.randn(1, 10, 3)
    mask = torch.zeros(1, 10, 1)
    mask[:, :4] = 1
    seen_t = []

    def fn(x, t):
        seen_t.append(int(t[0]))
        return torch.zeros_like(x)

    out = d.sample(fn, known.shape, sampler="ddim", steps=6, known=known, known_mask=mask)
    assert torch.equal(out[:, :4], known[:, :4])
    assert seen_t == sorted(seen_t, reverse=True) and seen_t[-1] == 0
    assert not torch.allclose(out[:, 4:], known[:, 4:])


def test_guidance_formula():
    g = torch.Generator().manual_seed(0)
    u, c = torch.randn(5, generator=g), torch.randn(5, generator=g)
    assert torch.allclose(guidance(u, c, 1.0), c, atol=1e-6)
    assert torch.allclose(guidance(u, c, 0.0), u, atol=1e-6)
    assert torch.allclose(guidance(u, c, 3.0), u + 3 * (c - u), atol=1e-6)


@pytest.mark.parametrize("beta_end", [0.02, 0.1])
def test_fast_samplers_solve_the_probability_flow_ode(beta_end):
    """For Gaussian data N(0, s^2) the exact noise predictor is known in closed form, so every deterministic
    sampler must reach (nearly) the same sample from the same x_T as a 1000-step DDIM. An oracle that returns the
    true noise of one fixed x0 cannot catch a wrong step size; this does (DPM-Solver++ once used the log SNR as
    its lambda, twice the right value, and diverged on any real model)."""
    d = GaussianDiffusion(1000, 1e-4, beta_end)
    ab = d.alphas_cumprod.float()
    s2 = torch.linspace(0.05, 4.0, 64)  # per-dimension data variances

    def eps_exact(x, t):
        a = ab[t].view(-1, 1)
        return (1 - a).sqrt() * x / (a * s2 + 1 - a)

    x_T = torch.randn(256, 64, generator=torch.Generator().manual_seed(0))
    ref = d.sample(eps_exact, x_T.shape, "ddim", None, x_T=x_T)
    err = {}
    for sampler, k in (("ddim", 12), ("dpmpp", 8), ("dpmpp", 12), ("dpmpp", 25)):
        x = d.sample(eps_exact, x_T.shape, sampler, k, x_T=x_T)
        err[sampler, k] = float((x - ref).pow(2).mean() / ref.pow(2).mean())
    assert max(err["dpmpp", 8], err["dpmpp", 12]) < 0.01 and err["dpmpp", 25] < err["dpmpp", 12], err
    assert err["dpmpp", 12] < err["ddim", 12], err  # the second-order solver beats first order at equal steps
    assert abs(float(ref.var(0).mean() / s2.mean()) - 1) < 0.15  # and the ODE's samples have the data's spread
