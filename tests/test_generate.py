"""Windowed generation: determinism, length, joins, style controls, progress/cancel, and an overfit check."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from test_checkpoint import make_tiny

from gesture_core.audio import SAMPLE_RATE, AudioFeatures
from gesture_core.checkpoint import load_checkpoint
from gesture_core.errors import Cancelled, ConfigError, SkeletonError
from gesture_core.generate import (
    StyleSchedule,
    StyleSpec,
    _AudioSource,
    crossfade,
    generate,
    generate_result,
    join_frames,
    style_embedding,
    window_starts,
    window_tapers,
)
from gesture_core.motion import Motion
from gesture_core.rotations import axis_angle_to_quat, quat_mul
from gesture_core.skeleton import Skeleton, zeggs, zeggs_mean_pose


def gesture_motion(n: int, freq: float = 1.5, joint: str = "RightArm", amp: float = 0.8, sway: float = 0.0) -> Motion:
    """A 60 fps motion on the ZeroEGGS skeleton: mean pose with one joint swinging and optional body sway."""
    skel = zeggs()
    rot = np.repeat(zeggs_mean_pose()[None], n, axis=0)
    t = np.arange(n) / 60.0
    j = skel.index(joint)
    aa = np.zeros((n, 3))
    aa[:, 2] = amp * np.sin(2 * np.pi * freq * t)
    rot[:, j] = quat_mul(rot[:, j], axis_angle_to_quat(aa))
    root = np.tile(skel.offsets[0], (n, 1))
    root[:, 0] += sway * np.sin(2 * np.pi * 0.5 * t)
    return Motion.from_root(skel, 60, root, rot)


def speech_like(seconds: float, seed: int = 0, f0: float = 180.0) -> np.ndarray:
    """Syllable-like bursts of a harmonic tone plus noise, 16 kHz."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * SAMPLE_RATE))) / SAMPLE_RATE
    env = np.clip(np.sin(2 * np.pi * 3.0 * t + rng.uniform(0, 6)), 0, None) ** 2
    tone = sum(np.sin(2 * np.pi * f0 * k * t) / k for k in range(1, 5))
    return (0.3 * env * tone + 0.01 * rng.standard_normal(t.size)).astype(np.float32)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path, *_ = make_tiny(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")
    return load_checkpoint(path)


@pytest.fixture(scope="module")
def style_clip():
    return gesture_motion(120)


def _gen(tiny, audio, style, **kw):
    kw.setdefault("steps", 4)
    return generate_result(audio, style, checkpoint=tiny, **kw)


# ------------------------------------------------------------------------------------------ plumbing


def test_window_starts_cover_the_clip():
    for n in (1, 31, 32, 33, 57, 500):
        starts = window_starts(n, 32, 8)
        assert starts[0] == 0 and starts[-1] + 32 >= n
        assert all(b - a == 24 for a, b in zip(starts, starts[1:]))
        assert len(starts) == 1 or starts[-2] + 32 < n  # no needless extra window
    with pytest.raises(ConfigError):
        window_starts(100, 8, 8)


def test_crossfade_removes_a_pop():
    """Two smooth windows that disagree by an offset join without a jump larger than inside the windows."""
    f = np.sin(2 * np.pi * np.arange(72)[:, None] / 60.0) * 10
    s = 8
    a, b = f[:40], f[32:] + 5.0  # the next window starts S frames early and is offset: a hard cut jumps by 5
    joined = np.concatenate([a[:-s], crossfade(a[-s:], b[:s]), b[s:]])
    within = np.abs(np.diff(f, axis=0)).max()
    assert np.abs(joined - f)[:32].max() == 0 and np.allclose(joined[40:], f[40:] + 5)
    assert np.abs(np.diff(joined, axis=0)).max() <= within + 1.5 * 5.0 / (s + 1)
    hard = np.concatenate([a, b[s:]])
    assert np.abs(np.diff(hard, axis=0)).max() > 4.0


def test_schedule_weights_are_smooth_and_convex():
    sch = StyleSchedule([(0.0, StyleSpec(label="a")), (2.0, StyleSpec(label="b"))], transition=1.0)
    w = sch.weights(np.arange(0, 240))
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert np.all(w[:90, 0] == 1.0) and np.all(w[150:, 1] == 1.0)  # before 1.5 s / after 2.5 s
    assert np.all(np.diff(w[:, 1]) >= 0) and np.abs(np.diff(w[:, 1])).max() < 2.0 / 60
    assert 0.45 < w[120, 1] < 0.55


def test_audio_windows_match_whole_clip_features():
    """Per-window feature computation gives the same rows as the whole-clip features (no edge effects)."""
    from gesture_core.audio import compute_features

    wave = speech_like(2.0)
    whole = compute_features(wave)
    src = _AudioSource(wave, ("mel", "energy", "raw"))
    win = src.window(40, 80)
    np.testing.assert_allclose(win["mel"], whole.mel[40:80], atol=1e-4)
    np.testing.assert_allclose(win["raw"], whole.raw[40:80])
    feat_src = _AudioSource(whole, ("mel", "energy"))
    np.testing.assert_allclose(feat_src.window(100, 130)["mel"][:20], whole.mel[100:120])
    assert isinstance(whole, AudioFeatures)


# ------------------------------------------------------------------------------------------ generation


def test_seed_determinism_and_difference(tiny, style_clip):
    wave = speech_like(1.0)
    style = StyleSpec(clip=style_clip)
    a = _gen(tiny, wave, style, seed=3)
    b = _gen(tiny, wave, style, seed=3)
    c = _gen(tiny, wave, style, seed=4)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.motion.rotations, b.motion.rotations)
    assert np.abs(a.features - c.features).mean() > 1e-2


