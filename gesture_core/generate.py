"""Speech (+ style) -> motion for audio of any length, over overlapping windows.

How a clip is generated:
- Windows of W frames start every W - J frames (J = JOIN_FRAMES shared frames) and are denoised together: at
  every sampler step each window's clean estimate is computed, the estimates are averaged over the shared
  frames with smoothstep weights (window_tapers), and the step is taken on the whole clip, so neighbouring
  windows agree on their joins from the first, noisiest step on. (The paper samples window by window, each
  conditioned on the last frames of the one before; our model follows such seed frames hardly at all, and
  the joins lurched: see README, 'Where we depart'.) A first pose, when given, is frame 0 of the estimate
  at every step and the first S frames crossfade from it into the generated motion.
- Audio features and embeddings are computed per window (with a margin of context on both sides) and the
  network sees JOINT_BATCH windows at a time, so memory stays bounded by that batch plus the clip's own
  features and conditions; the root is integrated once over the whole feature sequence, so it continues
  across windows.
- Style: an example clip (encoded by the model's style VAE; temperature scales the posterior spread, 0 =
  its mean), a stored label embedding, a blend of two styles (linear interpolation of embeddings), or a
  StyleSchedule whose per-frame embedding moves between keys with a smoothstep transition. Classifier-free
  guidance mixes the noise predictions with the style and with the model's null style (`guidance`, one batched
  network call per step for both); None is the checkpoint's recommended scale (LoadedModel.guidance).
- End of the chain: `end_t` > 0 stops sampling at that timestep and keeps its clean estimate (the last
  light-noise steps added stops of their own; gesture_core.diffusion, above guidance()); None = the
  checkpoint's recommendation (LoadedModel.end_t), 0 where it names none.
- Retiming: `retime` > 0 (s) moves the generated stroke ends onto the speech's onsets by a bounded time warp
  (gesture_core.rhythm: no stroke end moves further than that, the playback rate stays within 1.5x either way, the
  poses are kept); GenerationResult.timing holds the warp. None = the checkpoint's recommendation
  (LoadedModel.retime), 0 (off) where it names none.
- Determinism: one torch.Generator seeded from `seed` drives the diffusion noise, a second one the style
  sampling; on CPU the same seed gives the same motion bit for bit.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import audio as audio_mod
from . import rhythm
from .diffusion import guidance as guide
from .errors import Cancelled, ConfigError, SkeletonError
from .motion import Motion
from .sampling import SamplingOptions, check_blend_weight
from .skeleton import Skeleton

FPS = 60
MIN_STYLE_FRAMES = 60  # one second: shorter examples carry too little of a style to encode
MAX_STYLE_SECONDS = 60  # longer examples are cut: a minute shows a style, and memory stays bounded at any frame rate
AUDIO_CONTEXT = 30  # frames of audio context either side of a window (0.5 s)
SCHEDULE_ANCHOR = 8  # frames between exactly fused style embeddings inside a schedule transition
# Frames consecutive windows share (0.67 s). Measured on the bundled model (6 clips of 8 s, 20-frame blocks): with
# 20 shared frames the fastest block of head motion was 2.7 cm/s (median 1.6; ground truth 1.7 and 1.3), with 40
# 2.0 (1.5), with 80 no better (2.1); 40 costs 1.17x the windows of 20.
JOIN_FRAMES = 40
JOINT_BATCH = 16  # windows per network call, so memory stays bounded for long clips


# --------------------------------------------------------------------------------------------- styles


@dataclass
class StyleSpec:
    """One style: an example clip (BVH path or Motion, optional [start, end) frame range) or a label;
    optionally blended with a second StyleSpec: embedding = (1 - blend_weight) * self + blend_weight * blend."""

    clip: str | os.PathLike | Motion | None = None
    frame_range: tuple[int, int] | None = None
    label: str | None = None
    blend: StyleSpec | None = None
    blend_weight: float = 0.0

    def __post_init__(self):
        if (self.clip is None) == (self.label is None):
            raise ConfigError("a style needs exactly one of an example clip or a label")
        self.blend_weight = check_blend_weight(self.blend_weight)
        if self.frame_range is not None:
            a, b = (int(v) for v in self.frame_range)
            self.frame_range = (a, b)

    @classmethod
    def example(cls, clip, start: int | None = None, end: int | None = None) -> StyleSpec:
        rng = None if start is None and end is None else (int(start or 0), int(end) if end is not None else -1)
        return cls(clip=clip, frame_range=rng)

    @classmethod
    def from_label(cls, name: str) -> StyleSpec:
        return cls(label=name)

    def blended(self, other: StyleSpec, weight: float) -> StyleSpec:
        return StyleSpec(self.clip, self.frame_range, self.label, other, weight)


@dataclass
class StyleSchedule:
    """Styles that change over time: keys[i] = (time_s, style) holds from time_s on (the first from 0 s).

    Each change is a smoothstep transition of `transition` seconds centred on its time.
    """

    keys: Sequence[tuple[float, StyleSpec]]
    transition: float = 1.0

    def __post_init__(self):
        if not self.keys:
            raise ConfigError("a style schedule needs at least one key")
        self.keys = sorted(((float(t), s) for t, s in self.keys), key=lambda k: k[0])
        if self.transition < 0:
            raise ConfigError(f"transition must be >= 0 s, got {self.transition}")

    def weights(self, frames: np.ndarray, fps: float = FPS) -> np.ndarray:
        """(len(frames), K) convex weights of the keys at each frame."""
        t = np.asarray(frames, dtype=np.float64) / fps
        w = np.zeros((len(t), len(self.keys)))
        w[:, 0] = 1.0
        for k in range(1, len(self.keys)):
            tk = self.keys[k][0]
            if self.transition > 0:
                s = _smoothstep((t - (tk - self.transition / 2)) / self.transition)
            else:
                s = (t >= tk).astype(np.float64)
            w *= (1.0 - s)[:, None]
            w[:, k] += s
        return w


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ----------------------------------------------------------------------------------- style features


def to_model_skeleton(motion: Motion, where: str, skeleton: Skeleton) -> Motion:
    """The motion on the model's skeleton (joints reordered by name), or SkeletonError naming missing joints."""
    names = motion.skeleton.names
    if names == skeleton.names:
        return motion
    missing = motion.skeleton.missing_joints(skeleton.names)
    if missing:
        shown = ", ".join(missing[:8]) + (f", ... ({len(missing) - 8} more)" if len(missing) > 8 else "")
        raise SkeletonError(
            f"{where}: not the {skeleton.n_joints}-joint ZeroEGGS skeleton; {len(missing)} joint(s) missing: {shown}"
        )
    idx = [names.index(n) for n in skeleton.names]
    for j, p in enumerate(skeleton.parents):
        fp = motion.skeleton.parents[idx[j]]
        if (p < 0) != (fp < 0) or (p >= 0 and names[fp] != skeleton.names[p]):
            raise SkeletonError(f"{where}: joint {skeleton.names[j]!r} has a different parent than in the ZeroEGGS skeleton")
    return Motion(skeleton, motion.fps, motion.positions[:, idx], motion.rotations[:, idx])


