"""Checkpoints: NAME.safetensors (weights and arrays) + NAME.json (config, skeleton, labels, provenance).

Loading never unpickles: tensors come from safetensors, everything else is plain JSON, so a checkpoint from
an untrusted source cannot run code. Every inconsistency is a CheckpointError naming the file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .audio import AUDIO_DIM
from .errors import CheckpointError, ConfigError, SkeletonError
from .sampling import OPTION, check_end_t, check_smooth
from .skeleton import Skeleton, zeggs

FORMAT_VERSION = 1
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "default_model" / "gesture_fast.safetensors"

# Tensor-name prefixes inside the .safetensors file.
_MODEL = "model."
_STATS_MEAN = "stats.mean"
_STATS_STD = "stats.std"
_LABEL_EMB = "labels.embeddings"
_AUDIO = "audio_stats."  # audio_stats.<kind>.mean / .std

# The classifier-free guidance scale on style a checkpoint can recommend (its JSON's "sampling"; 1 = off).
# Generation uses it wherever the caller gives none.
GUIDANCE_KEY = "guidance"
# Guidance scales of removed switches (audio dropout, beat events): older JSON may name them at 1 (off)
REMOVED_GUIDANCE_KEYS = ("audio_guidance", "beat_guidance")
# ... and the timestep the sampling chain stops at (gesture_core.sampling.check_end_t; absent = 0, the whole chain)
END_T_KEY = "end_t"
# ... and how far (s) the generated stroke ends may be retimed onto the speech's onsets (gesture_core.rhythm; 0 = off)
RETIME_KEY = "retime"
# ... and the sd (frames at 60 fps) of the Gaussian the sampled motion is smoothed with over time (0 = off)
SMOOTH_KEY = "smooth"


def json_path_for(path) -> Path:
    """The JSON sidecar that belongs to a .safetensors file (same stem, .json)."""
    return Path(path).with_suffix(".json")


@dataclass
class LoadedModel:
    """A model ready for generation together with everything needed to interpret its inputs and outputs."""

    model: torch.nn.Module
    config: object  # ModelConfig
    stats: object  # features.FeatureStats (pose normalisation)
    skeleton: Skeleton
    labels: list[str] = field(default_factory=list)
    label_embeddings: torch.Tensor | None = None  # (L, D_s) mean style embedding per label
    audio_stats: dict = field(default_factory=dict)  # kind -> FeatureStats, empty when audio is not normalised
    training_info: dict = field(default_factory=dict)
    sampling: dict = field(default_factory=dict)  # recommended guidance scale (absent = 1), end_t, retime
    path: Path | None = None
    format_version: int = FORMAT_VERSION

    @property
    def device(self) -> torch.device:
        p = next(self.model.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    @property
    def diffusion_steps(self) -> int:
        """Timesteps of the model's diffusion: what end_t and steps are checked against."""
        return int(self.model.diffusion.steps)

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    @property
    def preset(self) -> str | None:
        return self.training_info.get("preset") or getattr(self.config, "preset_name", None)

    def to(self, device) -> LoadedModel:
        self.model.to(device)
        if self.label_embeddings is not None:
            self.label_embeddings = self.label_embeddings.to(device)
        return self

    def recommended(self, name: str, given=None):
        """The sampling option `name` (guidance, end_t, retime, smooth): the given value where given (not None,
        passed on as it is for the option's check to judge), else the checkpoint's, else the option's own "names
        none" value (gesture_core.sampling.OPTIONS: guidance 1, the others 0, all off)."""
        if given is not None:
            return given
        o = OPTION[name]
        return o.type(self.sampling.get(name, o.unset))

    def guidance(self, given: float | None = None) -> float:
        return float(self.recommended(GUIDANCE_KEY, given))

    def end_t(self, given: int | None = None) -> int:
        return self.recommended(END_T_KEY, given)

    def retime(self, given: float | None = None) -> float:
        return self.recommended(RETIME_KEY, given)

    def smooth(self, given: float | None = None) -> float:
        return self.recommended(SMOOTH_KEY, given)

    def label_embedding(self, name: str) -> torch.Tensor:
        """(D_s,) mean embedding of a style label; ConfigError listing the known labels otherwise."""
        if self.label_embeddings is None or name not in self.labels:
            known = ", ".join(self.labels) if self.labels else "none (this checkpoint stores no label embeddings)"
            raise ConfigError(f"unknown style label {name!r}; known labels: {known}")
        return self.label_embeddings[self.labels.index(name)]


