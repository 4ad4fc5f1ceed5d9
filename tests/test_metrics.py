"""The evaluation metrics measure what they claim on motions whose answer is known."""

import numpy as np

from training import metrics


def _clip(rng, frames=600, joints=6, amp=5.0, freq=1.5):
    t = np.arange(frames)[:, None, None] / 60.0
    phase = rng.uniform(0, 2 * np.pi, (1, joints, 3))
    base = rng.normal(0, 20, (1, joints, 3))
    return base + amp * np.sin(2 * np.pi * freq * t + phase)


def test_beat_alignment_rewards_matching_beats():
    onsets = np.array([0.5, 1.0, 1.5, 2.0])
    assert metrics.beat_alignment(onsets, onsets) == 1.0
    near = metrics.beat_alignment(onsets, onsets + 0.05)
    far = metrics.beat_alignment(onsets, onsets + 0.25)
    assert far < near < 1.0 and far > 0.0
    assert metrics.beat_alignment(onsets, np.array([])) == 0.0


def _stroke_train(apexes, n=360, rise=0.2, fall=1.0):
    """A hand that strokes into a firm stop at each apex (fast in), then drifts back slowly (slow out) until the
    next stroke starts."""
    t = np.arange(n) / 60.0
    x = np.zeros(n)
    for a in apexes:
        u = np.clip((t - (a - rise)) / rise, 0, 1) ** 2  # accelerates into the stop
        v = np.clip((t - a) / fall, 0, 1)
        x += 20 * (3 * u**2 - 2 * u**3) * (t < a) + 20 * (1 - (3 * v**2 - 2 * v**3)) * (t >= a)
    pos = np.zeros((n, 4, 3))
    pos[:, :, 0] = x[:, None]
    return pos


def test_kinematic_beats_are_the_stops_that_end_strokes():
    apexes = np.array([1.0, 2.1, 3.3, 4.4])
    beats = metrics.kinematic_beats(_stroke_train(apexes), [0, 1, 2, 3])
    # each apex found within 2 frames; the minimum where the next stroke starts (slow in, fast out) is not a beat
    assert len(beats) == len(apexes), beats
    assert np.abs(beats - apexes).max() <= 2 / 60
    # played backwards, each apex becomes a stop that a fast motion leaves (slow in, fast out): not a beat any more
    # (the stops now are where the strokes started, which the backwards motion reaches fast)
    backwards = metrics.kinematic_beats(_stroke_train(apexes)[::-1], [0, 1, 2, 3])
    flipped = (360 - 1) / 60 - apexes
    assert len(backwards) and np.abs(backwards[:, None] - flipped[None]).min() > 0.15


def test_kinematic_beats_ignore_the_jitter_of_a_still_pose(rng):
    still = np.full((360, 4, 3), 50.0) + rng.normal(0, 0.01, (360, 4, 3))  # 0.1 mm noise: speeds ~1 cm/s
    assert len(metrics.kinematic_beats(still, [0, 1, 2, 3])) == 0


def test_jitter_separates_smooth_from_noisy(rng):
    smooth = _clip(rng)
    noisy = smooth + rng.normal(0, 0.3, smooth.shape)
    assert metrics.jitter(noisy) > 10 * metrics.jitter(smooth)


def test_foot_sliding_zero_when_planted_and_positive_when_skating():
    planted = np.zeros((120, 2, 3))
    skating = planted.copy()
    skating[:, :, 0] = np.arange(120)[:, None] * 0.5  # 30 cm/s along x on the floor
    assert metrics.foot_sliding(planted, [0, 1]) == 0.0
    assert abs(metrics.foot_sliding(skating, [0, 1]) - 30.0) < 1e-6


def test_frechet_distance_zero_for_same_and_grows_with_shift(rng):
    a = rng.normal(size=(500, 4))
    b = rng.normal(size=(500, 4))
    assert metrics.frechet_distance(a, a) < 1e-6
    same = metrics.frechet_distance(a, b)
    shifted = metrics.frechet_distance(a, b + 2.0)
    assert same < 0.2 and abs(shifted - same - 16.0) < 1.0


def test_fgd_autoencoder_tells_distributions_apart(rng):
    train = [_clip(rng) for _ in range(6)]
    same = [_clip(rng) for _ in range(3)]
    other = [_clip(rng, amp=15.0, freq=4.0) for _ in range(3)]
    fgd = metrics.train_fgd_autoencoder(train, steps=120)
    ref = fgd.latents(train)
    assert metrics.frechet_distance(ref, fgd.latents(same)) < metrics.frechet_distance(ref, fgd.latents(other))


def test_style_classifier_learns_separable_styles(rng):
    calm = [_clip(rng, amp=2.0, freq=0.5) for _ in range(12)]
    lively = [_clip(rng, amp=12.0, freq=3.0) for _ in range(12)]
    desc = np.stack([metrics.style_descriptor(c) for c in calm + lively])
    labels = np.array([0] * 12 + [1] * 12)
    clf = metrics.train_style_classifier(desc, labels, 2, steps=200)
    test = np.stack([metrics.style_descriptor(_clip(rng, amp=2.0, freq=0.5)),
                     metrics.style_descriptor(_clip(rng, amp=12.0, freq=3.0))])
    assert list(clf.predict(test)) == [0, 1]


