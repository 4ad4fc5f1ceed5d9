"""Neural components of the paper's framework (audio, style, fusion, DiT) and the GestureModel tying them."""

from gesture_core.models.ast import AudioSpectrogramTransformer, load_hf_ast_weights
from gesture_core.models.audio_encoder import DualStreamAudioEncoder, TimeDomainStream
from gesture_core.models.dit import GestureDiT
from gesture_core.models.fusion import CrossAttentionFusion
from gesture_core.models.gesture_model import PRESETS, GestureModel, ModelConfig
from gesture_core.models.style_encoder import StyleEncoder, kl_divergence

__all__ = [
    "PRESETS",
    "AudioSpectrogramTransformer",
    "CrossAttentionFusion",
    "DualStreamAudioEncoder",
    "GestureDiT",
    "GestureModel",
    "ModelConfig",
    "StyleEncoder",
    "TimeDomainStream",
    "kl_divergence",
    "load_hf_ast_weights",
]
