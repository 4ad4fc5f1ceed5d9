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