def _resample_motion(motion: Motion, fps: float) -> Motion:
    """Linear positions and slerped rotations at a new frame rate (same duration)."""
    if abs(motion.fps - fps) < 1e-6:
        return motion
    n = max(1, int(round((motion.n_frames - 1) * fps / motion.fps)) + 1)
    return motion.at_frames(np.arange(n) * motion.fps / fps, fps=fps)


class StyleTrimmed(UserWarning):
    """A style example (or its range) longer than MAX_STYLE_SECONDS: only its first MAX_STYLE_SECONDS are used."""


def load_style_motion(clip, frame_range=None, skeleton: Skeleton | None = None, min_frames: int = MIN_STYLE_FRAMES):
    """A style example as a 60 fps, facing-normalised Motion on the ZeroEGGS skeleton.

    frame_range = (start, end) in the clip's own frames, end exclusive (-1 = to the end). Raises BVHError,
    SkeletonError or ConfigError (range outside the clip or shorter than min_frames) naming the file; warns
    StyleTrimmed when the example is cut to its first MAX_STYLE_SECONDS.
    """
    from .bvh import read_bvh
    from .features import normalize_facing
    from .skeleton import zeggs

    skeleton = skeleton or zeggs()
    where = os.fspath(clip) if not isinstance(clip, Motion) else "<style motion>"
    motion = read_bvh(clip) if not isinstance(clip, Motion) else clip
    motion = to_model_skeleton(motion, where, skeleton)
    if frame_range is not None:
        a, b = frame_range
        b = motion.n_frames if b == -1 else b
        if not (0 <= a < b <= motion.n_frames):
            raise ConfigError(f"{where}: style range {a}..{frame_range[1]} lies outside the clip's {motion.n_frames} frames")
        motion = motion.slice(a, b)
    keep = max(1, int(round(MAX_STYLE_SECONDS * motion.fps)))  # cut before resampling, which allocates
    if motion.n_frames > keep:
        warnings.warn(f"{where}: style example is {motion.n_frames / motion.fps:.1f} s long; only its first "
                      f"{MAX_STYLE_SECONDS} s are used", StyleTrimmed, stacklevel=2)
        motion = motion.slice(0, keep)
    motion = _resample_motion(motion, FPS)
    if motion.n_frames < min_frames:
        raise ConfigError(
            f"{where}: style example too short: {motion.n_frames} frames at {FPS} fps, need at least {min_frames}"
        )
    return normalize_facing(motion)