def test_every_sampler_is_seeded_and_the_ode_samplers_agree(tiny):
    """Each sampler gives the same motion for the same seed; DDIM (eta 0) and DPM-Solver++ solve the same probability
    flow ODE from the same initial noise, so with enough steps they land far closer to each other than to a sample
    from another seed."""
    wave, style = speech_like(0.5), StyleSpec(label=tiny.labels[0])
    runs = {}
    for sampler, steps in (("ddpm", 6), ("ddim", 40), ("dpmpp", 40)):
        a = _gen(tiny, wave, style, sampler=sampler, steps=steps, seed=5).features
        np.testing.assert_array_equal(a, _gen(tiny, wave, style, sampler=sampler, steps=steps, seed=5).features)
        runs[sampler] = a
    other = _gen(tiny, wave, style, sampler="dpmpp", steps=40, seed=6).features
    gap, spread = np.abs(runs["ddim"] - runs["dpmpp"]).mean(), np.abs(other - runs["dpmpp"]).mean()
    assert gap < 0.2 * spread, (gap, spread)


def test_bad_sampler_and_steps(tiny):
    with pytest.raises(ConfigError, match="sampler"):
        _gen(tiny, speech_like(0.5), StyleSpec(label=tiny.labels[0]), sampler="euler")
    for bad in (0, 1001, 2.5):
        with pytest.raises(ConfigError, match="steps"):
            _gen(tiny, speech_like(0.5), StyleSpec(label=tiny.labels[0]), steps=bad)


@pytest.mark.parametrize("seconds", [2.345, 0.3])
def test_long_clip_is_covered_by_overlapping_windows(tiny, seconds):
    """Frame count = round(d * 60); a long clip is split into windows that each share `overlap` frames with the
    next and together cover every frame (the joins' smoothness is the tapers': test_window_tapers_*)."""
    wave = speech_like(seconds, seed=1)
    r = _gen(tiny, wave, StyleSpec(label=tiny.labels[1]), seed=0)
    n = round(len(wave) / SAMPLE_RATE * 60)
    assert r.motion.n_frames == n and r.features.shape[0] == n
    assert r.motion.skeleton.n_joints == 75 and r.motion.fps == 60
    if seconds < 1:
        assert len(r.windows) == 1
        return
    assert len(r.windows) >= 4 and r.windows[0][0] == 0 and r.windows[-1][1] == n
    assert all(b0 - a1 == r.overlap for (_, b0), (a1, _) in zip(r.windows[:-2], r.windows[1:-1]))


