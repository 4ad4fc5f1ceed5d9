"""Gaussian diffusion over pose-feature sequences: forward process, DDPM / DDIM / DPM-Solver++ samplers.

Timesteps are integers 0..steps-1; index t stands for the paper's t+1 (beta_1 = betas[0]). All schedule
arithmetic is float64 and only cast to the sample's dtype when applied, because with the paper's linear
schedule to 0.1 the cumulative alpha at t=999 is ~e^-50 and float32 would lose it.

Seed frames (autoregressive continuation, inpainting): `sample(..., known=x0_known, known_mask=mask)` re-imposes
the known frames after every step, noised to the next step's level (and exactly at the end). The model also
receives them as conditioning channels (see GestureModel.denoise), so re-imposing is a safety net, not the
only way the seed gets in.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from gesture_core.errors import Cancelled, ConfigError
from gesture_core.sampling import SAMPLERS, check_end_t

ModelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x_t (B,...), t (B,) long) -> eps_hat


def make_betas(steps: int, schedule: str = "linear", beta_start: float = 1e-4, beta_end: float = 0.1) -> torch.Tensor:
    """Variance schedule (float64, (steps,), on the CPU even under a meta-device context: checkpoint loading builds
    models there): 'linear' as the paper (1e-4 -> 0.1) or Nichol & Dhariwal 'cosine'."""
    if steps < 1:
        raise ConfigError(f"diffusion steps must be >= 1, got {steps}")
    if schedule == "linear":
        if not 0 < beta_start <= beta_end < 1:
            raise ConfigError(f"linear schedule needs 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        return torch.linspace(beta_start, beta_end, steps, dtype=torch.float64, device="cpu")
    if schedule == "cosine":
        s = 0.008
        u = torch.arange(steps + 1, dtype=torch.float64, device="cpu") / steps
        f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
        return (1 - f[1:] / f[:-1]).clamp(max=0.999)
    raise ConfigError(f"unknown diffusion schedule {schedule!r} (expected 'linear' or 'cosine')")


# Why a chain may stop short of t = 0 (sample's end_t): our models' clean estimates at light noise refine the
# sample they are handed, not the data's, and on the sampling path the last steps (t < ~40 of 1000) added stops of
# their own. It makes smoother motion, not better beats (docs/experiments.md, "Stopping the chain early"), so it
# is off (0) unless asked for or recommended by the checkpoint (gesture_core.sampling.check_end_t checks it).


def guidance(eps_uncond: torch.Tensor, eps_cond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: eps_uncond + g (eps_cond - eps_uncond); g=1 is the plain conditional model."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


class GaussianDiffusion:
    """Discrete-time DDPM forward process (eq. 1-2) with epsilon prediction (eq. 3-4) and three samplers."""

    def __init__(self, steps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.1, schedule: str = "linear"):
        self.steps = int(steps)
        self.schedule = schedule
        self.betas = make_betas(self.steps, schedule, beta_start, beta_end)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)  # alpha-bar_t, float64
        # log SNR = log(alpha_bar / (1 - alpha_bar)); decreasing in t. Used for DPM-Solver and step spacing.
        self.log_snr = torch.log(self.alphas_cumprod) - torch.log1p(-self.alphas_cumprod)

    # ----------------------------------------------------------------------------------------------------------
    # Forward process and training target
    # ----------------------------------------------------------------------------------------------------------
    def _coef(self, values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Gather per-sample schedule values at t and shape them to broadcast against `like` (B, ...)."""
        out = values.to(t.device)[t.long()].to(like.dtype)
        return out.view(-1, *([1] * (like.dim() - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Eq. (2): x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps."""
        ab = self.alphas_cumprod
        return self._coef(ab.sqrt(), t, x0) * x0 + self._coef((1 - ab).sqrt(), t, x0) * noise

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Invert eq. (2) for x0 given predicted noise (ill-conditioned where ab_t ~ 0: weight losses by ab_t)."""
        ab = self.alphas_cumprod
        return self._coef((1 / ab).sqrt(), t, x_t) * x_t - self._coef(((1 - ab) / ab).sqrt(), t, x_t) * eps

    def predict_eps(self, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """The noise that takes x0 to x_t at step t (the exact target a perfect model would return)."""
        ab = self.alphas_cumprod
        return (x_t - self._coef(ab.sqrt(), t, x_t) * x0) / self._coef((1 - ab).sqrt(), t, x_t)

    def recon_weight(self, t: torch.Tensor) -> torch.Tensor:
        """Per-sample weight ab_t (B,) for losses on x0_hat, keeping |x0_hat - x0| bounded at pure-noise steps."""
        return self.alphas_cumprod.to(t.device)[t.long()].float()

    def sample_t(self, batch: int, device=None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Uniform training timesteps (B,) long."""
        return torch.randint(0, self.steps, (batch,), device=device, generator=generator)

    # ----------------------------------------------------------------------------------------------------------
    # Sampling
    # ----------------------------------------------------------------------------------------------------------
    def timesteps(self, k: int | None = None, spacing: str = "logsnr", min_log_snr: float = -10.0,
                  end: int = 0) -> list[int]:
        """K decreasing timesteps ending at `end` (0: the whole chain); all of them from steps-1 down to `end` when k
        is None or covers them.

        'uniform' spaces them evenly in t; 'logsnr' evenly in log SNR from max(log SNR at steps-1, `min_log_snr`)
        up to log SNR at `end`. With the paper's schedule ab_t < 1e-5 for t > ~450, so uniform
        spacing would waste most few-step budgets on pure noise; starting at log SNR -10 (signal 0.7% of the
        sample) from x ~ N(0, I) is indistinguishable from starting at t=999. A sampler returns the clean estimate
        of its last step, so `end` > 0 stops the chain there (see `sample`).
        """
        n = self.steps
        end = check_end_t(end, n)
        if k is None or k >= n - end:
            return list(range(n - 1, end - 1, -1))
        if k < 1:
            raise ConfigError(f"sampling steps must be >= 1, got {k}")
        if spacing == "uniform":
            ts = torch.linspace(n - 1, end, k, dtype=torch.float64).round().long().tolist()
        elif spacing == "logsnr":
            lam = self.log_snr
            lo = max(float(lam[-1]), min_log_snr)
            t_hi = max(int((lam >= lo).nonzero().max()), end)  # last step still above the clip (lam is decreasing)
            targets = torch.linspace(lo, float(lam[end]), k, dtype=torch.float64)
            ts = [end + int(torch.argmin((lam[end : t_hi + 1] - v).abs())) for v in targets]
        else:
            raise ConfigError(f"unknown timestep spacing {spacing!r} (expected 'uniform' or 'logsnr')")
        out = sorted(set(ts), reverse=True)  # dedupe: with k close to steps neighbours can coincide
        if out[-1] != end:
            out.append(end)
        return out

    @torch.no_grad()
    def sample(
        self,
        model_fn: ModelFn,
        shape: tuple[int, ...],
        sampler: str = "dpmpp",
        steps: int | None = None,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        progress: Callable[[int, int], None] | None = None,
        cancel: Callable[[], bool] | None = None,
        known: torch.Tensor | None = None,
        known_mask: torch.Tensor | None = None,
        x_T: torch.Tensor | None = None,
        spacing: str = "logsnr",
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        end_t: int = 0,
    ) -> torch.Tensor:
        """Draw x0 of `shape` from model_fn (x_t, t) -> eps.

        sampler: 'ddpm' (ancestral; with steps=K < T the schedule is respaced onto the K steps), 'ddim' (eta=0
        deterministic, eta=1 ~ DDPM) or 'dpmpp' (DPM-Solver++ 2M, data prediction, good at 8-20 steps).
        steps=None means every training step. `generator` makes the initial noise and every injected noise draw
        reproducible. progress(done, total) runs after each step; cancel() is polled before each step and raises
        gesture_core.errors.Cancelled. known/known_mask (broadcastable to shape, mask 1 = known) re-impose seed
        frames as described in the module docstring. end_t > 0: the chain stops at timestep end_t and returns
        that step's clean estimate (why: the comment above guidance()); steps are then spread over steps-1 .. end_t.
        """
        if sampler not in SAMPLERS:
            raise ConfigError(f"unknown sampler {sampler!r} (expected one of {', '.join(SAMPLERS)})")
        ts = self.timesteps(steps, spacing, end=end_t)
        ab, log_snr = self.alphas_cumprod.tolist(), self.log_snr.tolist()  # python floats: cheap per-step lookups
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype) if x_T is None else x_T.clone()
        b = shape[0]
        prev_x0: torch.Tensor | None = None
        prev_h: float | None = None
        total = len(ts)
        for i, t in enumerate(ts):
            if cancel is not None and cancel():
                raise Cancelled("generation cancelled")
            t_prev = ts[i + 1] if i + 1 < total else -1  # -1: the clean sample
            tt = torch.full((b,), t, dtype=torch.long, device=x.device)
            if known is not None:
                x = self._impose(x, known, known_mask, t, generator)
            eps = model_fn(x, tt)
            a_t = ab[t]
            a_p = ab[t_prev] if t_prev >= 0 else 1.0
            x0 = (x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
            if sampler == "ddim" or (sampler == "ddpm" and t_prev < 0):
                sigma = 0.0
                if sampler == "ddim" and eta > 0 and t_prev >= 0:
                    sigma = eta * math.sqrt((1 - a_p) / (1 - a_t) * (1 - a_t / a_p))
                dir_coef = math.sqrt(max(1 - a_p - sigma**2, 0.0))
                x_new = math.sqrt(a_p) * x0 + dir_coef * eps
                if sigma > 0:
                    x_new = x_new + sigma * self._noise(x, generator)
            elif sampler == "ddpm":
                beta = 1 - a_t / a_p  # respaced beta between the two kept steps
                mean = (math.sqrt(a_p) * beta / (1 - a_t)) * x0 + (math.sqrt(a_t / a_p) * (1 - a_p) / (1 - a_t)) * x
                var = beta * (1 - a_p) / (1 - a_t)
                x_new = mean + math.sqrt(var) * self._noise(x, generator)
            else:  # DPM-Solver++(2M): exact integration of the data-prediction ODE with a 2-step linear multistep
                if t_prev < 0:
                    x_new = x0  # last step to sigma = 0 returns the denoised sample (first order, as usual)
                else:
                    # DPM-Solver's lambda is log(alpha / sigma) = half the log SNR; using the log SNR itself
                    # (as this code once did) doubles h and diverges as soon as the model is not an oracle
                    lam_t, lam_p = 0.5 * log_snr[t], 0.5 * log_snr[t_prev]
                    h = lam_p - lam_t
                    d = x0
                    if prev_x0 is not None and prev_h is not None:
                        r = prev_h / h
                        d = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * prev_x0
                    s_t, s_p = math.sqrt(1 - a_t), math.sqrt(1 - a_p)
                    x_new = (s_p / s_t) * x - math.sqrt(a_p) * math.expm1(-h) * d
                    prev_h = h
                prev_x0 = x0
            x = x_new
            if progress is not None:
                progress(i + 1, total)
        if known is not None:
            x = torch.where(known_mask.bool(), known.to(x.dtype), x)
        return x

    def _noise(self, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype)

    def _impose(self, x, known, mask, t, generator) -> torch.Tensor:
        """Replace the known frames of x_t by q_sample(known, t) (fresh noise from the same generator)."""
        tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        noised = self.q_sample(known.to(x.dtype).expand_as(x), tt, self._noise(x, generator))
        return torch.where(mask.bool(), noised, x)
