"""Regenerate part of a take: frames start..end-1 made anew (another seed or style), every other frame kept exactly.

The sampler sees the speech of the range plus CONTEXT_FRAMES either side, with those outside frames pinned to the
take's own (generate_result's ``keep``), so the new motion grows out of what surrounds it. Its first and last
BLEND_FRAMES are then blended from and back into the take, the root is integrated from the frame before the range,
and a constant turn and drift spread over the range brings it to the take's root at the range's last frame: the
joins are continuous and the frames outside are the take's, bit for bit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import audio as audio_mod
from . import rhythm
from .errors import ConfigError
from .generate import FPS, crossfade, generate_result, resolve_checkpoint, sampling_options
from .motion import Motion
from .sampling import SamplingOptions

CONTEXT_FRAMES = 60  # kept frames either side the sampler is pinned to (1 s)
BLEND_FRAMES = 30  # frames at each end of the range blended with the take (0.5 s)


def check_range(start, end, n_frames: int, where: str = "the take") -> tuple[int, int]:
    """(start, end) as ints, or ConfigError: the range must lie inside the take and hold at least 2 frames."""
    if isinstance(start, bool) or isinstance(end, bool) or not all(isinstance(v, (int, np.integer)) for v in (start, end)):
        raise ConfigError(f"the range to regenerate must be two whole frame numbers, got {start!r} {end!r}")
    if not 0 <= start < end <= n_frames or end - start < 2:
        raise ConfigError(f"the range to regenerate, frames {start}..{end}, must lie inside {where} (frames 0..{n_frames}, "
                          "end exclusive) and hold at least 2 frames")
    return int(start), int(end)


def regenerate_range(take: Motion, audio, style, start: int, end: int, checkpoint=None, seed: int = 0,
                     device=None, options: SamplingOptions | None = None, progress=None, cancel=None,
                     **fields) -> Motion:
    """The take (ZeroEGGS skeleton, 60 fps, the speech `audio` as a file or 16 kHz waveform) with frames
    start..end-1 regenerated in `style` with `seed`; `options` (or its fields as keywords) as generate_result's.
    Checked before any work."""
    opts = sampling_options(options, **fields)
    from .features import features_to_motion, integrate_root, land_root, motion_to_features, root_trajectory

    loaded = resolve_checkpoint(checkpoint, device)
    if take.skeleton.names != loaded.skeleton.names:
        raise ConfigError("the take to mend must be on the model's 75-joint ZeroEGGS skeleton")
    if abs(take.fps - FPS) > 1e-6:
        raise ConfigError(f"the take to mend must be at {FPS} fps (as generated), got {take.fps:g}")
    n = take.n_frames
    start, end = check_range(start, end, n)
    opts = opts.validate(loaded)
    retime = opts.retime
    wave = audio_mod.load_audio(audio) if not isinstance(audio, np.ndarray) else audio_mod.load_audio_array(audio, 16000)
    heard = audio_mod.n_frames_for(len(wave), audio_mod.SAMPLE_RATE, FPS)
    if heard < end:
        raise ConfigError(f"the speech is {heard} frames long, shorter than the range to regenerate (to frame {end}); "
                          "give the take's own speech")
    root_joint, nj = loaded.config.root_joint, loaded.skeleton.n_joints
    lo, hi = max(0, start - CONTEXT_FRAMES), min(n, end + CONTEXT_FRAMES)
    feats = motion_to_features(take, root_joint)
    at = np.r_[0 : start - lo, end - lo : hi - lo]
    keep = (at, np.concatenate([feats[lo:start], feats[end:hi]])) if len(at) else None
    r = generate_result(audio_mod.wave_of_frames(wave, lo, hi), style, loaded, seed=seed, device=device, keep=keep,
                        progress=progress, cancel=cancel, options=dataclasses.replace(opts, retime=0.0))
    f = r.features.astype(np.float64)
    s0, e0 = start - lo, end - lo
    b = min(BLEND_FRAMES, (end - start) // 2)
    if start > 0:
        f[s0 : s0 + b] = crossfade(feats[start : start + b], f[s0 : s0 + b])
    if end < n:
        f[e0 - b : e0] = crossfade(f[e0 - b : e0], feats[end - b : end])
    pos, yaw = root_trajectory(take, root_joint)
    if start > 0:  # integrate on from the kept frame before the range
        seg = f[s0 - 1 : e0]
        seg[0] = feats[start - 1]
        p0, y0 = pos[start - 1], float(yaw[start - 1])
    else:
        seg, p0, y0 = f[s0:e0], pos[0], float(yaw[0])
    if end < n:
        seg = land_root(seg, nj, FPS, p0, y0, pos[end - 1], float(yaw[end - 1]), root_joint)
    root, yaws = integrate_root(seg, nj, FPS, p0, y0, root_joint)
    k = 1 if start > 0 else 0
    new = features_to_motion(seg[k:], loaded.skeleton, FPS, start_position=root[k], start_yaw=float(yaws[k]),
                             root_joint=root_joint)
    if retime > 0:
        centres = np.floor(np.arange(start, end, dtype=np.float64) * (audio_mod.SAMPLE_RATE / FPS) + 0.5).astype(np.int64)
        new, _ = rhythm.retime_to_speech(new, audio_mod.log_mel_frames(wave, centres), retime)
    return Motion(take.skeleton, take.fps, np.concatenate([take.positions[:start], new.positions, take.positions[end:]]),
                  np.concatenate([take.rotations[:start], new.rotations, take.rotations[end:]]))