def style_features(clip, frame_range=None, skeleton: Skeleton | None = None, root_joint: str | None = None) -> np.ndarray:
    """(Ts, D) unnormalised pose features of a style example (see load_style_motion), rooted at root_joint
    (default features.ROOT_JOINT; pass the model's ModelConfig.root_joint)."""
    from .features import ROOT_JOINT, motion_to_features

    return motion_to_features(load_style_motion(clip, frame_range, skeleton), root_joint or ROOT_JOINT)


# ---------------------------------------------------------------------------------------- embeddings


def _model_device(model) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


@torch.no_grad()
def style_embedding(loaded, style: StyleSpec, temperature: float = 1.0, generator: torch.Generator | None = None):
    """(D_s,) embedding of a StyleSpec: drawn from the example's VAE posterior (mu + temperature * sigma * n,
    temperature 0 = mu exactly) or the stored label mean; a blend interpolates the two embeddings linearly. An
    embedding already drawn (a tensor) is passed through, so a long take draws its style once."""
    if isinstance(style, torch.Tensor):
        return style.to(_model_device(loaded.model)).reshape(-1)
    if style.label is not None:
        e = loaded.label_embedding(style.label).to(_model_device(loaded.model))
    else:
        feats = style_features(style.clip, style.frame_range, loaded.skeleton, loaded.config.root_joint)
        dev = _model_device(loaded.model)
        x = torch.as_tensor(np.asarray(loaded.stats.normalize(feats), dtype=np.float32), device=dev)[None]
        t = float(temperature)
        e, _, _ = loaded.model.encode_style(x, sample=t > 0, temperature=t, generator=generator)
        e = e[0]
    if style.blend is not None:
        e2 = style_embedding(loaded, style.blend, temperature, generator)
        w = float(style.blend_weight)
        e = (1.0 - w) * e + w * e2
    return e


# --------------------------------------------------------------------------------------------- audio


