"""Audio Spectrogram Transformer (Gong et al. 2021): the frequency-domain stream, and a loader for the pretrained
MIT AudioSet weights in Hugging Face's safetensors layout.

The module reproduces `transformers.ASTModel` exactly when built with its layout (16x16 patches, stride 10 in
frequency and time, cls + distillation tokens, learned positional embedding, pre-LN ViT blocks with LayerNorm
eps 1e-12, final LayerNorm, pooled = mean of the two special tokens).

Per-frame use. AST sees a fixed-length spectrogram (max_frames), so `frame_features` cuts the input into windows
of max_frames with 50% overlap, runs them as one batch (cost linear in length), averages each window's patch
tokens over frequency, interpolates the time patches back to spectrogram frames, cross-fades overlapping
windows, and finally resamples to the motion frame count.
- Own small AST (default, cfg.ast_pretrained False): input is our 80-bin log-mel at 60 fps, the same frames as
  the motion, so a window is `ast_frames` motion frames (e.g. 32 = 0.53 s) and no resampling is needed.
- Pretrained AST (cfg.ast_pretrained True): input must be the 128-bin Kaldi fbank at 100 fps that the MIT model
  was trained on, normalised as its feature extractor does ((fbank + 4.27) / (2 * 4.57)); the caller computes it
  (audio dict key "fbank") because it is a different front end from ours. Windows are 1024 fbank frames
  (10.24 s) and the per-fbank-frame output is linearly resampled to the 60 fps motion frames.
"""

from __future__ import annotations

import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from gesture_core.errors import CheckpointError
from gesture_core.models.layers import TransformerBlock

HF_PREFIX = "audio_spectrogram_transformer."


