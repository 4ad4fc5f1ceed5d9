"""Training losses, paper eq. (5)-(7): L = L_recon + w_kl(step) * KL + L_LD.

L_recon (eq. 6) compares the model's clean-sample estimate x0_hat with x0:

- ``pos``     L_p:  MAE of world joint positions (cm, character space via features_to_world_torch)
- ``rot``     L_r:  MAE of local joint rotations (6D)
- ``vel``     L_vp: MAE of the stored joint (and root) linear velocities
- ``angvel``  L_vr: MAE of the stored joint (and root) angular velocities
- ``fd_pos``  L_dp: MAE of finite-difference velocities of the world positions (cm/frame)
- ``fd_rot``  L_dr: MAE of finite-difference velocities of the 6D rotations (per frame)
- ``facing``  L_f:  MAE of the world facing direction (unit vector on the ground) that
  features_to_world_torch integrates from the root angular velocity, so a drifting yaw rate is penalised

Feature-space terms (rot, vel, angvel, fd_rot) are measured in normalised units (each dimension
divided by its dataset std): cm, rad and cm/s then sit on one scale and the weights stay O(1).
World terms are in cm (scaled by ``world_scale``) and unit vectors.

Timestep weighting (documented choice): x0_hat = (x_t - sqrt(1-abar) eps_hat) / sqrt(abar)
multiplies the noise error by sqrt((1-abar)/abar), which explodes at large t (abar ~ e^-50 at
t = 1000 with beta up to 0.1). Each sample's recon terms are therefore weighted by sqrt(abar_t)
(turning the error into sqrt(1-abar) * |eps - eps_hat|, bounded) and samples with
abar_t < ``recon_min_abar`` are left out of L_recon entirely; x0_hat is also clamped to
+-``x0_clamp`` normalised units before forward kinematics.

KL: the style VAE's KL to N(0, I), summed over latent dims, averaged over the batch, weighted by
``kl`` * min(1, step / ``kl_warmup``) (cost annealing); with ``kl_free_bits`` the optimised KL
floors each dim at that many nats (the logged ``kl`` is the true one). L_LD: MSE(eps_hat, eps) (eq. 7).
Seed frames (given to the model) are excluded from every per-frame term.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch

from gesture_core.errors import ConfigError
from gesture_core.models.style_encoder import kl_divergence


@dataclass
class LossWeights:
    noise: float = 1.0
    pos: float = 1.0
    rot: float = 1.0
    vel: float = 0.5
    angvel: float = 0.5
    fd_pos: float = 1.0
    fd_rot: float = 1.0
    facing: float = 1.0
    # KL is summed over the latent dims while every other term is a per-dimension mean, so its weight is
    # small: at 1e-3 the KL of an informative posterior outweighed what style taught the denoiser and the
    # posterior collapsed to the prior (std 0.98 after 760 steps)
    kl: float = 1e-5
    kl_warmup: int = 1000
    # nats per latent dim below which the KL exerts no pull (0 = plain KL). Even at weight 1e-5 the posterior
    # drifted to std 0.81 by step 2,000 (the denoiser gives the log-variance little gradient, and Adam turns the
    # KL's tiny one into full-size steps) while label means differ by ~0.5: the sampled style was mostly noise
    kl_free_bits: float = 0.0
    # weight of the conditioned prior's likelihood (SpectralPrior.prior_nll; ModelConfig.style_prior / speech_envelope)
    prior: float = 0.1
    world_scale: float = 0.05  # cm -> loss units (a 20 cm world error counts like 1 std of a feature)
    recon_min_abar: float = 1e-3
    x0_clamp: float = 10.0

    @classmethod
    def from_dict(cls, d: dict) -> LossWeights:
        """Build from a config's "loss" object; a removed term (REMOVED_LOSSES) is accepted only at its off value."""
        from gesture_core.models.gesture_model import drop_removed

        d = drop_removed(d, REMOVED_LOSSES, "loss")
        names = {f.name for f in fields(cls)}
        for k in d:
            if k not in names:
                raise ConfigError(f"unknown loss weight {k!r}; known: {', '.join(sorted(names))}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    def kl_weight(self, step: int) -> float:
        if self.kl_warmup <= 0:
            return self.kl
        return self.kl * min(1.0, step / self.kl_warmup)


# Loss terms removed after they measured no better (docs/experiments.md), with their off value (None: any value
# was a no-op once the term is off).
REMOVED_LOSSES = {"hold": 0.0, "hold_before": None, "hold_after": None, "beat": None}


def _wmae(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum(w * mean_dims |a-b|) / count(w > 0) over (sample, frame): dividing by the count, not by sum(w),
    keeps the sqrt(abar) timestep weights a real down-weighting."""
    err = (a - b).abs().flatten(2).mean(-1)  # (B, T)
    return (err * w).sum() / (w > 0).sum().clamp_min(1)


class ReconLoss:
    """Eq. (6) on unnormalised features; holds the stats and skeleton so the loop stays short."""

    def __init__(self, stats, skeleton, weights: LossWeights, fps: float = 60.0, root_joint: str | None = None):
        from gesture_core.features import ROOT_JOINT, feature_slices

        self.root_joint = root_joint or ROOT_JOINT  # the corpus' (training.train passes it)

        self.sl = feature_slices(skeleton.n_joints)
        self.skeleton = skeleton
        self.w = weights
        self.fps = fps
        self.mean = torch.as_tensor(stats.mean, dtype=torch.float32)
        self.std = torch.as_tensor(stats.std, dtype=torch.float32)

    def _world(self, feats: torch.Tensor) -> dict:
        from gesture_core.features import features_to_world_torch

        return features_to_world_torch(feats, self.skeleton, fps=self.fps, root_joint=self.root_joint)

    def __call__(self, x0_hat: torch.Tensor, x0: torch.Tensor, frame_w: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-term losses; x0_hat, x0 normalised (B, T, D); frame_w (B, T) weights (0 = not scored)."""
        sl, w = self.sl, self.w
        x0_hat = x0_hat.clamp(-w.x0_clamp, w.x0_clamp)
        mean, std = self.mean.to(x0.device), self.std.to(x0.device)
        f_hat, f = x0_hat * std + mean, x0 * std + mean
        out = {}
        out["rot"] = _wmae(x0_hat[..., sl["rot6d"]], x0[..., sl["rot6d"]], frame_w)
        out["vel"] = _wmae(torch.cat([x0_hat[..., sl["vel"]], x0_hat[..., sl["root_vel"]]], -1),
                           torch.cat([x0[..., sl["vel"]], x0[..., sl["root_vel"]]], -1), frame_w)
        out["angvel"] = _wmae(torch.cat([x0_hat[..., sl["angvel"]], x0_hat[..., sl["root_angvel"]]], -1),
                              torch.cat([x0[..., sl["angvel"]], x0[..., sl["root_angvel"]]], -1), frame_w)
        fw = frame_w[:, 1:] * frame_w[:, :-1]
        d_hat = x0_hat[:, 1:, sl["rot6d"]] - x0_hat[:, :-1, sl["rot6d"]]
        d = x0[:, 1:, sl["rot6d"]] - x0[:, :-1, sl["rot6d"]]
        out["fd_rot"] = _wmae(d_hat, d, fw) * self.fps / 10.0  # per-frame deltas are small: rescale to ~1
        world_hat, world = self._world(f_hat), self._world(f)
        p_hat, p = world_hat["positions"], world["positions"]
        out["pos"] = _wmae(p_hat, p, frame_w) * w.world_scale
        out["fd_pos"] = _wmae(p_hat[:, 1:] - p_hat[:, :-1], p[:, 1:] - p[:, :-1], fw) * w.world_scale * self.fps / 10.0
        out["facing"] = _wmae(world_hat["facing"], world["facing"], frame_w)
        return out


def total_loss(eps_hat, eps, x0_hat, x0, alpha_bar_t, score_mask, recon: ReconLoss, mu=None, logvar=None,
               step: int = 0, prior_nll=None) -> tuple[torch.Tensor, dict[str, float]]:
    """(L, float logs) for one batch.

    eps_hat, eps, x0_hat, x0: (B, T, D) normalised; alpha_bar_t (B,) of each sample's timestep. For an
    x0-predicting model (ModelConfig.prediction = "x0") the caller passes (x0_hat, x0) as the first pair, so
    the "noise" term is the MSE of the clean sample, and alpha_bar_t = 1;
    score_mask (B, T) 1 on frames the model generates (0 on seed frames); mu/logvar of the style VAE;
    prior_nll the conditioned prior's likelihood term (SpectralPrior.prior_nll), when the model has one.
    """
    w = recon.w
    m = score_mask.to(eps.dtype)
    noise = (((eps_hat - eps) ** 2).mean(-1) * m).sum() / m.sum().clamp_min(1.0)
    logs = {"noise": noise}
    total = w.noise * noise
    keep = (alpha_bar_t >= w.recon_min_abar).to(eps.dtype)
    frame_w = m * (alpha_bar_t.sqrt() * keep)[:, None]
    if keep.any():
        terms = recon(x0_hat, x0, frame_w)
        recon_total = sum(getattr(w, k) * v for k, v in terms.items())
        recon_total = recon_total * keep.mean()  # excluded samples count as zero error, not as absent
        logs.update(terms)
    else:
        recon_total = torch.zeros((), device=eps.device)
    logs["recon"] = recon_total
    total = total + recon_total
    if mu is not None and logvar is not None:
        kl = kl_divergence(mu, logvar)
        kl_loss = kl_divergence(mu, logvar, w.kl_free_bits) if w.kl_free_bits > 0 else kl
        kw = w.kl_weight(step)
        logs["kl"] = kl
        logs["kl_weight"] = torch.tensor(kw)
        total = total + kw * kl_loss
    if prior_nll is not None:
        logs["prior"] = prior_nll
        total = total + w.prior * prior_nll
    logs["total"] = total
    return total, {k: float(v.detach()) for k, v in logs.items()}
