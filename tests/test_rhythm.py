"""Retiming onto the speech: the warp moves stroke ends onto onsets within its bounds, and keeps the poses."""

from __future__ import annotations

import numpy as np
import pytest

from gesture_core import rhythm
from gesture_core.errors import ConfigError
from gesture_core.motion import Motion
from gesture_core.rotations import axis_angle_to_quat, quat_mul
from gesture_core.skeleton import zeggs, zeggs_mean_pose


def stroke_motion(apexes_s, n: int = 480) -> Motion:
    """Both arms stroke into a firm stop at each apex (fast in) and drift back slowly: stroke ends at the apexes."""
    t = np.arange(n) / 60.0
    x = np.zeros(n)
    for a in apexes_s:
        u = np.clip((t - (a - 0.2)) / 0.2, 0, 1) ** 2
        v = np.clip((t - a) / 1.0, 0, 1)
        x += 0.6 * ((3 * u**2 - 2 * u**3) * (t < a) + (1 - (3 * v**2 - 2 * v**3)) * (t >= a))
    skel = zeggs()
    rot = np.repeat(zeggs_mean_pose()[None], n, axis=0)
    for joint in ("RightArm", "LeftArm"):
        aa = np.zeros((n, 3))
        aa[:, 2] = x
        j = skel.index(joint)
        rot[:, j] = quat_mul(rot[:, j], axis_angle_to_quat(aa))
    return Motion.from_root(skel, 60, np.tile(skel.offsets[0], (n, 1)), rot)


def onset_mel(onsets_s, n: int = 480, bands: int = 80) -> np.ndarray:
    """A log-mel that is quiet except for a loud burst starting at each onset: one flux peak per onset."""
    mel = np.full((n, bands), -8.0)
    for o in onsets_s:
        f = int(round(o * 60))
        mel[f : f + 8] = 0.0
    return mel


def hand_beats(motion: Motion) -> np.ndarray:
    ids = [motion.skeleton.index(j) for j in rhythm.HAND_JOINTS]
    return rhythm.kinematic_beats(motion.world()[1], ids, motion.fps)


def test_stroke_ends_land_on_the_onsets_and_the_stops_keep_their_shape():
    apexes = np.array([1.0, 2.4, 3.6, 5.0, 6.5])
    onsets = apexes + np.array([0.15, -0.12, 0.1, -0.18, 0.08])  # within the 0.25 s allowed
    motion = stroke_motion(apexes)
    np.testing.assert_allclose(hand_beats(motion), apexes, atol=2.5 / 60)  # the fixture is what it says
    np.testing.assert_allclose(rhythm.onset_times_from_mel(onset_mel(onsets)), onsets, atol=1.5 / 60)
    out, src = rhythm.retime_to_speech(motion, onset_mel(onsets), 0.25)
    assert out.n_frames == motion.n_frames
    np.testing.assert_allclose(hand_beats(out), onsets, atol=2.5 / 60)
    # a stop is shifted whole: within the hold around each matched stroke end the warp plays at rate 1
    for o in onsets * 60:
        f = int(round(o))
        np.testing.assert_allclose(np.diff(src[f - 5 : f + 6]), 1.0, atol=1e-9)
    # the poses are the motion's own, only shown at other times
    np.testing.assert_allclose(out.rotations[0], motion.rotations[0])
    np.testing.assert_allclose(out.rotations[-1], motion.rotations[-1])
    k = int(round(onsets[2] * 60))
    np.testing.assert_allclose(out.rotations[k], motion.at_frames(src[k : k + 1]).rotations[0])


def test_the_warp_stays_within_its_bounds():
    rng = np.random.default_rng(3)
    for _ in range(20):
        beats = np.sort(rng.uniform(0, 600, 25))
        onsets = np.sort(rng.uniform(0, 600, 30))
        src = rhythm.beat_warp(beats, onsets, 600, max_shift=15, max_rate=1.5)
        assert src[0] == 0 and src[-1] == 599
        rate = np.diff(src)
        assert rate.min() >= 1 / 1.5 - 1e-9 and rate.max() <= 1.5 + 1e-9
        assert np.abs(src - np.arange(600)).max() <= 15 + 1e-9  # no frame is shown further than max_shift away
        landed = np.interp(beats, src, np.arange(600))  # where each stroke end is shown now
        d_after = np.abs(landed[:, None] - onsets[None]).min(1)
        d_before = np.abs(beats[:, None] - onsets[None]).min(1)
        assert (d_after < 0.5).sum() > (d_before < 0.5).sum()