_WEIGHT_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def _config_to_dict(config) -> dict:
    return config.to_dict() if hasattr(config, "to_dict") else dict(config)


def check_sampling(sampling, config) -> dict:
    """Recommended sampling settings as {key: value} (guidance a float, end_t an int, retime in s, smooth in frames), or ConfigError
    naming the key: unknown keys, values that are not numbers >= 0 (end_t: not a timestep of the model's diffusion;
    retime: not within rhythm.check_retime's range), and a removed guidance scale other than 1 (off)."""
    known = (GUIDANCE_KEY, END_T_KEY, RETIME_KEY, SMOOTH_KEY)
    if not isinstance(sampling, dict):
        raise ConfigError(f"sampling must be an object of {', '.join(known)}, got {sampling!r}")
    out = {}
    cfg = _config_to_dict(config)
    for key, value in sampling.items():
        if key in REMOVED_GUIDANCE_KEYS:
            if value != 1:
                raise ConfigError(f"sampling.{key} = {value!r}: this guidance was removed with the switch it needs; "
                                  "only 1 (off) can be read")
            continue
        if key not in known:
            raise ConfigError(f"unknown sampling key {key!r}; known: {', '.join(known)}")
        if key == END_T_KEY:
            steps = int(cfg.get("diffusion_steps", 1000))
            if isinstance(value, float) and value.is_integer():
                value = int(value)  # JSON written by other tools may carry 40.0
            try:
                out[key] = check_end_t(value, steps)
            except ConfigError as e:
                raise ConfigError(f"sampling.{e}") from None
            continue
        if key == RETIME_KEY:
            from gesture_core.rhythm import check_retime

            out[key] = check_retime(value, f"sampling.{RETIME_KEY}")
            continue
        if key == SMOOTH_KEY:
            out[key] = check_smooth(value, f"sampling.{SMOOTH_KEY}")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
            raise ConfigError(f"sampling.{key} must be a finite number >= 0, got {value!r}")
        out[key] = float(value)
    return out


def save_checkpoint(
    path,
    model: torch.nn.Module,
    config,
    stats,
    skeleton: Skeleton | None = None,
    labels: list[str] | None = None,
    label_embeddings=None,
    audio_stats: dict | None = None,
    training_info: dict | None = None,
    weights_dtype: str = "float32",
    sampling: dict | None = None,
) -> Path:
    """Write PATH (.safetensors) and its .json sidecar; returns the .safetensors path.

    stats: FeatureStats of the pose features; label_embeddings: (L, D_s) aligned with labels;
    audio_stats: optional {kind: FeatureStats} when the model's audio inputs were normalised.
    weights_dtype "float16" stores the model's floating tensors at half size (the bundled model, to stay
    under 30 MB); loading always returns a float32 model. Stats and embeddings stay float32.
    sampling: recommended guidance scales (check_sampling), the defaults of generation with this model.
    """
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        path = path.with_suffix(".safetensors")
    labels = list(labels or [])
    if weights_dtype not in _WEIGHT_DTYPES:
        raise ValueError(f"weights_dtype must be one of {sorted(_WEIGHT_DTYPES)}, got {weights_dtype!r}")
    store = _WEIGHT_DTYPES[weights_dtype]
    sampling = check_sampling(sampling or {}, config)
    tensors: dict[str, torch.Tensor] = {}
    for k, v in model.state_dict().items():
        v = v.detach().to("cpu")
        tensors[_MODEL + k] = (v.to(store) if v.is_floating_point() else v).contiguous().clone()
    tensors[_STATS_MEAN] = torch.as_tensor(np.asarray(stats.mean, dtype=np.float32))
    tensors[_STATS_STD] = torch.as_tensor(np.asarray(stats.std, dtype=np.float32))
    if label_embeddings is not None:
        emb = torch.as_tensor(label_embeddings).detach().to("cpu", torch.float32).contiguous()
        if emb.ndim != 2 or emb.shape[0] != len(labels):
            raise ValueError(f"label_embeddings must be ({len(labels)}, D_s), got {tuple(emb.shape)}")
        tensors[_LABEL_EMB] = emb
    elif labels:
        raise ValueError("labels given without label_embeddings")
    for kind, st in (audio_stats or {}).items():
        tensors[f"{_AUDIO}{kind}.mean"] = torch.as_tensor(np.asarray(st.mean, dtype=np.float32))
        tensors[f"{_AUDIO}{kind}.std"] = torch.as_tensor(np.asarray(st.std, dtype=np.float32))
    meta = {
        "format_version": FORMAT_VERSION,
        "weights_dtype": weights_dtype,
        "config": _config_to_dict(config),
        "skeleton": (skeleton or zeggs()).to_dict(),
        "labels": labels,
        "audio_stats": sorted((audio_stats or {}).keys()),
        "training": dict(training_info or {}),
        "sampling": sampling,
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write both files beside their final names, then rename, so a crash never leaves a half checkpoint.
    tmp_w = path.with_name(path.name + ".tmp")
    tmp_j = json_path_for(path).with_name(json_path_for(path).name + ".tmp")
    save_file(tensors, str(tmp_w), metadata={"format_version": str(FORMAT_VERSION)})
    tmp_j.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_w, path)
    os.replace(tmp_j, json_path_for(path))
    return path