def test_window_tapers_share_every_frame_out_exactly():
    w = window_tapers(4, 32, 12)[..., 0]
    total = np.zeros(3 * 20 + 32)
    for k, a in enumerate(window_starts(3 * 20 + 32, 32, 12)):
        total[a : a + 32] += w[k]
    np.testing.assert_allclose(total, 1.0, atol=1e-6)
    assert np.all(np.diff(w[1, :12]) > 0) and w[0, 0] == 1.0 and w[-1, -1] == 1.0  # no taper at the clip's ends
    assert window_tapers(1, 32, 12).min() == 1.0


@pytest.mark.parametrize("sampler", ["dpmpp", "ddpm"])
def test_windows_are_denoised_together(tiny, monkeypatch, sampler):
    """Every network call sees all windows of a short clip at one noise level (one call per step, not one per
    window and step), so each step's estimate is shared across the joins; no seed frames are passed."""
    calls = []
    orig = tiny.model.denoise

    def spy(x_t, t, c, seed=None, seed_mask=None, latent=False):
        calls.append((x_t.shape[0], t.unique().numel(), seed is None and seed_mask is None))
        return orig(x_t, t, c, seed, seed_mask, latent)

    monkeypatch.setattr(tiny.model, "denoise", spy)
    r = _gen(tiny, speech_like(2.0, seed=2), StyleSpec(label=tiny.labels[0]), seed=3, sampler=sampler, steps=4)
    assert len(r.windows) >= 3 and r.overlap == join_frames(tiny.config.window)
    assert calls == [(len(r.windows), 1, True)] * 4


