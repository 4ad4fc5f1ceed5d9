"""Dual-stream audio encoder (paper Sec. 3.1): time-domain CNN + frequency-domain AST, fused by LN + SiLU MLP.

Windows of N neighbouring frames. Rather than cutting an N-frame segment per output frame (N times the work and
memory), the time stream's Conv1d layers run along the frame axis of the whole sequence with zero "same"
padding, each frame's per-frame audio vector (267 raw samples, or energy + 80 log-mel) being the channels. The
receptive field of frame t is then 1 + sum(k_i - 1) frames, centred on t; the kernels are the paper's
(1, 3, 5, 7) with the last one set to N - 6, so the stack sees exactly frames t - N//2 .. t + N//2
(N = 13 gives exactly the paper's kernels). Cost and memory are linear in T.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from gesture_core.models.ast import AudioSpectrogramTransformer

RAW_DIM = 267  # samples per 60 fps frame at 16 kHz (gesture_core.audio.SAMPLES_PER_FRAME)


def time_kernels(window: int) -> tuple[int, int, int, int]:
    """Conv kernel sizes whose stacked receptive field is exactly `window` frames (odd, >= 7)."""
    if window < 7 or window % 2 == 0:
        raise ValueError(f"audio_window must be odd and >= 7, got {window}")
    return (1, 3, 5, window - 6)


def ast_for(cfg) -> AudioSpectrogramTransformer:
    """The frequency stream a ModelConfig asks for (the pretrained layout: no dropout, HF's LayerNorm eps)."""
    return AudioSpectrogramTransformer(
        mel_bins=cfg.ast_mel_bins, max_frames=cfg.ast_frames, patch=tuple(cfg.ast_patch), stride=tuple(cfg.ast_stride),
        hidden=cfg.ast_hidden, depth=cfg.ast_depth, heads=cfg.ast_heads,
        dropout=0.0 if cfg.ast_pretrained else cfg.dropout, eps=1e-12 if cfg.ast_pretrained else 1e-6,
    )  # fmt: skip


class TimeDomainStream(nn.Module):
    """Four Conv1d (64-128-256-512 channels) + GELU + dropout along frames, then three linears to d_out."""

    def __init__(self, in_dim: int, d_out: int, window: int = 13, channels=(64, 128, 256, 512), dropout=0.1):
        super().__init__()
        layers, c_in = [], in_dim
        for c, k in zip(channels, time_kernels(window)):
            layers += [nn.Conv1d(c_in, c, k, padding=k // 2), nn.GELU(), nn.Dropout(dropout)]
            c_in = c
        self.convs = nn.Sequential(*layers)
        h1, h2 = max(c_in // 2, d_out), max(c_in // 4, d_out)
        self.fc = nn.Sequential(nn.Linear(c_in, h1), nn.GELU(), nn.Linear(h1, h2), nn.GELU(), nn.Linear(h2, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, T, in_dim) -> (B, T, d_out)."""
        return self.fc(self.convs(x.transpose(1, 2)).transpose(1, 2))


class DualStreamAudioEncoder(nn.Module):
    """audio dict -> A (B, T, d_audio). Keys: 'raw' or 'energy' + 'mel' (time stream), 'mel' or 'fbank' (AST)."""

    def __init__(self, cfg):
        super().__init__()
        self.input_kind, self.pretrained = cfg.audio_input, cfg.ast_pretrained
        in_dim = RAW_DIM if cfg.audio_input == "raw" else cfg.n_mels + 1
        self.time_stream = TimeDomainStream(in_dim, cfg.d_audio, cfg.audio_window, tuple(cfg.audio_channels), cfg.dropout)
        self.freq_stream = ast_for(cfg)
        d_cat = cfg.d_audio + cfg.ast_hidden
        self.fuse = nn.Sequential(
            nn.LayerNorm(d_cat), nn.Linear(d_cat, cfg.d_audio), nn.SiLU(), nn.Linear(cfg.d_audio, cfg.d_audio)
        )
        self.initialize_weights()

    def initialize_weights(self):
        """Xavier for the CNN / fusion linears (the AST initialises itself)."""
        for mod in (self.time_stream, self.fuse):
            for m in mod.modules():
                if isinstance(m, nn.Linear | nn.Conv1d):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)

    def time_input(self, audio: dict[str, torch.Tensor]) -> torch.Tensor:
        """The time stream's per-frame vectors: raw chunk (267) or [energy, log-mel] (81)."""
        if self.input_kind == "raw":
            return audio["raw"]
        return torch.cat([audio["energy"], audio["mel"]], dim=-1)

    def forward(self, audio: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.time_input(audio)  # (B, T, C)
        n_frames = x.shape[1]
        a_time = self.time_stream(x)  # (B, T, d_audio)
        spec = audio["fbank"] if self.pretrained else audio["mel"]
        a_freq = self.freq_stream.frame_features(spec, n_frames)  # (B, T, ast_hidden)
        return self.fuse(torch.cat([a_time, a_freq], dim=-1))