class _AudioSource:
    """Per-window audio features, computed on demand so a long clip is never encoded at once."""

    def __init__(self, audio, kinds):
        self.kinds = tuple(kinds)
        self.features = None
        self.wave = None
        if isinstance(audio, audio_mod.AudioFeatures):
            self.features = audio
            self.n_frames = audio.n_frames
            self.wave = audio.wave
            if "fbank" in self.kinds and self.wave is None:
                raise ConfigError("this model reads the 100 fps fbank of the waveform: pass the audio as a file or "
                                  "waveform, or AudioFeatures that carry their wave")
        elif isinstance(audio, (str, os.PathLike)):
            self.wave = audio_mod.load_audio(audio)
            self.n_frames = audio_mod.n_frames_for(len(self.wave), audio_mod.SAMPLE_RATE, FPS)
        else:  # an in-memory 16 kHz waveform
            self.wave = audio_mod.load_audio_array(np.asarray(audio), audio_mod.SAMPLE_RATE)
            self.n_frames = audio_mod.n_frames_for(len(self.wave), audio_mod.SAMPLE_RATE, FPS)

    def window(self, a: int, b: int) -> dict[str, np.ndarray]:
        """{kind: (b - a, dim)} for frames a..b-1; frames outside the clip are silence."""
        if self.features is not None:
            out = {"fbank": audio_mod.fbank_window(self.wave, a, b)} if "fbank" in self.kinds else {}
            for k in self.kinds:
                if k == "fbank":
                    continue
                arr = self.features.as_array(k)
                lo, hi = max(a, 0), min(b, arr.shape[0])
                silent = audio_mod.silence(k, arr.shape[1])
                win = np.broadcast_to(silent, (b - a, arr.shape[1])).copy()
                if hi > lo:
                    win[lo - a : hi - a] = arr[lo:hi]
                out[k] = win
            return out
        return audio_mod.window_features(self.wave, a, b, self.kinds, FPS)

    def log_mel(self) -> np.ndarray:
        """(F, n_mels) log-mel of the whole clip at 60 fps: what the speech's onsets are found in (rhythm)."""
        if self.features is not None:
            return np.asarray(self.features.mel)
        return audio_mod.log_mel_frames(self.wave, audio_mod.frame_centres(self.n_frames))


# ----------------------------------------------------------------------------------------- generation


@dataclass
class GenerationResult:
    motion: Motion
    features: np.ndarray  # (F, D) unnormalised pose features, the ones the motion was integrated from
    windows: list[tuple[int, int]] = field(default_factory=list)  # [start, stop) of each window, in frames
    overlap: int = 0  # frames that consecutive windows share
    # (F,) the frame of the sampled motion shown at each frame (rhythm.retime_to_speech); None = not retimed
    timing: np.ndarray | None = None
    sampled: Motion | None = None  # the motion as sampled, before retiming (None = not retimed)


def window_starts(n_frames: int, window: int, overlap: int) -> list[int]:
    """Start frame of every window: a hop of window - overlap, enough windows to cover n_frames."""
    hop = window - overlap
    if hop <= 0:
        raise ConfigError(f"window ({window}) must be longer than the overlap ({overlap})")
    if n_frames <= window:
        return [0]
    return [k * hop for k in range(1 + math.ceil((n_frames - window) / hop))]


