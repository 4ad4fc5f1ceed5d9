"""Where the beats are: the speech's onsets, the motion's stroke ends, and retiming motion onto the speech.

One definition of each, shared by generation (retiming) and evaluation (beat alignment), so what the generator
aims at is exactly what the metric measures, and neither can drift from the other.

Retiming (`beat_warp`, `retime_to_speech`): a monotone time warp moves the generated motion's stroke ends onto the
speech's onsets, the way an animator retimes a gesture onto the beat. The pose sequence is kept; only its timing
changes, and only within bounds: no frame is shown more than ``max_shift`` frames from its own time and the playback
rate stays within ``max_rate`` (and its inverse) everywhere. The frames around each matched stop are shifted whole,
so the stop keeps its shape and the stroke-end detector still finds it: a warp that bent straight through the stops
slowed their falls below its threshold and halved the gain.
"""

from __future__ import annotations

import numpy as np

FPS = 60
HAND_JOINTS = ("RightHand", "LeftHand", "RightForeArm", "LeftForeArm")

# Peak-picking threshold on the max-normalised spectral flux. librosa's usual 0.07 marks ~4 onsets/s in speech
# (nearly every syllable), and then any motion beat is near one: synthetic ground truth scored 0.643 against its
# own audio and 0.585 against another take's. At 0.25 (~2.3 strong onsets/s, the ones beats are timed to) the
# same ground truth scored 0.549 vs 0.415 (11 validation clips of 8 s, the earlier beat detector); with the stroke-end
# detector on the 40-minute corpus, 0.566 vs 0.435 (52 clips, paired gain 4.8 standard errors).
ONSET_DELTA = 0.25
RETIME_RATE = 1.5  # fastest playback rate of a retiming warp (its inverse the slowest)
MAX_RETIME_S = 0.5  # the furthest a stroke end may be moved (s): beyond it a gesture lands on another word


def joint_speed(positions: np.ndarray, fps: float = FPS) -> np.ndarray:
    """(F, J) speed in cm/s by central differences (edges one-sided)."""
    vel = np.gradient(positions, 1.0 / fps, axis=0)
    return np.linalg.norm(vel, axis=-1)


def kinematic_beats(positions: np.ndarray, joint_ids: list[int], fps: float = FPS, look_s: float = 0.1,
                    min_drop: float = 5.0, rel_drop: float = 0.5) -> np.ndarray:
    """Times (s) of stroke ends: local minima of the mean hand/forearm speed that the motion stops into.

    A minimum counts when, within ``look_s`` before it (and after the previous minimum), the speed fell by at
    least ``min_drop`` cm/s or ``rel_drop`` times the clip's speed std, whichever is larger, and that fall is at
    least the rise within ``look_s`` after it. A beat stroke accelerates into a firm stop; the minimum where the
    next stroke starts out of a slow retraction (slow in, fast out) is not a beat, and the jitter of a nearly
    still pose never falls far enough. No smoothing: it moves the minima. How it was validated:
    docs/design.md, "The evaluation".
    """
    speed = joint_speed(positions, fps)[:, joint_ids].mean(axis=1)
    look = max(1, int(round(look_s * fps)))
    threshold = max(min_drop, rel_drop * float(speed.std()))
    mins = np.flatnonzero((speed[1:-1] < speed[:-2]) & (speed[1:-1] <= speed[2:])) + 1
    beats, prev = [], 0
    for k, m in enumerate(mins):
        nxt = mins[k + 1] if k + 1 < len(mins) else len(speed) - 1
        fall = speed[max(prev, m - look) : m + 1].max() - speed[m]
        rise = speed[m : min(nxt, m + look) + 1].max() - speed[m]
        if fall >= threshold and fall >= rise:
            beats.append(m)
        prev = m
    return np.asarray(beats, dtype=np.float64) / fps