def test_memory_does_not_scale_with_the_whole_clip(tiny, monkeypatch):
    """Audio is encoded per window, JOINT_BATCH windows a call: encode_audio never sees more than that many windows
    of W + 2 * context frames, and batching them gives the conditions one window at a time would."""
    from gesture_core import generate as G

    seen = []
    orig = tiny.model.encode_audio

    def spy(audio):
        seen.append(tuple(next(iter(audio.values())).shape[:2]))
        return orig(audio)

    monkeypatch.setattr(tiny.model, "encode_audio", spy)
    monkeypatch.setattr(G, "JOINT_BATCH", 2)
    r = _gen(tiny, speech_like(3.0), StyleSpec(label=tiny.labels[0]), steps=1)
    assert len(r.windows) > 5 and len(seen) == math.ceil(len(r.windows) / 2)
    assert {t for _, t in seen} == {tiny.config.window + 2 * G.AUDIO_CONTEXT} and max(b for b, _ in seen) == 2
    src = G._AudioSource(speech_like(3.0), tiny.config.audio_kinds)
    starts = [a for a, _ in r.windows]
    keys = G.style_embedding(tiny, StyleSpec(label=tiny.labels[0]))[None]
    with torch.no_grad():
        batched = G._window_conditions(tiny, src, starts, tiny.config.window, keys, None, torch.device("cpu"), True)
        monkeypatch.setattr(G, "JOINT_BATCH", 1)
        single = G._window_conditions(tiny, src, starts, tiny.config.window, keys, None, torch.device("cpu"), True)
    for b, s in zip(batched, single):
        torch.testing.assert_close(b, s, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------ style


def test_label_and_blend_embeddings(tiny, style_clip):
    e_lab = style_embedding(tiny, StyleSpec(label=tiny.labels[2]))
    assert torch.equal(e_lab, tiny.label_embeddings[2])
    a, b = StyleSpec(clip=style_clip), StyleSpec(label=tiny.labels[0])
    e_a = style_embedding(tiny, a, temperature=0.0)
    e_b = style_embedding(tiny, b, temperature=0.0)
    torch.testing.assert_close(style_embedding(tiny, a.blended(b, 0.0), temperature=0.0), e_a)
    torch.testing.assert_close(style_embedding(tiny, a.blended(b, 1.0), temperature=0.0), e_b)
    torch.testing.assert_close(style_embedding(tiny, a.blended(b, 0.25), temperature=0.0), 0.75 * e_a + 0.25 * e_b)
    with pytest.raises(ConfigError, match="known labels"):
        style_embedding(tiny, StyleSpec(label="NoSuchStyle"))
    with pytest.raises(ConfigError, match="blend weight"):
        a.blended(b, 1.5)


def test_temperature(tiny, style_clip):
    spec = StyleSpec(clip=style_clip)
    g = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
    z0 = [style_embedding(tiny, spec, 0.0, g(s)) for s in (1, 2)]
    torch.testing.assert_close(z0[0], z0[1])
    z1 = [style_embedding(tiny, spec, 1.0, g(s)) for s in (1, 2)]
    assert not torch.allclose(z1[0], z1[1])
    # the whole generation with temperature 0: the style is the posterior mean whatever the seed
    wave = speech_like(0.5)
    a = _gen(tiny, wave, spec, seed=5, temperature=0.0)
    b = _gen(tiny, wave, spec, seed=5, temperature=0.0)
    np.testing.assert_array_equal(a.features, b.features)


def test_style_range_and_skeleton_checks(tiny, style_clip):
    with pytest.raises(ConfigError, match="outside"):
        _gen(tiny, speech_like(0.5), StyleSpec(clip=style_clip, frame_range=(10, 500)))
    with pytest.raises(ConfigError, match="too short"):
        _gen(tiny, speech_like(0.5), StyleSpec(clip=style_clip, frame_range=(0, 20)))
    r = _gen(tiny, speech_like(0.5), StyleSpec(clip=style_clip, frame_range=(30, 100)))
    assert r.motion.n_frames == 30
    small = Skeleton(["Hips", "Spine"], [-1, 0], [[0, 90, 0], [0, 10, 0]])
    bad = Motion(small, 60, np.zeros((80, 2, 3)), np.tile([1.0, 0, 0, 0], (80, 2, 1)))
    with pytest.raises(SkeletonError, match="missing") as ei:
        _gen(tiny, speech_like(0.5), StyleSpec(clip=bad))
    assert "73 joint(s) missing" in str(ei.value) and "Spine1" in str(ei.value)


def test_style_example_is_read_with_the_models_root_joint(tmp_path):
    """A model trained on features rooted at Spine2 (ZeroEGGS's, all checkpoints from before the root was stored)
    embeds the example from Spine2-rooted features, one trained on Hips from Hips-rooted ones."""
    from gesture_core.features import motion_to_features, normalize_facing
    from gesture_core.generate import style_embedding

    path, *_ = make_tiny(tmp_path / "t.safetensors")
    loaded = load_checkpoint(path)
    sway = gesture_motion(120, joint="Spine1", amp=0.2)  # the chest sways over still hips
    want = {}
    for root in ("Hips", "Spine2"):
        x = torch.as_tensor(np.asarray(loaded.stats.normalize(motion_to_features(normalize_facing(sway), root)),
                                       dtype=np.float32))[None]
        want[root] = loaded.model.encode_style(x, sample=False)[0][0]
    assert (want["Hips"] - want["Spine2"]).abs().max() > 1e-4  # the two roots do give different inputs
    for root in ("Hips", "Spine2"):
        loaded.config.root_joint = root
        got = style_embedding(loaded, StyleSpec(clip=sway), temperature=0.0)
        assert torch.allclose(got, want[root], atol=1e-5), root


def test_style_clip_at_other_frame_rate_is_resampled_to_the_same_motion(tiny):
    """A 30 fps example of a 1.5 Hz swing is read as 60 fps with the swing still at 1.5 Hz (the 60 fps original,
    within the interpolation error), and generation accepts it."""
    from gesture_core.generate import load_style_motion

    m60 = gesture_motion(241)
    m30 = Motion(m60.skeleton, 30, m60.positions[::2], m60.rotations[::2])
    got = load_style_motion(m30, skeleton=m60.skeleton)
    assert got.fps == 60 and got.n_frames == 241
    assert np.abs(got.rotations - m60.rotations).max() < 0.02
    slow = Motion(m60.skeleton, 60, m30.positions, m30.rotations)  # the same frames read at the wrong rate
    assert np.abs(load_style_motion(slow, skeleton=m60.skeleton).rotations[:121] - m60.rotations[:121]).max() > 0.1
    r = _gen(tiny, speech_like(0.5), StyleSpec(clip=m30), temperature=0.0)
    assert np.isfinite(r.features).all()


def test_schedule_changes_style_smoothly(tiny, style_clip):
    wave = speech_like(2.0)
    a, b = StyleSpec(label=tiny.labels[0]), StyleSpec(label=tiny.labels[1])
    pure_a = _gen(tiny, wave, a, seed=0)
    pure_b = _gen(tiny, wave, b, seed=0)
    sch = _gen(tiny, wave, StyleSchedule([(0.0, a), (1.0, b)], transition=0.5), seed=0)
    np.testing.assert_allclose(sch.features[:20], pure_a.features[:20], rtol=1e-4, atol=1e-3)  # first window: A
    assert np.abs(sch.features - pure_a.features).mean() > 1e-3
    assert np.abs(sch.features - pure_b.features).mean() > 1e-3
    # a schedule with one key equals the plain style
    one = _gen(tiny, wave, StyleSchedule([(0.0, a)]), seed=0)
    np.testing.assert_allclose(one.features, pure_a.features, rtol=1e-5, atol=1e-4)


def test_guidance(tiny, style_clip):
    wave = speech_like(0.5)
    spec = StyleSpec(clip=style_clip)
    g1 = _gen(tiny, wave, spec, guidance=1.0, temperature=0.0)
    g0 = _gen(tiny, wave, spec, guidance=0.0, temperature=0.0)
    g3 = _gen(tiny, wave, spec, guidance=3.0, temperature=0.0)
    assert np.abs(g1.features - g0.features).mean() > 1e-3
    assert np.abs(g3.features - g1.features).mean() > 1e-3
    # guidance 0 is the unconditional model: it ignores which style was asked for
    other = _gen(tiny, wave, StyleSpec(label=tiny.labels[0]), guidance=0.0)
    np.testing.assert_allclose(other.features, g0.features, rtol=1e-4, atol=1e-3)


def test_end_t_stops_the_chain_early_by_flag_or_by_the_checkpoints_recommendation(tmp_path, style_clip):
    """end_t: the network is never asked below that timestep and the motion is its clean estimate there; None
    takes the checkpoint's recommendation, a given value (0 = all the way) wins over it."""
    plain_path, *_ = make_tiny(tmp_path / "plain.safetensors")
    rec_path, *_ = make_tiny(tmp_path / "rec.safetensors", sampling={"end_t": 60})
    plain, rec = load_checkpoint(plain_path), load_checkpoint(rec_path)
    seen = []
    denoise = plain.model.denoise

    def spy(x_t, t, c, *a, **k):
        seen.append(int(t.min()))
        return denoise(x_t, t, c, *a, **k)

    plain.model.denoise = spy
    wave, spec = speech_like(1.0), StyleSpec(clip=style_clip)
    full = _gen(plain, wave, spec, temperature=0.0)
    assert min(seen) == 0
    seen.clear()
    short = _gen(plain, wave, spec, temperature=0.0, end_t=60)
    assert min(seen) == 60 and len(seen) == 4  # the same number of steps, spread over 999 .. 60
    assert np.abs(short.features - full.features).mean() > 1e-4
    np.testing.assert_array_equal(_gen(rec, wave, spec, temperature=0.0).features, short.features)
    np.testing.assert_array_equal(_gen(rec, wave, spec, temperature=0.0, end_t=0).features, full.features)
    for bad in (1000, -1, 2.5):  # never rounded to a timestep it was not
        with pytest.raises(ConfigError, match=f"end_t must be a whole timestep in \\[0, 999\\], got {bad}"):
            _gen(plain, wave, spec, end_t=bad)


def test_retime_moves_the_sampled_stroke_ends_onto_the_speech_by_flag_or_by_recommendation(tmp_path, style_clip):
    """retime: the sampled motion, retimed by gesture_core.rhythm onto the speech's onsets (the poses kept, no
    frame further than the shift); None takes the checkpoint's recommendation, a given 0 switches it off."""
    from gesture_core import rhythm
    from gesture_core.features import motion_to_features

    plain_path, *_ = make_tiny(tmp_path / "plain.safetensors")
    rec_path, *_ = make_tiny(tmp_path / "rec.safetensors", sampling={"retime": 0.3})
    plain, rec = load_checkpoint(plain_path), load_checkpoint(rec_path)
    wave, spec = speech_like(3.0), StyleSpec(clip=style_clip)
    sampled = _gen(plain, wave, spec, temperature=0.0)
    assert sampled.timing is None and sampled.sampled is None
    out = _gen(plain, wave, spec, temperature=0.0, retime=0.3)
    np.testing.assert_array_equal(out.sampled.rotations, sampled.motion.rotations)
    expect, timing = rhythm.retime_to_speech(sampled.motion, _AudioSource(wave, ("mel",)).log_mel(), 0.3)
    np.testing.assert_array_equal(out.timing, timing)
    np.testing.assert_array_equal(out.motion.rotations, expect.rotations)
    shift = np.abs(out.timing - np.arange(out.motion.n_frames))
    assert shift.max() > 1.0, "the warp moved nothing"
    assert shift.max() <= 18.0 + 1e-9, "a frame was shown further than 0.3 s from its own time"
    assert out.motion.n_frames == sampled.motion.n_frames
    np.testing.assert_allclose(out.features, motion_to_features(out.motion, plain.config.root_joint))
    np.testing.assert_array_equal(_gen(rec, wave, spec, temperature=0.0).motion.rotations, out.motion.rotations)
    assert _gen(rec, wave, spec, temperature=0.0, retime=0).timing is None
    for bad in (0.6, -0.1, float("nan")):
        with pytest.raises(ConfigError, match="retime must be a number of seconds from 0 \\(off\\) to 0.5"):
            _gen(plain, wave, spec, retime=bad)


def test_smooth_filters_the_sampled_motion_by_flag_or_by_recommendation(tmp_path, style_clip):
    """smooth: the same sample convolved over time with a Gaussian of that sd (frames), so its jerk falls; None takes
    the checkpoint's recommendation, a given 0 switches it off; out-of-range values are refused before any work."""
    from gesture_core.features import smooth_over_time
    from training.metrics import jitter

    plain_path, *_ = make_tiny(tmp_path / "plain.safetensors")
    rec_path, *_ = make_tiny(tmp_path / "rec.safetensors", sampling={"smooth": 3})
    plain, rec = load_checkpoint(plain_path), load_checkpoint(rec_path)
    wave, spec = speech_like(3.0), StyleSpec(clip=style_clip)
    raw = _gen(plain, wave, spec, temperature=0.0)
    soft = _gen(plain, wave, spec, temperature=0.0, smooth=3)
    # the same sample, filtered (the last frames differ: the chain runs past the clip to fill its last window)
    np.testing.assert_allclose(soft.features[:-9], smooth_over_time(raw.features, 3)[:-9], atol=1e-3)
    assert jitter(soft.motion.world()[1]) < 0.3 * jitter(raw.motion.world()[1])
    np.testing.assert_array_equal(_gen(rec, wave, spec, temperature=0.0).features, soft.features)
    np.testing.assert_array_equal(_gen(rec, wave, spec, temperature=0.0, smooth=0).features, raw.features)
    for bad in (-1, 10.5, float("nan")):
        with pytest.raises(ConfigError, match="smooth must be a number of frames in \\[0, 10\\]"):
            _gen(plain, wave, spec, smooth=bad)


def test_smooth_over_time_keeps_gesture_rates_and_removes_buzz():
    """sd 2 frames at 60 fps: a 1 Hz swing keeps 97% of its amplitude, 20 Hz buzz loses over 99%; constants and
    ends stay put (edge padding), any trailing shape is kept."""
    from gesture_core.features import smooth_over_time

    t = np.arange(600) / 60.0
    slow, buzz = np.sin(2 * np.pi * 1.0 * t), np.sin(2 * np.pi * 20.0 * t)
    x = np.stack([slow, buzz, np.full_like(t, 5.0)], -1)[:, None, :]  # (F, 1, 3)
    y = smooth_over_time(x, 2.0)
    assert y.shape == x.shape
    mid = slice(60, 540)
    assert 0.97 < np.abs(y[mid, 0, 0]).max() <= 1.0
    assert np.abs(y[mid, 0, 1]).max() < 0.01
    np.testing.assert_allclose(y[:, 0, 2], 5.0)
    np.testing.assert_array_equal(smooth_over_time(x, 0), x)


def test_first_pose_seeds_the_start(tiny):
    from gesture_core.features import motion_to_features

    pose = gesture_motion(1, amp=0.0)
    pose.rotations[0, pose.skeleton.index("LeftArm")] = axis_angle_to_quat(np.array([0.0, 0.0, 1.2]))
    target = motion_to_features(Motion(pose.skeleton, 60, np.repeat(pose.positions, 4, 0), np.repeat(pose.rotations, 4, 0)))[0]
    wave = speech_like(1.0)
    free = _gen(tiny, wave, StyleSpec(label=tiny.labels[0]), seed=0)
    seeded = _gen(tiny, wave, StyleSpec(label=tiny.labels[0]), seed=0, first_pose=pose)
    from gesture_core.features import feature_slices

    rot = feature_slices(75)["rot6d"]
    err_seeded = np.abs(seeded.features[0, rot] - target[rot]).mean()
    err_free = np.abs(free.features[0, rot] - target[rot]).mean()
    assert err_seeded < 1e-4 < 0.1 * err_free  # frame 0 is the pose itself


def test_generate_returns_motion_and_accepts_audio_features(tiny):
    from gesture_core.audio import compute_features

    wave = speech_like(0.7)
    m = generate(wave, StyleSpec(label=tiny.labels[0]), checkpoint=tiny, steps=3)
    assert isinstance(m, Motion) and m.n_frames == 42
    m2 = generate(compute_features(wave), StyleSpec(label=tiny.labels[0]), checkpoint=tiny, steps=3)
    assert m2.n_frames == 42


# ------------------------------------------------------------------------------------------ progress


def test_progress_and_cancel(tiny):
    calls = []
    wave = speech_like(1.5)
    r = _gen(tiny, wave, StyleSpec(label=tiny.labels[0]), steps=3, progress=lambda d, t: calls.append((d, t)))
    done = [d for d, _ in calls]
    assert done == sorted(done) and len(set(done)) == len(done)
    assert calls[-1][0] == calls[-1][1] == 3 * len(r.windows)
    n = {"k": 0}

    def cancel():
        n["k"] += 1
        return n["k"] > 4

    with pytest.raises(Cancelled):
        _gen(tiny, wave, StyleSpec(label=tiny.labels[0]), steps=3, cancel=cancel)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda(tiny, style_clip):
    r = _gen(tiny, speech_like(1.0), StyleSpec(clip=style_clip), device="cuda", guidance=2.0)
    assert np.isfinite(r.features).all()
    tiny.to("cpu")


def test_pretrained_ast_layout_reads_fbank(tmp_path):
    """A model in the paper's pretrained-AST layout gets a 100 fps fbank computed per window."""
    path, *_ = make_tiny(
        tmp_path / "p.safetensors", ast_pretrained=True, ast_mel_bins=128, ast_frames=64, ast_patch=(16, 16),
        ast_stride=(10, 10),
    )  # fmt: skip
    lm = load_checkpoint(path)
    r = generate_result(speech_like(1.0), StyleSpec(label=lm.labels[0]), checkpoint=lm, steps=2)
    assert r.motion.n_frames == 60 and np.isfinite(r.features).all()


# ------------------------------------------------------------------------------------------ overfit


OVERFIT_STEPS = 300


@pytest.mark.slow
def test_overfit_two_clips(tmp_path):
    """A tiny model memorises two clips in CPU-minutes and then reproduces each from its own audio and style:
    the error is far below the distance between the two clips."""
    from gesture_core.checkpoint import save_checkpoint
    from gesture_core.features import FeatureStats, motion_to_features
    from gesture_core.generate import AUDIO_CONTEXT
    from gesture_core.models.gesture_model import GestureModel, ModelConfig

    torch.manual_seed(0)
    W = 64
    cfg = ModelConfig.preset("tiny", window=W, seed_frames=8, dropout=0.0, style_dropout=0.0)
    model = GestureModel(cfg)
    clips = [gesture_motion(W, 1.5, "RightArm", 0.9), gesture_motion(W, 2.5, "LeftForeArm", 1.0, sway=8.0)]
    waves = [speech_like(W / 60, seed=0, f0=140.0), speech_like(W / 60, seed=1, f0=320.0) * 2.0]
    feats = [motion_to_features(c) for c in clips]
    stats = FeatureStats.compute(feats)
    x0 = torch.as_tensor(np.stack([stats.normalize(f) for f in feats]), dtype=torch.float32)  # (2, W, D)
    m = AUDIO_CONTEXT
    srcs = [_AudioSource(w, ("energy", "mel")) for w in waves]
    wins = [s.window(-m, W + m) for s in srcs]
    audio = {k: torch.as_tensor(np.stack([w[k] for w in wins])) for k in ("energy", "mel")}
    diff = model.diffusion
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=OVERFIT_STEPS, pct_start=0.1)
    reps = 4
    t0 = time.time()
    model.train()
    for _step in range(OVERFIT_STEPS):
        a = model.encode_audio(audio)[:, m : m + W]
        e, _, _ = model.encode_style(x0, sample=False)
        c = model.condition(a, e)
        xb, cb = x0.repeat(reps, 1, 1), c.repeat(reps, 1, 1)
        t = diff.sample_t(xb.shape[0])
        noise = torch.randn_like(xb)
        _, x0_hat = model.predict(diff.q_sample(xb, t, noise), t, cb)  # the tiny preset predicts x0
        loss = torch.mean((x0_hat - xb) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    train_s = time.time() - t0
    path = save_checkpoint(tmp_path / "overfit.safetensors", model, cfg, stats)
    lm = load_checkpoint(path)
    outs = [
        generate_result(waves[i], StyleSpec(clip=clips[i]), checkpoint=lm, sampler="ddim", steps=50, temperature=0.0, seed=i)
        for i in range(2)
    ]
    def body(motion):  # world joint positions relative to the start on the ground (generation starts at the origin)
        wp = motion.world()[1]
        return wp - wp[:1, :1] * np.array([1.0, 0.0, 1.0])

    world = [body(c) for c in clips]
    gen = [body(o.motion) for o in outs]
    between = np.linalg.norm(world[0] - world[1], axis=-1).mean()
    for i in range(2):
        err = np.linalg.norm(gen[i] - world[i], axis=-1).mean()
        cross = np.linalg.norm(gen[i] - world[1 - i], axis=-1).mean()
        print(f"overfit clip {i}: err {err:.2f} cm, other clip {cross:.2f} cm, between {between:.2f} cm, train {train_s:.0f} s")
        assert err < 0.3 * between, (i, err, between)
        assert err < 0.3 * cross
