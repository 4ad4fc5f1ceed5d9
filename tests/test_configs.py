"""Every config in training/configs trains: 2 steps on a tiny corpus the test makes (CPU), a checkpoint, a resume
to step 3, and a few frames sampled from the checkpoint. A config that can no longer train fails here."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_prepare import make_fake_dataset

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "training" / "configs").glob("*.json"))

# CPU sizes for a test run: what every config gets (its schedule, losses, layout and switches stay its own)
SMALL_RUN = ["steps=3", "stop_after=2", "batch_size=2", "style_min=32", "style_max=48", 'device="cpu"', "num_workers=0",
             "log_every=1", "eval_every=2", "eval_batches=1", "ckpt_every=100", "label_windows=1", "progress=false",
             "max_minutes=0", "threads=0"]  # fmt: skip
# the paper preset's sizes, shrunk: the pretrained-AST layout (128-bin fbank, 16x16 patches at stride 10), eps
# prediction and the rest of its switches stay; the AST is the fake snapshot's size
PAPER_SMALL = ["model.ast_frames=64", "model.ast_hidden=32", "model.ast_depth=2", "model.ast_heads=2", "model.d_audio=32",
               "model.d_style=16", "model.style_hidden=32", "model.style_depth=1", "model.style_heads=2",
               "model.d_cond=32", "model.fusion_hidden=32", "model.fusion_self_layers=1", "model.fusion_cross_layers=1",
               "model.fusion_heads=2", "model.style_tokens=2", "model.hidden=64", "model.depth=2", "model.heads=2",
               "model.mlp_ratio=2.0", "model.frame_dim=32", "model.window=48", "model.seed_frames=8",
               "model.max_frames=256", "model.audio_channels=[8,16,16,32]"]  # fmt: skip
SNAPSHOT_AST = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128, max_length=64,
                    num_mel_bins=128, patch_size=16, frequency_stride=10, time_stride=10)  # fmt: skip


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path_factory.mktemp("zeggs_src_cfg"))
    out = tmp_path_factory.mktemp("prep_cfg") / "prepared"
    prepare(src, out, log=lambda *a: None)
    return out


def make_hf_snapshot(folder: Path, seed: int = 0, **sizes) -> dict[str, torch.Tensor]:
    """A Hugging Face snapshot of an AST (config.json + model.safetensors in the audio-classification layout the MIT
    checkpoint has, classifier included) with random weights; returns the encoder's tensors by HF name."""
    from safetensors.torch import save_file

    torch.manual_seed(seed)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = {"model_type": "audio-spectrogram-transformer", "layer_norm_eps": 1e-12, **SNAPSHOT_AST, **sizes}
    d, n, inner = cfg["hidden_size"], cfg["num_hidden_layers"], cfg["intermediate_size"]
    n_f = (cfg["num_mel_bins"] - cfg["patch_size"]) // cfg["frequency_stride"] + 1
    n_t = (cfg["max_length"] - cfg["patch_size"]) // cfg["time_stride"] + 1
    t = {"embeddings.cls_token": (1, 1, d), "embeddings.distillation_token": (1, 1, d),
         "embeddings.position_embeddings": (1, 2 + n_f * n_t, d),
         "embeddings.patch_embeddings.projection.weight": (d, 1, cfg["patch_size"], cfg["patch_size"]),
         "embeddings.patch_embeddings.projection.bias": (d,), "layernorm.weight": (d,), "layernorm.bias": (d,)}
    for i in range(n):
        b = f"encoder.layer.{i}."
        for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value",
                     "attention.output.dense"):
            t[b + name + ".weight"], t[b + name + ".bias"] = (d, d), (d,)
        t[b + "intermediate.dense.weight"], t[b + "intermediate.dense.bias"] = (inner, d), (inner,)
        t[b + "output.dense.weight"], t[b + "output.dense.bias"] = (d, inner), (d,)
        for ln in ("layernorm_before", "layernorm_after"):
            t[b + ln + ".weight"], t[b + ln + ".bias"] = (d,), (d,)
    tensors = {k: 0.1 * torch.randn(shape) for k, shape in t.items()}
    save_file({**{"audio_spectrogram_transformer." + k: v for k, v in tensors.items()},
               "classifier.dense.weight": torch.zeros(527, d), "classifier.dense.bias": torch.zeros(527)},
              str(folder / "model.safetensors"))  # fmt: skip
    (folder / "config.json").write_text(json.dumps(cfg))
    return tensors


def _overrides(path: Path, corpus: Path, out: Path, snapshot: Path) -> list[str]:
    ov = [f"data={json.dumps(str(corpus))}", f"out={json.dumps(str(out))}", *SMALL_RUN]
    preset = json.loads(path.read_text()).get("model", {}).get("preset", "fast")
    if preset == "paper":
        ov += PAPER_SMALL + [f"ast_weights={json.dumps(str(snapshot))}", "ast_frozen_steps=2"]
    return ov


@pytest.mark.slow
@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_trains_resumes_and_samples(path, corpus, tmp_path):
    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.generate import StyleSpec, generate
    from training.train import load_config, train

    snapshot = tmp_path / "ast"
    make_hf_snapshot(snapshot)
    ov = _overrides(path, corpus, tmp_path / "run", snapshot)
    first = train(load_config(path, ov))
    assert first["step"] == 2 and all(np.isfinite(first["losses"]))
    resumed = train(load_config(path, ov), resume=True)
    assert resumed["step"] == 3
    rows = [r for r in csv.DictReader((tmp_path / "run" / "log.csv").open()) if r.get("total")]
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert all(float(r["steps_per_s"]) > 0 and float(r["samples_per_s"]) > 0 for r in rows)
    loaded = load_checkpoint(tmp_path / "run" / "final.safetensors")
    assert loaded.training_info["steps"] == 3
    wave = (0.1 * np.sin(np.arange(8000) / 16000 * 2 * np.pi * 180)).astype(np.float32)
    motion = generate(wave, StyleSpec(label=loaded.labels[0]), checkpoint=loaded, sampler="ddim", steps=2)
    assert motion.n_frames == 30 and np.isfinite(motion.rotations).all()

