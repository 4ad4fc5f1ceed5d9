"""Beat events: the frames where a gesture stroke ends, predicted from the speech and handed to the denoiser.

Why a separate stage (ModelConfig.beat_events): a beat stroke is brief (~6 frames) and where it falls varies, so
the denoiser's estimate at heavy noise (the conditional mean) blurs it into a hold, and sampling from noise never
committed to a stroke at the speech's onsets (generated beats at chance against shuffled audio, while
from noised ground truth at t = 600 the same denoiser put the stroke back at the right frame). Here the timing
is decided first and explicitly: a small head reads per-frame stroke-end probabilities off the speech (trained
by cross-entropy on the stroke ends of the training motion), events are drawn from them, and the denoiser reads
the events as extra condition channels (trained on the true events), so it only has to draw a stroke into a
given frame.

The head reads three onset features of the log-mel (`onset_features`), not the learned condition c_t: a head on
c_t fitted the training takes' stroke ends almost exactly (cross-entropy 0.005) and generalised
worse than a constant rate (0.22 against 0.09 on held-out takes: c_t identifies the take), while ~800 weights
on loudness and flux cannot memorise and beat the constant on held-out takes (0.080 against 0.086;
docs/experiments.md).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

BEAT_WIDTHS = (2.0, 6.0)  # sd in frames of the Gaussian bumps the denoiser reads: where exactly, and near or not
BEAT_CHANNELS = len(BEAT_WIDTHS)
BEAT_RADIUS = 6  # frames (0.1 s, the stroke-end detector's look window): at most one event per peak within +-6
BEAT_RATE = 1.0 / 60.0  # initial per-frame probability (ground-truth stroke ends: ~1 per second)


ONSET_FEATURES = 3  # see onset_features


def onset_features(mel: torch.Tensor) -> torch.Tensor:
    """Normalised log-mel (B, T, bands) -> (B, T, 3): loudness (mean over bands), its change from the previous
    frame, and spectral flux (mean rise over bands); the first frame repeats the second's changes."""
    loud = mel.mean(-1, keepdim=True)
    d_loud = loud[:, 1:] - loud[:, :-1]
    flux = torch.relu(mel[:, 1:] - mel[:, :-1]).mean(-1, keepdim=True)
    change = torch.cat([d_loud, flux], dim=-1)
    change = torch.cat([change[:, :1], change], dim=1)
    return torch.cat([loud, change], dim=-1)


class BeatHead(nn.Module):
    """Per-frame features (B, T, D) and the style embedding -> stroke-end logits (B, T): three convolutions along
    frames (receptive field 17 frames, centred: a stroke can end just before the onset it is timed to), the hidden
    units scaled and the logit shifted by linear maps of the style.

    Why the style: styles stroke at their own rates (Still rarely, Angry often) and the denoiser learns on each
    style's true stroke ends, so a head blind to style draws every style's events at one rate, and the denoiser
    reads the wrong style from them (style accuracy 0.63x with a style-blind head). With the style, the drawn rate
    follows each style's (correlation 0.93 over validation takes, 0.02 without; docs/experiments.md). The style
    maps start at zero and read only the style
    (they cannot learn where a take's strokes fall)."""

    def __init__(self, in_dim: int = ONSET_FEATURES, hidden: int = 8, d_style: int = 0):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv1d(in_dim, hidden, 9, padding=4), nn.GELU(),
            nn.Conv1d(hidden, hidden, 9, padding=4), nn.GELU(),
        )  # fmt: skip
        self.out = nn.Conv1d(hidden, 1, 1)
        self.style = nn.Linear(d_style, hidden + 1) if d_style > 0 else None  # per unit: gain - 1; then the shift
        self.initialize_weights()

    def initialize_weights(self):
        """Xavier convolutions; the output starts at the typical stroke rate, so early training sees calibrated p;
        the style maps at zero (the style-blind head)."""
        for m in [*self.features, self.out]:
            if isinstance(m, nn.Conv1d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.constant_(self.out.bias, math.log(BEAT_RATE / (1 - BEAT_RATE)))
        if self.style is not None:
            nn.init.zeros_(self.style.weight)
            nn.init.zeros_(self.style.bias)

    def forward(self, x: torch.Tensor, style: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, D), style (B, d_style) or per frame (B, T, d_style); style is required iff d_style > 0."""
        if (style is None) != (self.style is None):
            raise ValueError("this beat head reads a style embedding" if style is None else "this beat head has no style input")
        h = self.features(x.transpose(1, 2))  # (B, hidden, T)
        if style is None:
            return self.out(h)[:, 0]
        s = self.style(style)
        s = s[:, None].expand(-1, h.shape[2], -1) if s.dim() == 2 else s  # (B, T, hidden + 1)
        gain = 1.0 + s[..., :-1].transpose(1, 2)
        return self.out(h * gain)[:, 0] + s[..., -1]


def beat_channels(events: torch.Tensor) -> torch.Tensor:
    """Events (B, T) of 0/1 -> (B, T, BEAT_CHANNELS): one Gaussian bump (peak 1) per event for each BEAT_WIDTHS."""
    b, n = events.shape
    out = []
    for sd in BEAT_WIDTHS:
        half = int(math.ceil(3 * sd))
        x = torch.arange(-half, half + 1, dtype=events.dtype, device=events.device)
        kernel = torch.exp(-0.5 * (x / sd) ** 2).view(1, 1, -1)
        # bumps of nearby events overlap: clamp so two events close together read as one strong one, not 2
        out.append(F.conv1d(events.view(b, 1, n), kernel, padding=half)[:, 0].clamp(max=1.0))
    return torch.stack(out, dim=-1)


def sample_beats(prob: torch.Tensor, generator: torch.Generator | None = None, radius: int = BEAT_RADIUS) -> torch.Tensor:
    """Draw stroke ends (B, T) of 0/1 from per-frame probabilities (B, T).

    Each local peak of prob (the largest within +-radius frames) becomes an event with probability equal to the
    probability mass within +-radius of it (capped at 1): a confident, sharp prediction always gives its event at
    its most likely frame, and a weak or doubtful one sometimes. (Independent per-frame draws would scatter
    events over the few frames a prediction spreads across, and double them.)
    """
    p = prob.clamp(0.0, 1.0)
    k = 2 * radius + 1
    peak_val = F.max_pool1d(p[:, None], k, stride=1, padding=radius)[:, 0]
    mass = F.avg_pool1d(p[:, None], k, stride=1, padding=radius, count_include_pad=True)[:, 0] * k
    # a peak: the window's maximum, and the first frame of a plateau (ties would give neighbouring events)
    first = torch.ones_like(p, dtype=torch.bool)
    first[:, 1:] = p[:, 1:] != p[:, :-1]
    peaks = (p >= peak_val) & first & (p > 0)
    u = torch.rand(p.shape, generator=generator, device=p.device, dtype=p.dtype)
    return (peaks & (u < mass.clamp(max=1.0))).to(p.dtype)