def test_what_cannot_be_matched_keeps_its_timing():
    ident = np.arange(300.0)
    np.testing.assert_array_equal(rhythm.beat_warp([100], [150], 300, max_shift=12), ident)  # too far
    np.testing.assert_array_equal(rhythm.beat_warp([100], [], 300, max_shift=12), ident)  # silence
    np.testing.assert_array_equal(rhythm.beat_warp([], [100], 300, max_shift=12), ident)  # no stroke ends
    np.testing.assert_array_equal(rhythm.beat_warp([100], [108], 300, max_shift=0), ident)  # off
    # two stroke ends 30 frames apart cannot both move onto onsets 6 frames apart: one is matched, one is not
    src = rhythm.beat_warp([100, 130], [112, 118], 300, max_shift=12, max_rate=1.5)
    landed = np.interp([100, 130], src, ident)
    assert sum(min(abs(x - 112), abs(x - 118)) < 0.5 for x in landed) == 1
    with pytest.raises(ValueError, match="max_rate"):
        rhythm.beat_warp([100], [108], 300, max_shift=12, max_rate=0.9)
    motion = stroke_motion([2.0])
    same, src = rhythm.retime_to_speech(motion, onset_mel([2.1]), 0.0)
    assert same is motion and np.array_equal(src, np.arange(480.0))


def test_check_retime_names_the_setting():
    assert rhythm.check_retime(0) == 0.0 and rhythm.check_retime(0.25) == 0.25 and rhythm.check_retime(0.5) == 0.5
    for bad in (-0.1, 0.6, float("nan"), float("inf"), True, "0.2", None):
        with pytest.raises(ConfigError, match=r"sampling\.retime must be a number of seconds from 0 \(off\) to 0.5"):
            rhythm.check_retime(bad, "sampling.retime")


def test_motion_at_fractional_frames():
    m = stroke_motion([1.0], n=120)
    whole = m.at_frames(np.arange(120.0))
    np.testing.assert_allclose(whole.rotations, m.rotations, atol=1e-12)
    np.testing.assert_allclose(whole.positions, m.positions)
    half = m.at_frames([50.5, -3.0, 500.0])
    from gesture_core.rotations import quat_slerp

    np.testing.assert_allclose(half.rotations[0], quat_slerp(m.rotations[50], m.rotations[51], 0.5), atol=1e-12)
    np.testing.assert_allclose(half.rotations[1], m.rotations[0])  # clipped to the clip
    np.testing.assert_allclose(half.rotations[2], m.rotations[-1])
    assert half.fps == 60 and m.at_frames([0.0], fps=30).fps == 30


def test_peak_picking_follows_librosa_peak_pick():
    """pick_peaks selects what librosa.util.peak_pick does (local max, threshold over the local mean, greedy wait),
    on seeded random signals with and without ties and any window lengths, so onsets need neither import."""
    import librosa

    from gesture_core.rhythm import pick_peaks

    rng = np.random.default_rng(3)
    for trial in range(600):
        x = rng.random(int(rng.integers(1, 300))) ** 3
        if trial % 3 == 0:
            x = np.round(x * 5) / 5  # plateaus: equal neighbours
        x = x / max(x.max(), 1e-9)
        pre_max, post_max, pre_avg, post_avg, wait = (int(v) for v in rng.integers(1, 12, 5))
        delta = float(rng.random() * 0.3)
        want = librosa.util.peak_pick(x, pre_max=pre_max, post_max=post_max, pre_avg=pre_avg, post_avg=post_avg,
                                      delta=delta, wait=wait)
        np.testing.assert_array_equal(pick_peaks(x, pre_max, post_max, pre_avg, post_avg, delta, wait), want)
