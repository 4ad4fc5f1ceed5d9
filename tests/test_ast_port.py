"""Our AST reproduces transformers.ASTModel from its safetensors weights (both key layouts, with/without prefix)."""

from __future__ import annotations

import pytest
import torch

from gesture_core.errors import CheckpointError
from gesture_core.models.ast import AudioSpectrogramTransformer, load_hf_ast_weights

transformers = pytest.importorskip("transformers", reason="transformers is not installed (dev extra)")
safetensors_torch = pytest.importorskip("safetensors.torch")

SMALL = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=128, max_length=64,
             num_mel_bins=32, patch_size=16, frequency_stride=10, time_stride=10)  # fmt: skip


def _hf_model():
    torch.manual_seed(0)
    model = transformers.ASTModel(transformers.ASTConfig(**SMALL)).eval()
    with torch.no_grad():  # HF zero-initialises the tokens and positions; randomise so the test can see them
        for p in (model.embeddings.cls_token, model.embeddings.distillation_token, model.embeddings.position_embeddings):
            p.normal_(0, 0.5)
    return model


def _ours():
    return AudioSpectrogramTransformer(
        mel_bins=SMALL["num_mel_bins"], max_frames=SMALL["max_length"], patch=(16, 16), stride=(10, 10),
        hidden=SMALL["hidden_size"], depth=SMALL["num_hidden_layers"], heads=SMALL["num_attention_heads"],
        mlp_ratio=SMALL["intermediate_size"] / SMALL["hidden_size"], eps=1e-12,
    ).eval()  # fmt: skip


def _v4_names(sd):
    """Rename transformers-5 keys to the 4.x layout that the published MIT checkpoint files use."""
    out = {}
    for k, v in sd.items():
        if k.startswith("layers."):
            i, rest = k.split(".", 2)[1:]
            rest = (rest.replace("attention.q_proj", "attention.attention.query")
                    .replace("attention.k_proj", "attention.attention.key")
                    .replace("attention.v_proj", "attention.attention.value")
                    .replace("attention.o_proj", "attention.output.dense")
                    .replace("mlp.fc1", "intermediate.dense").replace("mlp.fc2", "output.dense"))  # fmt: skip
            k = f"encoder.layer.{i}.{rest}"
        out[k] = v
    return out


@pytest.mark.parametrize("layout, prefix", [("v5", ""), ("v5", "audio_spectrogram_transformer."), ("v4", "")])
def test_matches_hf_ast(tmp_path, layout, prefix):
    hf = _hf_model()
    sd = {k: v.contiguous() for k, v in hf.state_dict().items()}
    assert any(k.startswith("layers.") for k in sd), "transformers changed its AST key layout"
    if layout == "v4":
        sd = _v4_names(sd)
    path = tmp_path / "ast.safetensors"
    extra = {"classifier.dense.weight": torch.zeros(3, SMALL["hidden_size"])}
    safetensors_torch.save_file({prefix + k: v for k, v in {**sd, **extra}.items()}, str(path))
    ours = _ours()
    unused = load_hf_ast_weights(ours, path)
    assert unused == ["classifier.dense.weight"]
    x = torch.randn(3, SMALL["max_length"], SMALL["num_mel_bins"])
    with torch.no_grad():
        ref = hf(input_values=x)
        hidden, pooled = ours(x)
    assert hidden.shape == ref.last_hidden_state.shape
    assert torch.allclose(hidden, ref.last_hidden_state, atol=1e-5)
    assert torch.allclose(pooled, ref.pooler_output, atol=1e-5)


def test_checkpoint_errors(tmp_path):
    hf = _hf_model()
    sd = {k: v.contiguous() for k, v in hf.state_dict().items()}
    with pytest.raises(CheckpointError, match="not found"):
        load_hf_ast_weights(_ours(), tmp_path / "nope.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00\x01 not a safetensors file")
    with pytest.raises(CheckpointError, match="safetensors"):
        load_hf_ast_weights(_ours(), bad)
    missing = tmp_path / "missing.safetensors"
    safetensors_torch.save_file({k: v for k, v in sd.items() if "layers.1.mlp.fc2" not in k}, str(missing))
    with pytest.raises(CheckpointError, match=r"layers\.1\.mlp\.fc2"):
        load_hf_ast_weights(_ours(), missing)
    wrong = tmp_path / "wrong.safetensors"
    sd2 = dict(sd)
    sd2["embeddings.position_embeddings"] = torch.zeros(1, 7, SMALL["hidden_size"])
    safetensors_torch.save_file(sd2, str(wrong))
    with pytest.raises(CheckpointError, match="position_embeddings.*shape"):
        load_hf_ast_weights(_ours(), wrong)
    deeper = tmp_path / "deeper.safetensors"
    sd3 = dict(sd)
    sd3["layers.2.mlp.fc1.weight"] = sd["layers.0.mlp.fc1.weight"].clone()
    safetensors_torch.save_file(sd3, str(deeper))
    with pytest.raises(CheckpointError, match="more AST layers"):
        load_hf_ast_weights(_ours(), deeper)


def test_fbank_matches_the_feature_extractor_the_ast_was_trained_with(tmp_path):
    """kaldi_fbank gives the pretrained AST the input Hugging Face's ASTFeatureExtractor makes (Kaldi fbank,
    Hann window, samples in [-1, 1], AudioSet mean/std): a 16-bit scale or a Povey window shifts every value."""
    import numpy as np
    from test_generate import speech_like

    from gesture_core.audio import kaldi_fbank

    wave = speech_like(2.0).astype(np.float32)
    ref = transformers.ASTFeatureExtractor()(wave, sampling_rate=16000, return_tensors="np")["input_values"][0]
    ours = kaldi_fbank(wave)
    assert ours.shape == (198, 128)
    assert np.abs(ours - ref[: len(ours)]).max() < 1e-4
