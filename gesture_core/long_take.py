"""Takes of any length in bounded memory: generated a segment at a time and written out as they come.

Each segment is sampled with the speech of a little more than itself: its first LEAD_FRAMES are the last frames of the
segment before, pinned in every clean estimate (generate_result's ``keep``), and LOOKAHEAD_FRAMES after its end are
sampled and dropped, so no segment ends as if the take ended. Its root is integrated on from where the previous one
stopped, its stroke ends are retimed within the segment (the warp keeps a segment's first and last frame in place,
so the joins stay continuous), and the style is drawn once for the whole take. Pinning alone left joins that moved
as fast as the fastest frame of the take, so each segment's first BLEND_FRAMES are also blended from the previous
segment's own look-ahead, which continues its last frame without a break.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterator

import numpy as np
import torch

from . import audio as audio_mod
from . import rhythm
from .errors import ConfigError
from .generate import (
    FPS,
    StyleSchedule,
    StyleSpec,
    check_seed,
    crossfade,
    generate_result,
    resolve_checkpoint,
    sampling_options,
    style_embedding,
)
from .motion import Motion
from .sampling import SamplingOptions

SEGMENT_S = 60.0  # seconds generated at a time: what a minute of speech costs in memory, at any take length
LEAD_FRAMES = 60  # frames each segment continues from (1 s)
LOOKAHEAD_FRAMES = 60  # frames of speech sampled past each segment's end, then dropped
BLEND_FRAMES = 30  # a segment's first frames are blended from the look-ahead of the one before (0.5 s)


def n_segments(n_frames: int, segment_s: float = SEGMENT_S) -> int:
    """Segments a take of n_frames is generated in: 1 up to a segment plus its look-ahead."""
    seg = int(round(segment_s * FPS))
    return 1 if n_frames <= seg + LOOKAHEAD_FRAMES else math.ceil(n_frames / seg)


def _wave(audio) -> np.ndarray:
    if isinstance(audio, (str, os.PathLike)):
        return audio_mod.load_audio(audio)
    if isinstance(audio, audio_mod.AudioFeatures):
        raise ConfigError("a take made in segments needs the audio as a file or a 16 kHz waveform")
    return audio_mod.load_audio_array(np.asarray(audio), audio_mod.SAMPLE_RATE)


def _drawn_once(loaded, style, temperature: float, seed: int):
    """The style with its embedding(s) drawn as the whole take's generate_result would draw them."""
    gen = torch.Generator(device=next(loaded.model.parameters()).device).manual_seed(seed + 0x5EED)
    if isinstance(style, StyleSchedule):
        return StyleSchedule([(t, style_embedding(loaded, s, temperature, gen)) for t, s in style.keys],
                             style.transition)
    if isinstance(style, StyleSpec):
        return style_embedding(loaded, style, temperature, gen)
    return style


def _shifted(style, seconds: float):
    """A schedule seen from `seconds` into the take (other styles do not change with time)."""
    if isinstance(style, StyleSchedule):
        return StyleSchedule([(t - seconds, s) for t, s in style.keys], style.transition)
    return style


def generate_segments(audio, style, checkpoint=None, seed: int = 0, segment_s: float = SEGMENT_S,
                      progress: Callable[[int, int], None] | None = None, device=None, first_pose=None,
                      options: SamplingOptions | None = None, cancel: Callable[[], bool] | None = None,
                      **fields) -> Iterator[Motion]:
    """Motion of the whole take, one segment at a time (consecutive frames; n_segments of them); `options` (or
    its fields as keywords) as generate_result's. A take of one segment is generate_result's motion exactly."""
    from .features import features_to_motion, integrate_root

    opts, seed = sampling_options(options, **fields), check_seed(seed)
    if not segment_s * FPS >= 2 * LEAD_FRAMES:
        raise ConfigError(f"segment_s must be at least {2 * LEAD_FRAMES / FPS:g} s, got {segment_s!r}")
    loaded = resolve_checkpoint(checkpoint, device)
    opts = opts.validate(loaded)
    retime = opts.retime
    wave = _wave(audio)
    F = audio_mod.n_frames_for(len(wave), audio_mod.SAMPLE_RATE, FPS)
    n = n_segments(F, segment_s)
    if n == 1:
        yield generate_result(wave, style, loaded, seed=seed, progress=progress, device=device, first_pose=first_pose,
                              cancel=cancel, options=opts).motion
        return
    seg, cfg = int(round(segment_s * FPS)), loaded.config
    drawn = _drawn_once(loaded, style, opts.temperature, seed)
    per_segment = dataclasses.replace(opts, retime=0.0)  # the take is retimed segment by segment below
    pos, yaw, lead, tail = None, 0.0, None, None
    for i in range(n):
        a, b = i * seg, min(F, (i + 1) * seg)
        lo, hi = max(0, a - LEAD_FRAMES), min(F, b + LOOKAHEAD_FRAMES)

        def step(done, total, i=i):
            if progress is not None:
                progress(i * 1000 + (1000 * done) // max(total, 1), n * 1000)

        r = generate_result(audio_mod.wave_of_frames(wave, lo, hi), _shifted(drawn, lo / FPS), loaded, seed=(seed + 7919 * i) % 2**63,
                            progress=step, device=device, first_pose=first_pose if i == 0 else None, cancel=cancel,
                            keep=None if lead is None else (np.arange(len(lead)), lead), options=per_segment)
        f = r.features
        k0, k1 = a - lo, b - lo
        if tail is not None:
            m = min(len(tail), k1 - k0)
            f[k0 : k0 + m] = crossfade(tail[:m], f[k0 : k0 + m])
        if k0 == 0:
            root, yaws = integrate_root(f[:k1], loaded.skeleton.n_joints, FPS, root_joint=cfg.root_joint)
        else:  # integrate on from the previous segment's last frame, which is this one's frame k0 - 1
            root, yaws = integrate_root(f[k0 - 1 : k1], loaded.skeleton.n_joints, FPS, pos, yaw, cfg.root_joint)
            root, yaws = root[1:], yaws[1:]
        motion = features_to_motion(f[k0:k1], loaded.skeleton, FPS, start_position=root[0], start_yaw=float(yaws[0]),
                                    root_joint=cfg.root_joint)
        pos, yaw, lead, tail = root[-1], float(yaws[-1]), f[k1 - LEAD_FRAMES : k1], f[k1 : k1 + BLEND_FRAMES].copy()
        if retime > 0:
            centres = np.floor(np.arange(a, b, dtype=np.float64) * (audio_mod.SAMPLE_RATE / FPS) + 0.5).astype(np.int64)
            motion, _ = rhythm.retime_to_speech(motion, audio_mod.log_mel_frames(wave, centres), retime)
        yield motion