def test_style_classifier_is_not_led_by_dimensions_that_never_vary(rng):
    # style lives in the hands (large spread); the legs never move in training. A test clip whose legs drift by
    # 1 cm/s must still be labelled by its hands (the unfloored classifier labels it by the legs)
    calm = [_clip(rng, amp=2.0, freq=0.5) for _ in range(12)]
    lively = [_clip(rng, amp=12.0, freq=3.0) for _ in range(12)]
    for c in calm + lively:
        c[:, -2:] = [0.0, 0.0, 0.0]
    desc = np.stack([metrics.style_descriptor(c) for c in calm + lively])
    labels = np.array([0] * 12 + [1] * 12)
    drift = (np.arange(600) / 60.0)[:, None, None] * np.array([1.0, 0.0, 0.0])  # legs drift 1 cm/s
    tests = [_clip(rng, amp=2.0, freq=0.5), _clip(rng, amp=12.0, freq=3.0)]
    for c in tests:
        c[:, -2:] = drift
    drifted = np.stack([metrics.style_descriptor(c) for c in tests])
    floored = metrics.train_style_classifier(desc, labels, 2, steps=200)
    assert list(floored.predict(drifted)) == [0, 1]
    # what the floor prevents: standardised by a spread of ~1e-4, the drift decides, and both get one label
    bare = metrics.train_style_classifier(desc + rng.normal(0, 1e-4, desc.shape), labels, 2, steps=200, std_floor=0.0)
    assert len(set(bare.predict(drifted))) == 1


def test_diversity_zero_for_identical_samples(rng):
    c = _clip(rng)
    assert metrics.diversity([c, c.copy()]) == 0.0
    assert metrics.diversity([c, c + 1.0]) > 0.9


def _energy(levels, fps=60):
    """Per-frame log RMS from (seconds, rms) pieces; rms 0 is digital silence (the feature's floor)."""
    from gesture_core.audio import ENERGY_FLOOR

    rms = np.concatenate([np.full(int(round(s * fps)), max(r, ENERGY_FLOOR)) for s, r in levels])
    return np.log(rms)[:, None]


def test_speech_mask_widens_speech_and_ignores_quiet_noise():
    energy = _energy([(1.0, 0.0), (2.0, 0.1), (1.0, 0.005), (2.0, 0.1)])  # room tone at 5% of the speech: not speech
    mask = metrics.speech_mask(energy)
    widen = int(round(metrics.SPEECH_WIDEN_S * 60))
    expect = np.zeros(360, bool)
    expect[60 - widen : 180 + widen] = expect[240 - widen :] = True
    assert np.array_equal(mask, expect)
    assert not metrics.speech_mask(_energy([(3.0, 0.0)])).any()  # silence throughout: no speech anywhere


def test_pause_segments_are_long_runs_between_speech():
    energy = _energy([(1.0, 0.0), (2.0, 0.1), (2.0, 0.0), (1.0, 0.1), (1.0, 0.0), (2.0, 0.1), (3.0, 0.0)])
    mask = metrics.speech_mask(energy)
    w = int(round(metrics.SPEECH_WIDEN_S * 60))
    # the 2 s gap (1.7 s after widening) is a long pause; the 1 s gap is short; lead-in and tail are not pauses
    assert metrics.pause_segments(mask) == [(180 + w, 300 - w)]
    assert metrics.pause_segments(mask, min_s=0.5) == [(180 + w, 300 - w), (360 + w, 420 - w)]


def test_hand_speed_in_pauses_and_in_speech():
    energy = _energy([(2.0, 0.1), (3.0, 0.0), (2.0, 0.1)])
    mask = metrics.speech_mask(energy)
    pos = np.zeros((420, 2, 3))
    pos[:, :, 0] = np.cumsum(np.where(mask, 0.5, 0.0))[:, None]  # 30 cm/s while speaking, still in the pause
    parts = metrics.pause_and_speech_speed(pos, energy, [0, 1])
    assert parts["pause_n"] == 180 - 2 * int(round(metrics.SPEECH_WIDEN_S * 60))
    assert parts["pause_sum"] / parts["pause_n"] < 0.2  # still, but for the central difference at its last frame
    assert abs(parts["speech_sum"] / parts["speech_n"] - 30.0) < 1.0  # edges: the central difference halves
    assert np.allclose(metrics.hand_speed(pos, [0, 1])[10:50], 30.0)


def test_spearman_and_loglog_slope_on_known_data(rng):
    from scipy.stats import spearmanr

    x = rng.uniform(1, 100, 40)
    assert metrics.spearman(x, np.exp(x / 30)) == 1.0 and metrics.spearman(x, -x) == -1.0
    y = x + rng.normal(0, 30, 40)
    assert abs(metrics.spearman(x, y) - spearmanr(x, y).statistic) < 1e-12
    assert metrics.spearman([1, 2, 2, 3], [1, 2, 3, 4]) == spearmanr([1, 2, 2, 3], [1, 2, 3, 4]).statistic  # ties
    assert np.isnan(metrics.spearman([1, 2], [1, 2])) and np.isnan(metrics.spearman([1, 1, 1], [1, 2, 3]))
    assert metrics.spearman([1, 2, 3], [5, 5, 5]) == 0.0  # output that ignores its input follows none of it
    slope, icpt = metrics.loglog_slope(x, 3 * x**0.7)
    assert abs(slope - 0.7) < 1e-9 and abs(icpt - np.log(3)) < 1e-9
    assert np.isnan(metrics.loglog_slope([1, 2], [0, 1])[0])  # a non-positive value has no logarithm