def pick_peaks(x: np.ndarray, pre_max: int, post_max: int, pre_avg: int, post_avg: int, delta: float,
               wait: int) -> np.ndarray:
    """Indices n where x[n] is the maximum of x[n - pre_max : n + post_max], at least delta above the mean of
    x[n - pre_avg : n + post_avg] (both windows cut at the ends), and more than `wait` samples after the last index
    taken (greedy, left to right): librosa.util.peak_pick's rule, here so onsets need no librosa or scipy import."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    idx = np.arange(n)
    padded = np.concatenate([np.full(pre_max, -np.inf), x, np.full(max(post_max - 1, 0), -np.inf)])
    local_max = np.lib.stride_tricks.sliding_window_view(padded, pre_max + post_max).max(axis=1)[:n]
    lo, hi = np.maximum(idx - pre_avg, 0), np.minimum(idx + post_avg, n)
    sums = np.concatenate([[0.0], np.cumsum(x)])
    mean = (sums[hi] - sums[lo]) / (hi - lo)
    peaks, last = [], -np.inf
    for i in np.flatnonzero((x == local_max) & (x >= mean + delta)):
        if i > last + wait:
            peaks.append(i)
            last = i
    return np.asarray(peaks, dtype=np.int64)


def onset_times_from_mel(
    log_mel: np.ndarray, fps: float = FPS, delta: float = ONSET_DELTA, wait_s: float = 0.1
) -> np.ndarray:
    """Audio onsets (s) from a per-frame log-mel spectrogram (F, n_mels): peaks of half-wave-rectified spectral flux."""
    mel = np.asarray(log_mel, dtype=np.float64)
    if len(mel) < 3:
        return np.zeros(0)
    flux = np.concatenate([[0.0], np.maximum(np.diff(mel, axis=0), 0.0).mean(axis=1)])
    if flux.max() <= 0:
        return np.zeros(0)
    flux /= flux.max()
    w = max(1, int(round(wait_s * fps)))
    frames = pick_peaks(flux, pre_max=2, post_max=2, pre_avg=w, post_avg=w, delta=delta, wait=w)
    return np.asarray(frames, dtype=np.float64) / fps


def beat_warp(beats, onsets, n_frames: int, max_shift: float, max_rate: float = RETIME_RATE, hold: int = 6,
              shift_cost: float = 0.1) -> np.ndarray:
    """Source frame (float, (n_frames,)) to show at each output frame, so that stroke ends land on onsets.

    beats, onsets: frames (any order, may be fractional). Chooses the monotone matching of stroke ends to onsets
    that matches the most of them (ties: the smaller total shift, ``shift_cost`` per max_shift), each pair at most
    ``max_shift`` frames apart. The ``hold`` frames either side of a matched stroke end are shifted whole (rate 1),
    so the stroke's stop keeps its shape; the stretches between them are stretched linearly, at a rate within
    [1 / max_rate, max_rate]. The first and last frame stay put; unmatched stroke ends move with the warp around them.
    """
    if max_rate < 1.0:
        raise ValueError(f"max_rate must be >= 1, got {max_rate}")
    last = float(n_frames - 1)
    b = np.asarray(beats, dtype=np.float64).ravel()
    o = np.asarray(onsets, dtype=np.float64).ravel()
    ident = np.arange(n_frames, dtype=np.float64)
    if n_frames < 3 or len(b) == 0 or len(o) == 0 or max_shift <= 0:
        return ident
    bi, oi = np.nonzero(np.abs(b[:, None] - o[None, :]) <= max_shift)
    src, dst = b[bi], o[oi]
    keep = (np.minimum(src, dst) > hold) & (np.maximum(src, dst) < last - hold)
    src, dst = src[keep], dst[keep]
    order = np.lexsort((dst, src))
    # candidate anchors, with the fixed first and last frame as nodes 0 and P + 1 (no hold around those)
    src = np.concatenate([[0.0], src[order], [last]])
    dst = np.concatenate([[0.0], dst[order], [last]])
    half = np.full(len(src), float(hold))
    half[0] = half[-1] = 0.0
    gain = np.concatenate([[0.0], 1.0 - shift_cost * np.abs(src[1:-1] - dst[1:-1]) / max_shift, [0.0]])
    best = np.full(len(src), -np.inf)
    prev = np.full(len(src), -1)
    best[0] = 0.0
    lo = 1.0 / max_rate
    for v in range(1, len(src)):
        ds = src[v] - src[:v] - half[v] - half[:v]  # the stretch between the two holds, in the source
        dd = dst[v] - dst[:v] - half[v] - half[:v]  # ... and in the output
        stretch = (ds > 0) & (dd > 0) & (dd >= lo * ds - 1e-9) & (dd <= max_rate * ds + 1e-9)
        ok = (stretch | (np.abs(dd - ds) < 1e-9) & (ds > -2 * hold)) & np.isfinite(best[:v])
        if ok.any():
            cand = np.where(ok, best[:v], -np.inf)
            u = int(np.argmax(cand))
            best[v], prev[v] = cand[u] + gain[v], u
    path, v = [], len(src) - 1
    while v >= 0:
        path.append(v)
        v = prev[v]
    path = path[::-1]
    if path[0] != 0:  # the last frame unreachable (cannot happen: 0 -> last is rate 1): keep the timing
        return ident
    knots_dst, knots_src = [], []
    for v in path:  # each anchor becomes the two ends of its hold (one point at the first and last frame)
        for h in ((-half[v], half[v]) if half[v] else (0.0,)):
            knots_dst.append(dst[v] + h)
            knots_src.append(src[v] + h)
    knots_dst, knots_src = np.asarray(knots_dst), np.asarray(knots_src)
    # holds that overlap (neighbours shifted alike) share a stretch: keep only knots past every earlier one
    keep = knots_dst > np.maximum.accumulate(np.concatenate([[-np.inf], knots_dst[:-1]])) + 1e-9
    return np.interp(ident, knots_dst[keep], knots_src[keep])


def check_retime(value, where: str = "retime") -> float:
    """A retiming shift (s) as a float, or ConfigError naming ``where``: a finite number from 0 (off) to MAX_RETIME_S."""
    from .errors import ConfigError

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= MAX_RETIME_S:
        raise ConfigError(f"{where} must be a number of seconds from 0 (off) to {MAX_RETIME_S}, got {value!r}")
    return float(value)


def retime_to_speech(motion, log_mel: np.ndarray, max_shift_s: float, max_rate: float = RETIME_RATE):
    """(retimed Motion, source frame of each output frame) with the motion's stroke ends moved onto the onsets of
    the speech's log-mel (F, n_mels) at the motion's frame rate; max_shift_s = 0 returns the motion unchanged."""
    ident = np.arange(motion.n_frames, dtype=np.float64)
    if max_shift_s <= 0:
        return motion, ident
    ids = [motion.skeleton.index(n) for n in HAND_JOINTS if n in motion.skeleton.names]
    beats = kinematic_beats(motion.world()[1], ids, motion.fps) * motion.fps
    onsets = onset_times_from_mel(log_mel[: motion.n_frames], motion.fps) * motion.fps
    src = beat_warp(beats, onsets, motion.n_frames, max_shift_s * motion.fps, max_rate)
    return motion.at_frames(src), src
