"""GestureModel: dual-stream audio encoder + VAE style encoder + cross-attention fusion + adaLN-Zero DiT, and the
ModelConfig (with named size presets) that builds it.

Classifier-free guidance: a learned `null_style` vector replaces the style embedding e where a drop mask is set
(training: batch["style_drop"], else drawn with p = cfg.style_dropout); at sampling c_uncond = condition(A, None).
Seed frames: the first `seed_frames` frames of a window may be given (values + mask channels into the DiT);
training shows them with probability cfg.seed_prob so the model learns both the first window and continuation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from gesture_core.diffusion import GaussianDiffusion, guidance
from gesture_core.errors import ConfigError
from gesture_core.models.audio_encoder import DualStreamAudioEncoder
from gesture_core.models.dit import GestureDiT
from gesture_core.models.fusion import CrossAttentionFusion
from gesture_core.models.style_encoder import StyleEncoder

AUDIO_INPUTS = ("raw", "mel_energy")
STYLE_LAGS = (1, 4, 16, 64)  # frames over which ModelConfig.style_measure measures an example's motion
PREDICTIONS = ("eps", "x0", "x0_wiener")


@dataclass
class ModelConfig:
    """Every size and switch of the model; to_dict()/from_dict() round-trip it through checkpoint JSON. The defaults are
    the bundled model (training/configs/bundled_fast.json), i.e. the 'fast' preset."""

    pose_dim: int = 1131  # 6 + 15 * 75 ZeroEGGS features
    # the joint that defines the features' character root (gesture_core.features.ROOT_JOINT: why Hips, not
    # ZeroEGGS's Spine2); set by training from the prepared data, and style examples are read with it
    root_joint: str = "Hips"
    # audio encoder
    audio_input: str = "mel_energy"  # time stream input: "raw" (267 samples / frame) or "mel_energy" (1 + n_mels)
    n_mels: int = 80
    audio_window: int = 13  # frames each time-stream output sees (odd, >= 7; 13 = paper kernels 1,3,5,7)
    audio_channels: tuple[int, ...] = (64, 128, 256, 512)
    ast_pretrained: bool = False  # True: MIT AudioSet AST layout on a 128-bin 100 fps fbank (audio key "fbank")
    ast_mel_bins: int = 80
    ast_frames: int = 32  # AST window length in spectrogram frames (pos-embedding size)
    ast_patch: tuple[int, int] = (16, 4)  # (freq, time)
    ast_stride: tuple[int, int] = (16, 4)
    ast_hidden: int = 96
    ast_depth: int = 2
    ast_heads: int = 4
    d_audio: int = 96
    # style encoder (VAE)
    d_style: int = 64
    style_hidden: int = 128
    style_depth: int = 2
    style_heads: int = 4
    # fusion
    d_cond: int = 128
    fusion_hidden: int = 128
    fusion_self_layers: int = 1
    fusion_cross_layers: int = 1
    fusion_heads: int = 4
    style_tokens: int = 4
    # True: the DiT's condition is [c_t, e] per frame, the style embedding beside the fusion output, so style
    # reaches the denoiser in one linear step as a class label does in DiT; measured with the fusion path
    # alone (2,000 steps): a shuffled style example changed the x0 error at t = 900 by 6% although take-level
    # means hold 39% of the pose variance, and generated clips had one style's speed and height whatever the example
    style_to_dit: bool = True
    # True (needs x0_wiener and style_to_dit): the Wiener estimate uses a Gaussian prior conditioned on style, a
    # mean posture and per-band spectrum gains read linearly from e (SpectralPrior.prior_terms), instead of the one
    # spectrum fitted over every style. Why: with the marginal spectrum the filter turns noise into motion of the
    # average amplitude, and the network must learn to cancel it; measured on the bundled model without it,
    # generated hands moved at 13-24 cm/s in every style, also where the example's move at 2-7 cm/s
    style_prior: bool = True
    # True (needs x0_wiener): the prior's amplitude also follows c_t in time, per latent direction (x0 = mean + g_t * y,
    # SpectralPrior.prior_envelope), fitted by the prior's likelihood, so the built-in estimate can rest where the speech
    # stops and move where it speaks, instead of the stationary prior's even wandering (docs/design.md)
    speech_envelope: bool = True
    # True: the style embedding also carries the example's measured motion power (GestureModel.measure_style: log
    # mean squared change of its pose coordinates over STYLE_LAGS frames), deterministic and unbounded, so an
    # example livelier or calmer than any training take moves the prior and the DiT past the learned styles
    # instead of being encoded near the nearest one
    style_measure: bool = True
    # True (needs latent_dim): the x0_wiener prior is Gaussian with the covariance across basis directions kept per
    # frequency band (SpectralPrior.fit_basis's band_prior), not independent directions: what keeps the spine, head
    # and planted feet still in the data is a correlation between directions that the independent prior drops
    band_prior: bool = True
    # with band_prior: "take" fits each band's axes on the coefficients around their take's mean (the variation the
    # style prior leaves), "pooled" around zero over all windows (SpectralPrior.fit_basis's takes)
    band_axes: str = "take"
    # > 0 (needs style_prior and band_prior): the style prior also reads a rank-r correlation between each band's
    # axes from e (SpectralPrior.prior_terms): what one-handed gesturing needs, which per-axis gains cannot give.
    prior_rank: int = 4
    # DiT
    hidden: int = 240
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 2.0
    patch: int = 4  # frames per token
    frame_dim: int = 96  # per-frame bottleneck before patchify / after unpatchify
    latent_dim: int = 160  # > 0: the DiT works on this many principal coordinates of the pose (GestureDiT)
    basis_fit: str = "block"  # "block": each basis direction within one feature group (SpectralPrior.fit_basis); "joint"
    # > 0: the DiT's output is kept out of DCT frequencies whose fitted power is far below this (normalised
    # units; 1e-4 = the noise variance at t = 0), see SpectralPrior.output_filter; 0 = off
    output_floor: float = 1e-4
    pos_embed: str = "sin"  # "sin" (any length) or "learned" (up to max_frames)
    max_frames: int = 1024
    # generation windows
    window: int = 160  # W frames generated per window
    seed_frames: int = 20  # S frames overlapping the previous window
    # regularisation
    dropout: float = 0.0
    style_dropout: float = 0.1  # classifier-free guidance drop rate
    seed_prob: float = 0.5
    # diffusion
    diffusion_steps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    schedule: str = "linear"
    # what the DiT outputs: "eps" (the paper's eq. 3-4), "x0" (the clean sample; eps is derived from it) or
    # "x0_wiener". A token of `patch` frames squeezed through `hidden` units cannot carry white noise of patch * pose_dim
    # values, so an eps-predicting DiT with temporal patches plateaus near noise MSE 1 (measured: 0.98 after
    # 30 steps on one repeated batch); motion itself is low-dimensional and passes the bottleneck.
    # "x0_wiener" (needs latent_dim): x0 = F + W_t(x_t), W_t the linear least-squares (Wiener) estimate of x0 from
    # x_t in the pose basis, per direction and DCT frequency over the window, from the spectra fitted with the
    # basis: the best linear denoiser is built in (x0 ~ x_t at light noise, smooth large motion kept at heavy
    # noise, jitter never), so the network F only learns what a linear filter cannot, and its loss is plain
    # x0 MSE (not EDM's F-target weighting, which asked F to predict white noise at light noise levels).
    prediction: str = "x0_wiener"
    preset_name: str = field(default="custom", compare=False)

    def __post_init__(self):
        self.audio_channels = tuple(int(c) for c in self.audio_channels)
        self.ast_patch = tuple(int(c) for c in self.ast_patch)
        self.ast_stride = tuple(int(c) for c in self.ast_stride)
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first field whose value cannot build a model."""
        checks = [
            ("audio_input", self.audio_input in AUDIO_INPUTS, f"must be one of {AUDIO_INPUTS}"),
            ("audio_window", self.audio_window >= 7 and self.audio_window % 2 == 1, "must be odd and >= 7"),
            ("audio_channels", len(self.audio_channels) == 4, "needs 4 conv widths"),
            ("ast_patch", len(self.ast_patch) == 2 and len(self.ast_stride) == 2, "needs (freq, time) pairs"),
            ("ast_frames", self.ast_frames >= self.ast_patch[1], "shorter than one AST time patch"),
            ("ast_mel_bins", self.ast_mel_bins >= self.ast_patch[0], "fewer bins than one AST frequency patch"),
            ("ast_heads", self.ast_hidden % self.ast_heads == 0, "ast_hidden must divide by ast_heads"),
            ("style_heads", self.style_hidden % self.style_heads == 0, "style_hidden must divide by style_heads"),
            ("fusion_heads", self.fusion_hidden % self.fusion_heads == 0, "fusion_hidden must divide by heads"),
            ("heads", self.hidden % self.heads == 0, "hidden must divide by heads"),
            ("patch", self.patch >= 1, "must be >= 1"),
            ("latent_dim", 0 <= self.latent_dim <= self.pose_dim, "must be in [0, pose_dim]"),
            ("latent_dim", not (self.latent_dim and self.prediction == "eps"),
             "a pose basis needs x0 prediction: noise does not lie in the basis' span"),
            ("pos_embed", self.pos_embed in ("sin", "learned"), "must be 'sin' or 'learned'"),
            ("window", self.window >= self.patch and self.window <= self.max_frames, "must be in [patch, max_frames]"),
            ("seed_frames", 0 <= self.seed_frames < self.window, "must be in [0, window)"),
            ("basis_fit", self.basis_fit in ("block", "joint"), "must be 'block' or 'joint'"),
            ("band_axes", self.band_axes in ("take", "pooled"), "must be 'take' or 'pooled'"),
            ("root_joint", isinstance(self.root_joint, str) and bool(self.root_joint), "must be a joint name"),
            ("output_floor", self.output_floor >= 0, "must be >= 0"),
            ("style_dropout", 0.0 <= self.style_dropout < 1.0, "must be in [0, 1)"),
            ("seed_prob", 0.0 <= self.seed_prob <= 1.0, "must be in [0, 1]"),
            ("schedule", self.schedule in ("linear", "cosine"), "must be 'linear' or 'cosine'"),
            ("beta_end", 0 < self.beta_start <= self.beta_end < 1, "need 0 < beta_start <= beta_end < 1"),
            ("diffusion_steps", self.diffusion_steps >= 1, "must be >= 1"),
            ("prediction", self.prediction in PREDICTIONS, f"must be one of {PREDICTIONS}"),
            ("prediction", self.prediction != "x0_wiener" or self.latent_dim > 0, "'x0_wiener' needs latent_dim > 0"),
            ("style_prior", not self.style_prior or (self.prediction == "x0_wiener" and self.style_to_dit),
             "needs prediction 'x0_wiener' and style_to_dit"),
            ("speech_envelope", not self.speech_envelope or self.prediction == "x0_wiener",
             "needs prediction 'x0_wiener'"),
            ("band_prior", not self.band_prior or self.latent_dim > 0, "needs latent_dim > 0"),
            ("prior_rank", self.prior_rank >= 0 and (not self.prior_rank or (self.style_prior and self.band_prior)),
             "must be >= 0, and > 0 needs style_prior and band_prior"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ConfigError(f"ModelConfig.{name} = {getattr(self, name)!r}: {why}")

    @property
    def audio_kinds(self) -> tuple[str, ...]:
        """The audio features this model reads, decided here only: the time stream's ("raw", or "energy" + "mel"),
        the AST's ("fbank", the 100 fps Kaldi fbank, for the pretrained layout; else "mel").
        Preparation, the dataset, the training step and generation all ask this."""
        kinds = ["raw"] if self.audio_input == "raw" else ["energy", "mel"]
        kinds.append("fbank" if self.ast_pretrained else "mel")
        return tuple(kinds)

    @property
    def c_dim(self) -> int:
        """Width of the per-frame condition the DiT reads (see style_to_dit)."""
        return self.d_cond + (self.style_width if self.style_to_dit else 0)

    @property
    def style_width(self) -> int:
        """Width of the style embedding the rest of the model reads: the VAE's d_style, plus the measured powers."""
        return self.d_style + (len(STYLE_LAGS) if self.style_measure else 0)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Build from a dict (e.g. checkpoint JSON); unknown keys raise ConfigError naming the key. A removed switch
        (REMOVED_KEYS) is accepted at its off value and refused, naming it, at any other."""
        d = drop_removed(d, REMOVED_KEYS, "ModelConfig")
        if d.get("prediction") == "x0_skip":
            raise ConfigError("ModelConfig.prediction = 'x0_skip' was removed (it measured no better than "
                              "'x0_wiener'); this model cannot be built by this version")
        known = {f.name for f in dataclasses.fields(cls)}
        for key in d:
            if key not in known:
                raise ConfigError(f"unknown ModelConfig key {key!r}")
        return cls(**d)

    # Keys that checkpoints written before they existed lack, with the value that rebuilds those models.
    ADDED_KEYS = {"latent_dim": 0, "basis_fit": "joint", "output_floor": 0.0, "style_to_dit": False,
                  "style_prior": False, "band_prior": False,
                  "band_axes": "pooled", "root_joint": "Spine2", "prior_rank": 0,
                  "speech_envelope": False, "style_measure": False}

    @classmethod
    def from_checkpoint_dict(cls, d: dict) -> ModelConfig:
        """from_dict for a checkpoint's stored config: a key it lacks gets the value its writer used, not today's
        default (which would build a different network than the weights belong to)."""
        return cls.from_dict({**cls.ADDED_KEYS, **d})

    @classmethod
    def preset(cls, name: str, **overrides) -> ModelConfig:
        """'paper' (DiT hidden 1024, pretrained-AST layout), 'fast' (CPU-sized, the bundled model: the class
        defaults), 'tiny' (tests)."""
        if name not in PRESETS:
            raise ConfigError(f"unknown model preset {name!r} (expected one of {', '.join(PRESETS)})")
        for key in overrides:
            if key not in {f.name for f in dataclasses.fields(cls)}:
                raise ConfigError(f"unknown ModelConfig key {key!r}")
        return cls(**{**PRESETS[name], "preset_name": name, **overrides})


PRESETS: dict[str, dict] = {
    # Paper sizes where stated (DiT hidden 1024, 1000 steps linear 1e-4..0.1, pretrained AST on 128-bin fbank);
    # the rest scaled to match.
    "paper": dict(
        ast_pretrained=True, ast_mel_bins=128, ast_frames=1024, ast_patch=(16, 16), ast_stride=(10, 10),
        ast_hidden=768, ast_depth=12, ast_heads=12, d_audio=256, d_style=128, style_hidden=512, style_depth=4,
        style_heads=8, d_cond=512, fusion_hidden=512, fusion_self_layers=4, fusion_cross_layers=2, fusion_heads=8,
        style_tokens=8, hidden=1024, mlp_ratio=4.0, depth=8, heads=16, patch=2, frame_dim=512, max_frames=2048, window=240,
        seed_frames=30, prediction="eps", latent_dim=0, style_to_dit=False, style_prior=False, band_prior=False,
        prior_rank=0, speech_envelope=False, style_measure=False, dropout=0.1, beta_end=0.1,
    ),  # fmt: skip
    # CPU-sized: the class defaults, the bundled model.
    "fast": dict(),
    "tiny": dict(
        audio_channels=(8, 16, 16, 32), audio_window=9, ast_frames=16, ast_hidden=32, ast_depth=1, ast_heads=2,
        d_audio=32, d_style=16, style_hidden=32, style_depth=1, style_heads=2, d_cond=32, fusion_hidden=32,
        fusion_self_layers=1, fusion_cross_layers=1, fusion_heads=2, style_tokens=2, hidden=64, depth=2, heads=2,
        frame_dim=32, max_frames=256, window=32, seed_frames=8, latent_dim=0, prediction="x0", style_prior=False,
        band_prior=False, prior_rank=0, speech_envelope=False, style_measure=False, dropout=0.1, beta_end=0.1,
    ),  # fmt: skip
}


# Switches that were removed after they measured no better (docs/experiments.md), with their off value: a
# checkpoint or config that names one at that value still builds; at any other value it is refused.
REMOVED_KEYS = {"speech_prior": False, "beat_events": False, "audio_dropout": 0.0, "sigma_data": None}


def drop_removed(d: dict, removed: dict, owner: str) -> dict:
    """d without the keys of `removed` (name -> off value; None: any value is a no-op), or ConfigError naming the
    first one set to something else."""
    out = dict(d)
    for key, off in removed.items():
        if key in out:
            value = out.pop(key)
            if off is not None and value != off:
                raise ConfigError(f"{owner}.{key} = {value!r}: this switch was removed (it measured no better); "
                                  f"only {off!r} (off) can be read")
    return out


class GestureModel(nn.Module):
    """The four components of the paper tied together; see the module docstring for CFG and seed handling."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.audio_encoder = DualStreamAudioEncoder(cfg)
        self.style_encoder = StyleEncoder(
            cfg.pose_dim, cfg.d_style, cfg.style_hidden, cfg.style_depth, cfg.style_heads, cfg.dropout
        )
        self.fusion = CrossAttentionFusion(
            cfg.d_audio, cfg.style_width, cfg.d_cond, cfg.fusion_hidden, cfg.fusion_self_layers,
            cfg.fusion_cross_layers, cfg.fusion_heads, cfg.style_tokens, cfg.window, cfg.dropout,
        )  # fmt: skip
        self.dit = GestureDiT(
            pose_dim=cfg.pose_dim, cond_dim=cfg.c_dim, hidden=cfg.hidden, depth=cfg.depth, heads=cfg.heads,
            patch=cfg.patch, frame_dim=cfg.frame_dim, mlp_ratio=cfg.mlp_ratio, dropout=cfg.dropout,
            pos_embed=cfg.pos_embed, max_frames=cfg.max_frames, latent_dim=cfg.latent_dim, psd_frames=cfg.window,
            output_floor=cfg.output_floor, style_dim=cfg.style_width if cfg.style_prior else 0,
            band_prior=cfg.band_prior, prior_rank=cfg.prior_rank, speech_envelope=cfg.speech_envelope,
        )  # fmt: skip
        self.null_style = nn.Parameter(torch.zeros(cfg.style_width))
        self.diffusion = GaussianDiffusion(cfg.diffusion_steps, cfg.beta_start, cfg.beta_end, cfg.schedule)
        self.initialize_weights()

    def initialize_weights(self):
        """Components initialise themselves; the null style starts as a small random vector."""
        nn.init.normal_(self.null_style, std=0.02)

    def fit_basis(self, windows: torch.Tensor, takes: torch.Tensor | None = None) -> float:
        """Fit the DiT's pose basis and spectra on normalised training windows (n, W, P), by cfg.basis_fit;
        takes (n,): each window's take, for cfg.band_axes 'take'."""
        groups = None
        if self.cfg.basis_fit == "block":
            from gesture_core.features import feature_slices

            n_joints, rest = divmod(self.cfg.pose_dim - 6, 15)
            if rest:
                raise ConfigError(
                    f"basis_fit 'block' needs ZeroEGGS features (6 + 15 J); pose_dim is {self.cfg.pose_dim}"
                )
            groups = list(feature_slices(n_joints).values())
        return self.dit.fit_basis(windows, groups, takes if self.cfg.band_axes == "take" else None)

    # -- the four stages ----------------------------------------------------------------------------------------
    def encode_audio(self, audio: dict[str, torch.Tensor]) -> torch.Tensor:
        """{'mel' (B,T,80), 'energy' (B,T,1) | 'raw' (B,T,267), ['fbank' (B,T100,128)]} -> A (B, T, d_audio)."""
        return self.audio_encoder(audio)

    def encode_style(self, style_feats: torch.Tensor, sample: bool = True, temperature: float = 1.0, generator=None):
        """Normalised style clip (B, Ts, P) -> (e (B, cfg.style_width), mu, logvar (B, d_style)); temperature scales
        the posterior std; with cfg.style_measure e ends with the clip's measured powers (measure_style)."""
        e, mu, logvar = self.style_encoder(style_feats, sample=sample, temperature=temperature, generator=generator)
        if self.cfg.style_measure:
            e = torch.cat([e, self.measure_style(style_feats).to(e.dtype)], dim=-1)
        return e, mu, logvar

    def measure_style(self, style_feats: torch.Tensor) -> torch.Tensor:
        """(B, Ts, P) normalised clip -> (B, len(STYLE_LAGS)): log of the mean squared change of its pose coordinates
        over each lag (lags beyond the clip shrink to its length), i.e. how much it moves at each time scale."""
        z = self.dit.to_latent(style_feats)
        n = z.shape[1]
        out = []
        for lag in STYLE_LAGS:
            d = max(1, min(lag, n - 1))
            change = (z[:, d:] - z[:, :-d]) if n > 1 else torch.zeros_like(z)
            out.append(torch.log(change.pow(2).sum(-1).mean(1) + 1e-6))
        return torch.stack(out, dim=-1)

    def drop_style(self, e: torch.Tensor, drop: torch.Tensor | None) -> torch.Tensor:
        """Replace rows of e where drop (B,) is True by the learned null style."""
        if drop is None:
            return e
        return torch.where(drop.bool().view(-1, 1), self.null_style.to(e.dtype).expand_as(e), e)

    def condition(self, audio_emb: torch.Tensor, style_emb: torch.Tensor | None) -> torch.Tensor:
        """A (B,T,Da), e (B,Ds) or None (= null style, unconditional for CFG) -> c (B, T, cfg.c_dim)."""
        if style_emb is None:
            style_emb = self.null_style.to(audio_emb.dtype).expand(audio_emb.shape[0], -1)
        c = self.fusion(audio_emb, style_emb)
        if self.cfg.style_to_dit:
            c = torch.cat([c, style_emb[:, None].expand(-1, c.shape[1], -1)], dim=-1)
        return c

    def style_of(self, c: torch.Tensor) -> torch.Tensor:
        """The style embedding inside a style_to_dit condition c (B, T, c_dim), averaged over the window's frames
        (a style schedule can move it within a window) -> (B, style_width)."""
        return c[..., self.cfg.d_cond : self.cfg.d_cond + self.cfg.style_width].mean(1)

    def prior_inputs(self, c: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(style, cond) for SpectralPrior.wiener / prior_nll: what the configured priors read from c."""
        return (self.style_of(c) if self.cfg.style_prior else None), (c if self.cfg.speech_envelope else None)

    def denoise(self, x_t, t, c, seed=None, seed_mask=None, latent: bool = False) -> torch.Tensor:
        """eps_theta(x_t (B,T,P), t (B,), c (B,T,Dc), seed (B,T,P), seed_mask (B,T,1)) -> eps_hat (B,T,P)."""
        return self.predict(x_t, t, c, seed, seed_mask, latent)[0]

    def predict(self, x_t, t, c, seed=None, seed_mask=None, latent: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(eps_hat, x0_hat), whichever of the two the DiT outputs (cfg.prediction), the other derived exactly.
        latent=True: x_t, seed and both outputs are basis coordinates (B, T, latent_dim) (GestureDiT.forward)."""
        out = self.dit(x_t, t, c, seed, seed_mask, latent=latent)
        if self.cfg.prediction == "eps":
            return out, self.diffusion.predict_x0(x_t, t, out)
        if self.cfg.prediction == "x0_wiener":
            ab = self.diffusion.alphas_cumprod.to(x_t.device)[t.long()]
            out = out + self.dit.wiener(x_t, ab, *self.prior_inputs(c), latent=latent)
        return self.diffusion.predict_eps(x_t, t, out), out

    # -- training -----------------------------------------------------------------------------------------------
    def default_seed_mask(self, batch: int, n_frames: int, device, generator=None) -> torch.Tensor:
        """(B, T, 1) mask with the first seed_frames set, for a random seed_prob share of the batch."""
        use = torch.rand(batch, generator=generator, device=device) < self.cfg.seed_prob
        first = torch.arange(n_frames, device=device) < self.cfg.seed_frames
        return (use[:, None] & first[None]).float()[..., None]

    def forward_train(self, batch: dict, audio_context: int = 0) -> dict[str, torch.Tensor]:
        """One diffusion training pass (the training loop's, training.train.TrainStep, and the tests').

        batch: 'x0' (B,T,P) normalised motion, 'audio' dict of (B, T + 2 audio_context, .) features (context frames
        either side are encoded, then cut off), 'style' (B,Ts,P); optional 't' (B,), 'noise' (B,T,P), 'style_drop' (B,)
        bool (else drawn at the configured rate in training mode), 'seed_mask' (B,T,1) (seed values are x0's).
        Random draws in this order: t, noise, style sample, style drop, seed mask.

        Returns eps_hat, eps, x_t, t, x0_hat, x0, mu, logvar, style_drop, seed_mask, c (the condition),
        recon_weight (B,) = ab_t (losses on an eps-model's x0_hat should be weighted by it: x0_hat is
        (x_t - sqrt(1-ab) eps_hat)/sqrt(ab), and sqrt(ab_t) reaches ~1e-11 at t = 999 with the paper's schedule) and,
        for a model with a conditioned prior, prior_nll (SpectralPrior.prior_nll of x0).
        """
        x0 = batch["x0"]
        b, n_frames, _ = x0.shape
        t = batch.get("t")
        if t is None:
            t = self.diffusion.sample_t(b, x0.device)
        noise = batch.get("noise")
        if noise is None:
            noise = torch.randn_like(x0)
        x_t = self.diffusion.q_sample(x0, t, noise)
        a = self.encode_audio(batch["audio"])[:, audio_context : audio_context + n_frames]
        e, mu, logvar = self.encode_style(batch["style"], sample=True)
        drop = batch.get("style_drop")
        if drop is None and self.training and self.cfg.style_dropout > 0:
            drop = torch.rand(b, device=x0.device) < self.cfg.style_dropout
        c = self.condition(a, self.drop_style(e, drop))
        seed_mask = batch.get("seed_mask")
        if seed_mask is None:
            seed_mask = self.default_seed_mask(b, n_frames, x0.device)
        eps_hat, x0_hat = self.predict(x_t, t, c, x0 * seed_mask, seed_mask)
        out = {
            "eps_hat": eps_hat,
            "eps": noise,
            "x_t": x_t,
            "t": t,
            "x0_hat": x0_hat,
            "x0": x0,
            "mu": mu,
            "logvar": logvar,
            "style_drop": drop if drop is not None else torch.zeros(b, dtype=torch.bool, device=x0.device),
            "seed_mask": seed_mask,
            "c": c,
            "recon_weight": self.diffusion.recon_weight(t),
        }
        if self.has_prior:
            out["prior_nll"] = self.dit.prior_nll(x0, *self.prior_inputs(c))
        return out

    @property
    def has_prior(self) -> bool:
        """Whether the x0_wiener prior is conditioned (and so has a likelihood term to train)."""
        return self.cfg.style_prior or self.cfg.speech_envelope

    # -- sampling -----------------------------------------------------------------------------------------------
    def make_model_fn(self, c, c_uncond=None, guidance_scale: float = 1.0, seed=None, seed_mask=None):
        """model_fn(x_t, t) -> eps for GaussianDiffusion.sample; with c_uncond and g != 1 both passes run as one
        batch and are mixed by classifier-free guidance."""
        use_cfg = c_uncond is not None and guidance_scale != 1.0

        def fn(x_t, t):
            if not use_cfg:
                return self.denoise(x_t, t, c, seed, seed_mask)
            two = lambda v: None if v is None else torch.cat([v, v])  # noqa: E731
            eps = self.denoise(two(x_t), two(t), torch.cat([c, c_uncond]), two(seed), two(seed_mask))
            eps_c, eps_u = eps.chunk(2)
            return guidance(eps_u, eps_c, guidance_scale)

        return fn