def join_frames(window: int) -> int:
    """Frames consecutive windows share: JOIN_FRAMES, at most half a window."""
    return min(JOIN_FRAMES, window // 2)


def window_tapers(n_windows: int, window: int, overlap: int) -> np.ndarray:
    """(n, W, 1) weights of each window's frames in the joint estimate: 1 inside, a smoothstep across each overlap
    (rising into a window, falling out of it; none at the clip's ends), so the weights of every frame sum to 1."""
    w = np.ones((n_windows, window, 1), np.float32)
    if overlap and n_windows > 1:
        rise = _smoothstep((np.arange(overlap) + 0.5) / overlap)[:, None]
        w[1:, :overlap] = rise
        w[:-1, window - overlap :] = 1.0 - rise
    return w


def crossfade(prev_tail: np.ndarray, new_head: np.ndarray) -> np.ndarray:
    """Blend S frames from one motion (weight 1 -> 0) into another (0 -> 1), e.g. a held first pose into the
    generated start."""
    s = prev_tail.shape[0]
    w = _smoothstep((np.arange(s) + 1.0) / (s + 1.0))[:, None]
    return (1.0 - w) * prev_tail + w * new_head


_CACHE: dict = {}


def resolve_checkpoint(checkpoint, device=None):
    """A LoadedModel from a LoadedModel, a path or None (the bundled model); paths are cached by mtime."""
    from .checkpoint import DEFAULT_CHECKPOINT, LoadedModel, load_checkpoint

    dev = resolve_device(device)
    if isinstance(checkpoint, LoadedModel):
        return checkpoint.to(dev) if device is not None else checkpoint
    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    key = (str(path.resolve()), str(dev))
    mtime = path.stat().st_mtime_ns if path.is_file() else None
    hit = _CACHE.get(key)
    if hit is not None and hit[0] == mtime:
        return hit[1]
    loaded = load_checkpoint(path, device=dev)
    _CACHE.clear()
    _CACHE[key] = (mtime, loaded)
    return loaded


def resolve_device(device) -> torch.device:
    if device is None or str(device) == "cpu":
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device must be cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be cpu, cuda or cuda:N, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("CUDA was requested but is not available on this machine (use --device cpu)")
    return dev


def model_geometry(cfg) -> tuple[int, int, tuple[str, ...]]:
    """(window W, seed frames S, audio feature kinds the model reads) of a ModelConfig."""
    return int(cfg.window), int(cfg.seed_frames), cfg.audio_kinds


def _diffusion_for(loaded):
    return loaded.model.diffusion


MAX_SEED = 2**63 - 1  # torch generators take 64-bit seeds; the style stream adds a small offset


def check_seed(seed, what: str = "seed") -> int:
    """A seed as an int, or ConfigError naming it: an integer from 0 to 2**63 - 1."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"{what} must be an integer from 0 to 2**63 - 1, got {seed!r}")
    return int(seed)


def sampling_options(options: SamplingOptions | None = None, **fields) -> SamplingOptions:
    """`options`, or SamplingOptions(**fields) where the caller gave the fields as keywords (generate(...,
    sampler="ddim")); both at once would leave one of them unused, so that is a ConfigError."""
    given = {k: v for k, v in fields.items() if v is not None}
    if options is None:
        return SamplingOptions(**given)
    if given:
        raise ConfigError(f"give the sampling options either as options or as keywords, not both ({', '.join(given)})")
    return options


@torch.no_grad()
def generate_result(
    audio,
    style: StyleSpec | StyleSchedule | torch.Tensor | None = None,
    checkpoint=None,
    seed: int = 0,
    sampler: str | None = None,
    steps: int | None = None,
    guidance: float | None = None,
    temperature: float | None = None,
    first_pose=None,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    device=None,
    eta: float = 0.0,
    end_t: int | None = None,
    retime: float | None = None,
    smooth: float | None = None,
    keep: tuple[np.ndarray, np.ndarray] | None = None,
    options: SamplingOptions | None = None,
) -> GenerationResult:
    """generate() plus the per-frame features and window layout (see the module docstring)."""
    from .features import features_to_motion, motion_to_features, smooth_over_time

    opts = sampling_options(options, sampler=sampler, steps=steps, guidance=guidance, temperature=temperature,
                            end_t=end_t, retime=retime, smooth=smooth)
    seed = check_seed(seed)
    loaded = resolve_checkpoint(checkpoint, device)
    opts = opts.validate(loaded)
    sampler, guidance, temperature, end_t, retime, smooth = (opts.sampler, opts.guidance, opts.temperature, opts.end_t,
                                                             opts.retime, opts.smooth)
    model = loaded.model
    dev = _model_device(model)
    diffusion = _diffusion_for(loaded)
    n_steps = opts.steps
    W, S, kinds = model_geometry(loaded.config)
    if style is None:
        raise ConfigError("a style is required (an example clip, a label, or a schedule)")

    gen_noise = torch.Generator(device=dev).manual_seed(int(seed))
    gen_style = torch.Generator(device=dev).manual_seed(int(seed) + 0x5EED)
    if isinstance(style, StyleSchedule):
        schedule = style
        keys = torch.stack([style_embedding(loaded, s, temperature, gen_style) for _, s in schedule.keys])
    elif isinstance(style, StyleSpec):
        schedule, keys = None, style_embedding(loaded, style, temperature, gen_style)[None]
    else:
        schedule, keys = None, torch.as_tensor(style, dtype=torch.float32, device=dev).reshape(1, -1)

    seed_first = None
    if first_pose is not None:
        seed_first = _first_pose_seed(first_pose, loaded, S)
    src = _AudioSource(audio, kinds)
    F = src.n_frames
    D = int(np.asarray(loaded.stats.mean).shape[-1])
    keep_x = None
    if keep is not None:  # frames given (a take continued or mended): pinned in every clean estimate, then copied
        if first_pose is not None:
            raise ConfigError("give a first pose or frames to keep, not both")
        keep_at, keep_f = np.asarray(keep[0], dtype=np.int64).ravel(), np.asarray(keep[1], dtype=np.float32)
        if keep_f.ndim != 2 or keep_f.shape != (len(keep_at), D):
            raise ConfigError(f"kept frames must be (frames, {D}) features, one row per frame index, got {keep_f.shape} "
                              f"for {len(keep_at)} indices")
        if not 0 < len(keep_at) < F or len(np.unique(keep_at)) != len(keep_at) or keep_at.min() < 0 or keep_at.max() >= F:
            raise ConfigError(f"kept frames must be distinct frames of the clip's {F}, fewer than all of them")
        keep_x = torch.as_tensor(np.asarray(loaded.stats.normalize(keep_f), dtype=np.float32), device=dev)

    J = join_frames(W)
    starts = window_starts(F, W, J)
    # a model with a pose basis is sampled in its coordinates: 7x fewer values per frame than the features, and
    # nothing is lost, since the network discards what lies outside the basis and its estimates lie inside it
    basis = model.dit.basis if loaded.config.latent_dim else None
    D_x = int(basis.shape[1]) if basis is not None else D
    L = starts[-1] + W  # frames covered by the windows, cut to F at the end
    if cancel is not None and cancel():
        raise Cancelled("generation cancelled")
    guided = guidance != 1.0
    c_all, c_null = _window_conditions(loaded, src, starts, W, keys, schedule, dev, guided)
    taper = torch.as_tensor(window_tapers(len(starts), W, J), dtype=c_all.dtype, device=dev)  # (n, W, 1)
    pin = None
    if seed_first is not None or keep_x is not None:  # pinned frames of the clean estimate at every step
        at = torch.as_tensor(keep_at if keep_x is not None else [0], device=dev)
        given = seed_first if keep_x is None else keep_x
        pin = torch.zeros(1, L, 1, device=dev)
        pin[0, at] = 1.0
        seed_full = torch.zeros(1, L, D_x, device=dev)
        if keep_x is None:
            seed_full[0, : len(given)] = given if basis is None else given @ basis
        else:
            seed_full[0, at] = given if basis is None else given @ basis

    def denoise(xs, t, c, cn):
        """eps (B, W, D) for windows xs, guided against the null style's condition cn (None: unguided)."""
        lat = basis is not None
        if cn is None:
            return model.denoise(xs, t, c, latent=lat)
        eps_c, eps_n = model.denoise(torch.cat([xs] * 2), torch.cat([t] * 2), torch.cat([c, cn]), latent=lat).chunk(2)
        return guide(eps_n, eps_c, guidance)

    def model_fn(x_t, t):
        """eps for the whole clip (1, L, D or basis k): every window denoised (JOINT_BATCH at a time), the clean estimates
        averaged over the overlaps with the tapers, eps derived from that one estimate."""
        xs = torch.stack([x_t[0, a : a + W] for a in starts])
        x0 = torch.zeros_like(x_t[0])
        for i in range(0, len(starts), JOINT_BATCH):
            if cancel is not None and cancel():  # a step of a long clip is many batches: stay responsive
                raise Cancelled("generation cancelled")
            sl = slice(i, i + JOINT_BATCH)
            tt = t[:1].expand(xs[sl].shape[0])
            est = diffusion.predict_x0(xs[sl], tt, denoise(xs[sl], tt, c_all[sl], None if c_null is None else c_null[sl]))
            for a, w, e in zip(starts[sl], taper[sl], est):
                x0[a : a + W] += w * e
        x0 = x0[None]
        if pin is not None:
            x0 = torch.where(pin.bool(), seed_full, x0)
        return diffusion.predict_eps(x_t, t, x0)

    n_win = len(starts)

    def step_done(i, n):
        if progress is not None:
            progress(i * n_win, n * n_win)

    x = diffusion.sample(model_fn, (1, L, D_x), sampler=sampler, steps=n_steps, eta=eta, generator=gen_noise,
                         progress=step_done, cancel=cancel, device=dev, end_t=end_t)
    # the sampled chain keeps a frame-to-frame buzz that a light Gaussian removes (it is linear, so it commutes
    # with the basis and the normalisation)
    x = torch.as_tensor(smooth_over_time(x[0].float().cpu().numpy(), smooth), device=x.device)
    out = (x if basis is None else x @ basis.T.float()).float().cpu().numpy()
    if seed_first is not None:  # start from the given pose, blending into the generated motion
        out[:S] = crossfade(seed_first.cpu().numpy(), out[:S])
    feats = np.asarray(loaded.stats.denormalize(out[:F]), dtype=np.float32)
    if keep is not None:
        feats[keep_at] = keep_f
    motion = features_to_motion(feats, loaded.skeleton, fps=FPS, root_joint=loaded.config.root_joint)
    windows = [(a, min(a + W, F)) for a in starts]
    timing, sampled = None, None
    if retime > 0:
        sampled = motion
        motion, timing = rhythm.retime_to_speech(motion, src.log_mel(), retime)
        feats = motion_to_features(motion, loaded.config.root_joint)
    return GenerationResult(motion=motion, features=feats, windows=windows, overlap=J, timing=timing, sampled=sampled)


def generate(audio, style=None, checkpoint=None, seed=0, sampler=None, steps=None, guidance=None, temperature=None,
             first_pose=None, progress=None, cancel=None, device=None, eta=0.0, end_t=None, retime=None,
             smooth=None, options: SamplingOptions | None = None) -> Motion:
    """Motion (75 joints, 60 fps, round(duration * 60) frames) for speech audio in a given style.

    audio: a file path, a 16 kHz waveform array or AudioFeatures. style: StyleSpec, StyleSchedule or a raw
    (D_s,) embedding. checkpoint: path, LoadedModel or None (bundled). sampler: ddpm | ddim | dpmpp;
    steps: None = the sampler's default. guidance: classifier-free guidance scale on style (1 = none; None = the
    checkpoint's recommended scale, its JSON's "sampling", LoadedModel.guidance, 1 where it names none).
    end_t: the timestep the chain stops at, returning its clean estimate (0 = all the way; None = the checkpoint's "sampling".end_t, else 0).
    retime: how far (s) stroke ends may be moved onto the speech's onsets (0 = off; None = the checkpoint's
    "sampling".retime, else 0). smooth: sd (frames at 60 fps) of the Gaussian the sampled motion is smoothed with
    over time (0 = off; None = the checkpoint's "sampling".smooth, else 0).
    temperature: scales the style posterior's spread (0 = its mean; default 1). options: all of these sampling
    options as one gesture_core.sampling.SamplingOptions, instead of the keywords. first_pose: BVH path or Motion
    whose first frame seeds window 0. progress(done, total) is called with increasing done; cancel() -> True
    raises Cancelled.
    """
    return generate_result(audio, style, checkpoint, seed, sampler, steps, guidance, temperature, first_pose,
                           progress, cancel, device, eta, end_t, retime, smooth, options=options).motion


# ------------------------------------------------------------------------------------------- helpers



def _window_conditions(loaded, src: _AudioSource, starts: list[int], W: int, keys, schedule, dev, null: bool = False):
    """(c, c_null) (n_windows, W, D_c) for the windows starting at `starts`: audio encoded with context on both sides,
    JOINT_BATCH windows per call, then fused with the style; a schedule mixes the conditions of its keys per frame.
    c_null (with null, else None): the same audio with the null style, classifier-free guidance's other branch."""
    m = AUDIO_CONTEXT
    model = loaded.model
    cs, cns = [], []
    for i in range(0, len(starts), JOINT_BATCH):
        chunk = starts[i : i + JOINT_BATCH]
        windows = [_window_audio(loaded, src, a, W, dev) for a in chunk]
        a_emb = model.encode_audio({k: torch.cat([w[k] for w in windows]) for k in windows[0]})[:, m : m + W]
        if schedule is None:
            cs.append(model.condition(a_emb, keys[:1].expand(len(chunk), -1)))
        else:
            cs += [_fused(model, a_emb[j : j + 1], keys, schedule, a, W, dev) for j, a in enumerate(chunk)]
        if null:
            cns.append(model.condition(a_emb, None))
    return torch.cat(cs), (torch.cat(cns) if null else None)


def _window_audio(loaded, src: _AudioSource, a: int, W: int, dev) -> dict[str, torch.Tensor]:
    """Normalised audio features (1, W + 2 AUDIO_CONTEXT, .) of frames a..a+W with context on both sides."""
    m = AUDIO_CONTEXT
    feats = {}
    for kind, arr in src.window(a - m, a + W + m).items():
        st = loaded.audio_stats.get(kind)
        arr = st.normalize(arr) if st is not None else arr
        feats[kind] = torch.as_tensor(np.asarray(arr, dtype=np.float32), device=dev)[None]
    return feats


def _fused(model, a_emb, keys, schedule, a: int, W: int, dev):
    """The condition (1, W, D_c) of audio embedding a_emb (1, W, D_a) with the style of keys / schedule."""
    if schedule is None:
        return model.condition(a_emb, keys[:1])
    w = schedule.weights(np.arange(a, a + W))  # (W, K)
    if np.allclose(w, w[:1]):
        return model.condition(a_emb, torch.as_tensor(w[:1], dtype=keys.dtype, device=dev) @ keys)
    # Per-frame style embedding w(f) @ keys, fused exactly at anchor frames every SCHEDULE_ANCHOR frames and
    # interpolated linearly in between (the fusion takes one style vector per window, so each anchor's
    # embedding is fused over the whole window and only the frames near the anchor are kept).
    anchors = np.unique(np.r_[np.arange(0, W, SCHEDULE_ANCHOR), W - 1])
    emb = torch.as_tensor(w[anchors], dtype=keys.dtype, device=dev) @ keys  # (n_a, D_s)
    cs = model.condition(a_emb.expand(len(anchors), -1, -1), emb)  # (n_a, W, D_c)
    f = np.arange(W)
    hi = np.clip(np.searchsorted(anchors, f, side="right"), 1, len(anchors) - 1)
    lo = hi - 1
    t = (f - anchors[lo]) / (anchors[hi] - anchors[lo])
    t = torch.as_tensor(t, dtype=cs.dtype, device=dev)[:, None]
    fi = torch.arange(W, device=dev)
    lo_t, hi_t = torch.as_tensor(lo, device=dev), torch.as_tensor(hi, device=dev)
    c = (1 - t) * cs[lo_t, fi] + t * cs[hi_t, fi]
    return c[None]


def _first_pose_seed(first_pose, loaded, S: int) -> torch.Tensor:
    """(S, D) normalised features of the first frame of a BVH/Motion held still for S frames."""
    from .bvh import read_bvh
    from .features import motion_to_features, normalize_facing

    where = os.fspath(first_pose) if not isinstance(first_pose, Motion) else "<first pose>"
    motion = read_bvh(first_pose) if not isinstance(first_pose, Motion) else first_pose
    motion = to_model_skeleton(motion, where, loaded.skeleton)
    still = Motion(
        motion.skeleton,
        FPS,
        np.repeat(motion.positions[:1], S, axis=0),
        np.repeat(motion.rotations[:1], S, axis=0),
    )
    feats = motion_to_features(normalize_facing(still), loaded.config.root_joint)
    return torch.as_tensor(np.asarray(loaded.stats.normalize(feats), dtype=np.float32), device=_model_device(loaded.model))