class AudioSpectrogramTransformer(nn.Module):
    """Patch-embedded spectrogram ViT: (B, frames, mel) -> tokens (B, 2 + Nf*Nt, D), pooled (B, D)."""

    def __init__(
        self,
        mel_bins: int = 128,
        max_frames: int = 1024,
        patch: tuple[int, int] = (16, 16),
        stride: tuple[int, int] = (10, 10),
        hidden: int = 768,
        depth: int = 12,
        heads: int = 12,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        eps: float = 1e-12,
    ):
        super().__init__()
        self.mel_bins, self.max_frames, self.hidden = mel_bins, max_frames, hidden
        self.n_freq = (mel_bins - patch[0]) // stride[0] + 1
        self.n_time = (max_frames - patch[1]) // stride[1] + 1
        if self.n_freq < 1 or self.n_time < 1:
            raise ValueError(f"AST patch {patch} does not fit a {mel_bins} x {max_frames} spectrogram")
        self.patch_embed = nn.Conv2d(1, hidden, kernel_size=patch, stride=stride)  # over (freq, time)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, hidden))
        self.dist_token = nn.Parameter(torch.zeros(1, 1, hidden))
        self.pos_embed = nn.Parameter(torch.zeros(1, 2 + self.n_freq * self.n_time, hidden))
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([TransformerBlock(hidden, heads, mlp_ratio, dropout, eps) for _ in range(depth)])
        self.norm = nn.LayerNorm(hidden, eps=eps)
        self.initialize_weights()

    def initialize_weights(self):
        """Truncated-normal linears / patch conv, small random tokens and positions (pretrained load overwrites)."""
        for m in self.modules():
            if isinstance(m, nn.Linear | nn.Conv2d):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        for p in (self.cls_token, self.dist_token, self.pos_embed):
            nn.init.trunc_normal_(p, std=0.02)

    def forward(self, spec: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """spec (B, max_frames, mel) -> (last_hidden (B, 2+Nf*Nt, D), pooled (B, D)), as HF ASTModel."""
        b = spec.shape[0]
        x = self.patch_embed(spec.transpose(1, 2)[:, None])  # (B, D, Nf, Nt)
        x = x.flatten(2).transpose(1, 2)  # (B, Nf*Nt, D), frequency-major like HF
        x = torch.cat([self.cls_token.expand(b, -1, -1), self.dist_token.expand(b, -1, -1), x], dim=1)
        x = self.drop(x + self.pos_embed)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x, (x[:, 0] + x[:, 1]) / 2

    def frame_features(self, spec: torch.Tensor, n_out: int) -> torch.Tensor:
        """Long spectrogram (B, S, mel) -> per-frame features (B, n_out, D) via overlapping windows (see module doc)."""
        b, s, _ = spec.shape
        win, hop = self.max_frames, max(1, self.max_frames // 2)
        n_win = 1 if s <= win else math.ceil((s - win) / hop) + 1
        total = (n_win - 1) * hop + win
        chunks = F.pad(spec, (0, 0, 0, total - s)).unfold(1, win, hop)  # (B, nW, mel, win)
        chunks = chunks.permute(0, 1, 3, 2).reshape(b * n_win, win, -1)
        tokens, _ = self(chunks)
        tokens = tokens[:, 2:].reshape(b * n_win, self.n_freq, self.n_time, self.hidden).mean(1)  # (B*nW, Nt, D)
        per_frame = F.interpolate(tokens.transpose(1, 2), size=win, mode="linear", align_corners=False)
        # cross-fade: triangular weights that never reach zero, normalised by their overlap-added sum
        w = 1.0 - (torch.arange(win, device=spec.device, dtype=spec.dtype) + 0.5 - win / 2).abs() / (win / 2) + 1e-3
        frames = (per_frame * w).reshape(b, n_win, self.hidden * win).transpose(1, 2)  # (B, D*win, nW)
        out = F.fold(frames, (1, total), (1, win), stride=(1, hop))[:, :, 0]  # (B, D, total)
        norm = F.fold(w[:, None].expand(win, n_win).reshape(1, win, n_win), (1, total), (1, win), stride=(1, hop))
        out = (out / norm[:, :, 0])[:, :, :s]
        if s != n_out:
            out = F.interpolate(out, size=n_out, mode="linear", align_corners=False)
        return out.transpose(1, 2)


def _hf_to_ours(n_layers: int, layout: str) -> dict[str, list[str]]:
    """Our parameter name -> the HF key(s) it is made from (q, k, v are concatenated into one qkv)."""
    m = {
        "patch_embed.weight": ["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.bias": ["embeddings.patch_embeddings.projection.bias"],
        "cls_token": ["embeddings.cls_token"],
        "dist_token": ["embeddings.distillation_token"],
        "pos_embed": ["embeddings.position_embeddings"],
        "norm.weight": ["layernorm.weight"],
        "norm.bias": ["layernorm.bias"],
    }
    for i in range(n_layers):
        if layout == "v5":  # transformers >= 5: layers.i.attention.{q,k,v,o}_proj, mlp.fc1/fc2
            base, att = f"layers.{i}.", f"layers.{i}.attention."
            qkv = [att + "q_proj", att + "k_proj", att + "v_proj"]
            out, fc1, fc2 = att + "o_proj", base + "mlp.fc1", base + "mlp.fc2"
        else:  # transformers 4.x and the published MIT checkpoints: encoder.layer.i.attention.attention.query ...
            base = f"encoder.layer.{i}."
            qkv = [base + "attention.attention." + n for n in ("query", "key", "value")]
            out, fc1, fc2 = base + "attention.output.dense", base + "intermediate.dense", base + "output.dense"
        for sfx in ("weight", "bias"):
            m[f"blocks.{i}.attn.qkv.{sfx}"] = [f"{k}.{sfx}" for k in qkv]
            m[f"blocks.{i}.attn.proj.{sfx}"] = [f"{out}.{sfx}"]
            m[f"blocks.{i}.mlp.fc1.{sfx}"] = [f"{fc1}.{sfx}"]
            m[f"blocks.{i}.mlp.fc2.{sfx}"] = [f"{fc2}.{sfx}"]
            m[f"blocks.{i}.norm1.{sfx}"] = [f"{base}layernorm_before.{sfx}"]
            m[f"blocks.{i}.norm2.{sfx}"] = [f"{base}layernorm_after.{sfx}"]
    return m


def find_hf_ast_file(path) -> str:
    """The safetensors file a user names: the file itself, a snapshot folder holding model.safetensors, or a Hugging
    Face cache folder (models--MIT--ast-...) whose refs/main (else newest snapshot) holds it."""
    path = os.fspath(path)
    if os.path.isfile(path):
        return path
    if not os.path.isdir(path):
        raise CheckpointError(path, "AST weights not found (expected model.safetensors or a folder holding it)")
    if os.path.isfile(os.path.join(path, "model.safetensors")):
        return os.path.join(path, "model.safetensors")
    snaps = os.path.join(path, "snapshots")
    ref = os.path.join(path, "refs", "main")
    names = sorted(os.listdir(snaps), key=lambda n: os.path.getmtime(os.path.join(snaps, n))) if os.path.isdir(snaps) else []
    if os.path.isfile(ref):
        with open(ref) as f:
            names.append(f.read().strip())
    for name in reversed(names):
        cand = os.path.join(snaps, name, "model.safetensors")
        if os.path.isfile(cand):
            return cand
    raise CheckpointError(path, "no model.safetensors in this folder (a snapshot folder or a Hugging Face cache "
                          "folder of the AST holds one; python -m training.fetch_ast downloads it)")


# HF AST config.json field -> what our module has for it
_HF_CONFIG_FIELDS = {
    "hidden_size": lambda m: m.hidden,
    "num_hidden_layers": lambda m: len(m.blocks),
    "num_attention_heads": lambda m: m.blocks[0].attn.heads if len(m.blocks) else None,
    "intermediate_size": lambda m: m.blocks[0].mlp.fc1.out_features if len(m.blocks) else None,
    "num_mel_bins": lambda m: m.mel_bins,
    "max_length": lambda m: m.max_frames,
    "patch_size": lambda m: m.patch_embed.kernel_size[0],
    "frequency_stride": lambda m: m.patch_embed.stride[0],
    "time_stride": lambda m: m.patch_embed.stride[1],
}


def check_hf_ast_config(module: AudioSpectrogramTransformer, weights_file) -> None:
    """When a config.json lies beside the weights, its sizes must be the module's: a mismatch names the field."""
    import json

    cfg_path = os.path.join(os.path.dirname(os.fspath(weights_file)), "config.json")
    if not os.path.isfile(cfg_path):
        return
    try:
        with open(cfg_path) as f:
            hf = json.load(f)
    except (OSError, ValueError) as exc:
        raise CheckpointError(cfg_path, f"unreadable AST config ({exc})") from exc
    for key, ours in _HF_CONFIG_FIELDS.items():
        if key in hf and hf[key] != ours(module):
            raise CheckpointError(cfg_path, f"{key} is {hf[key]!r}, the model's AST has {ours(module)!r}")


def load_pretrained_ast(module: AudioSpectrogramTransformer, path) -> str:
    """find_hf_ast_file + check_hf_ast_config + load_hf_ast_weights; returns the file loaded."""
    file = find_hf_ast_file(path)
    check_hf_ast_config(module, file)
    load_hf_ast_weights(module, file)
    return file


def load_hf_ast_weights(module: AudioSpectrogramTransformer, path) -> list[str]:
    """Load a Hugging Face AST safetensors file (with or without the 'audio_spectrogram_transformer.' prefix,
    transformers 4 or 5 key layout) into `module`; returns the file's keys that were not used (e.g. classifier).

    Raises CheckpointError naming the file and key on a missing file, missing key or shape mismatch. safetensors
    holds raw tensors only, so nothing is unpickled.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(path, "AST weights file not found")
    try:
        raw = load_file(path)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(path, f"not a readable safetensors file ({exc})") from exc
    sd = {(k[len(HF_PREFIX) :] if k.startswith(HF_PREFIX) else k): v for k, v in raw.items()}
    layout = "v5" if any(k.startswith("layers.") for k in sd) else "v4"
    mapping = _hf_to_ours(len(module.blocks), layout)
    own = module.state_dict()
    new, used = {}, set()
    for ours, theirs in mapping.items():
        missing = [k for k in theirs if k not in sd]
        if missing:
            raise CheckpointError(path, f"missing AST key {missing[0]!r} (needed for {ours})")
        value = torch.cat([sd[k] for k in theirs], dim=0) if len(theirs) > 1 else sd[theirs[0]]
        if tuple(value.shape) != tuple(own[ours].shape):
            raise CheckpointError(
                path, f"AST key {theirs[0]!r} has shape {tuple(value.shape)}, the model expects {tuple(own[ours].shape)}"
            )
        new[ours] = value.to(own[ours].dtype)
        used.update(theirs)
    module.load_state_dict(new, strict=True)
    extra_layers = [k for k in sd if k not in used and (k.startswith("layers.") or k.startswith("encoder."))]
    if extra_layers:
        raise CheckpointError(path, f"file has more AST layers than the model ({len(module.blocks)}): {extra_layers[0]!r}")
    return sorted(k for k in sd if k not in used)