MAX_JSON_BYTES = 16 * 2**20


def read_checkpoint_json(path) -> dict:
    """The JSON sidecar of a checkpoint, checked for presence, syntax and format version."""
    path = Path(path)
    jp = json_path_for(path)
    if not jp.is_file():
        raise CheckpointError(jp, f"checkpoint JSON missing (expected beside {path.name})")
    if jp.stat().st_size > MAX_JSON_BYTES:
        raise CheckpointError(jp, f"checkpoint JSON is {jp.stat().st_size / 2**20:.0f} MiB; a checkpoint's is a few KiB")
    try:
        meta = json.loads(jp.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(jp, f"checkpoint JSON unreadable: {e}") from None
    except RecursionError:
        raise CheckpointError(jp, "checkpoint JSON is nested too deeply to be a checkpoint's") from None
    if not isinstance(meta, dict):
        raise CheckpointError(jp, "checkpoint JSON is not an object")
    ver = meta.get("format_version")
    if ver != FORMAT_VERSION:
        raise CheckpointError(jp, f"unsupported checkpoint format version {ver!r} (this program reads {FORMAT_VERSION})")
    for key in ("config", "skeleton"):
        if key not in meta:
            raise CheckpointError(jp, f"checkpoint JSON lacks {key!r}")
    return meta


_INIT_FUNCTIONS = ("uniform_", "normal_", "trunc_normal_", "constant_", "ones_", "zeros_", "xavier_uniform_",
                   "xavier_normal_", "kaiming_uniform_", "kaiming_normal_", "orthogonal_")


@contextlib.contextmanager
def _initialisation_skipped():
    """torch.nn.init's functions as no-ops while a model whose every weight is then loaded is built: random init is
    wasted there, and on the meta device it would import torch._dynamo (seconds of every process's first load)."""
    saved = {name: getattr(torch.nn.init, name) for name in _INIT_FUNCTIONS}
    try:
        for name in _INIT_FUNCTIONS:
            setattr(torch.nn.init, name, lambda tensor, *args, **kwargs: tensor)
        yield
    finally:
        for name, fn in saved.items():
            setattr(torch.nn.init, name, fn)


def load_checkpoint(path=None, device="cpu") -> LoadedModel:
    """Load a checkpoint (default: the bundled model) onto device, in eval mode."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from .features import FeatureStats
    from .models.gesture_model import GestureModel, ModelConfig

    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        if path.resolve() == DEFAULT_CHECKPOINT:
            raise CheckpointError(path, "the bundled model has not been trained yet (file absent); pass --checkpoint")
        raise CheckpointError(path, "checkpoint file not found")
    meta = read_checkpoint_json(path)
    jp = json_path_for(path)
    try:
        tensors = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(path, f"not a readable safetensors file: {e}") from None
    try:
        config = ModelConfig.from_checkpoint_dict(meta["config"])
    except (ConfigError, TypeError, ValueError, KeyError) as e:
        raise CheckpointError(jp, f"bad model config: {e}") from None
    try:
        skeleton = Skeleton.from_dict(meta["skeleton"])
    except (SkeletonError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(jp, f"bad skeleton: {e}") from None
    try:
        sampling = check_sampling(meta.get("sampling", {}), config)
    except ConfigError as e:
        raise CheckpointError(jp, f"bad sampling defaults: {e}") from None

    with torch.device("meta"), _initialisation_skipped():  # shapes only: a huge config allocates nothing here
        expected = GestureModel(config).state_dict()
    got = {k[len(_MODEL) :]: v for k, v in tensors.items() if k.startswith(_MODEL)}
    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    if missing:
        raise CheckpointError(path, f"missing tensors ({len(missing)}): {_short(missing)}")
    if extra:
        raise CheckpointError(path, f"unexpected tensors ({len(extra)}): {_short(extra)}")
    for k, ref in expected.items():
        if tuple(got[k].shape) != tuple(ref.shape):
            raise CheckpointError(path, f"tensor {k!r} has shape {tuple(got[k].shape)}, the config needs {tuple(ref.shape)}")
    bad = next((k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)
    if bad is not None:
        raise CheckpointError(path, f"tensor {bad!r} holds NaN or infinite values")
    with _initialisation_skipped():
        model = GestureModel(config)
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in got.items()}, strict=True)
    model.eval()

    for key in (_STATS_MEAN, _STATS_STD):
        if key not in tensors:
            raise CheckpointError(path, f"missing tensor {key!r} (pose normalisation)")
    _check_stats(path, "pose normalisation", tensors[_STATS_MEAN], tensors[_STATS_STD], config.pose_dim)
    stats = FeatureStats(tensors[_STATS_MEAN].numpy(), tensors[_STATS_STD].numpy())
    labels = meta.get("labels", [])
    if not isinstance(labels, list) or not all(isinstance(n, str) for n in labels):
        raise CheckpointError(jp, "labels must be a list of names")
    label_emb = tensors.get(_LABEL_EMB)
    if labels and (label_emb is None or tuple(label_emb.shape) != (len(labels), config.style_width)):
        raise CheckpointError(path, f"label embeddings ({tuple(label_emb.shape) if label_emb is not None else 'none'}) "
                              f"do not match the {len(labels)} labels x {config.style_width} style dimensions")
    audio_stats = {}
    kinds = meta.get("audio_stats", [])
    if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
        raise CheckpointError(jp, "audio_stats must be a list of audio feature kinds")
    for kind in kinds:
        m, s = tensors.get(f"{_AUDIO}{kind}.mean"), tensors.get(f"{_AUDIO}{kind}.std")
        if m is None or s is None:
            raise CheckpointError(path, f"missing audio normalisation tensors for {kind!r}")
        _check_stats(path, f"{kind} audio normalisation", m, s, AUDIO_DIM.get(kind))
        audio_stats[kind] = FeatureStats(m.numpy(), s.numpy())
    known = {_STATS_MEAN, _STATS_STD, _LABEL_EMB} | {f"{_AUDIO}{k}.{w}" for k in audio_stats for w in ("mean", "std")}
    stray = sorted(k for k in tensors if not k.startswith(_MODEL) and k not in known)
    if stray:
        raise CheckpointError(path, f"unexpected tensors ({len(stray)}): {_short(stray)}")
    loaded = LoadedModel(
        model=model,
        config=config,
        stats=stats,
        skeleton=skeleton,
        labels=labels,
        label_embeddings=label_emb if labels else None,
        audio_stats=audio_stats,
        training_info=dict(meta.get("training", {})),
        sampling=sampling,
        path=path,
        format_version=meta["format_version"],
    )
    return loaded.to(device)


def _check_stats(path, what: str, mean: torch.Tensor, std: torch.Tensor, dim: int | None) -> None:
    """Normalisation tensors a model can use: 1-D of the model's width, std positive (NaN checked with the rest)."""
    want = (dim,) if dim else tuple(mean.shape)
    if mean.ndim != 1 or tuple(mean.shape) != want or tuple(std.shape) != want:
        raise CheckpointError(path, f"{what}: mean {tuple(mean.shape)} and std {tuple(std.shape)}, the model needs {want}")
    if not bool((std > 0).all()):
        raise CheckpointError(path, f"{what}: std has values <= 0")


def _short(names: list[str], n: int = 5) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names) - n} more)" if len(names) > n else "")
