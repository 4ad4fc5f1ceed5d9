"""Long takes in segments: continuous joins, one style, bounded pieces, a BVH written piece by piece."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_checkpoint import make_tiny
from test_generate import gesture_motion, speech_like

from gesture_core import long_take
from gesture_core.bvh import read_bvh, write_bvh, write_bvh_pieces
from gesture_core.checkpoint import load_checkpoint
from gesture_core.errors import ConfigError
from gesture_core.generate import StyleSchedule, StyleSpec, generate_result
from gesture_core.motion import Motion

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path, *_ = make_tiny(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", sampling={"smooth": 2.0})
    return load_checkpoint(path)


def _concat(pieces: list[Motion]) -> Motion:
    return Motion(pieces[0].skeleton, pieces[0].fps, np.concatenate([m.positions for m in pieces]),
                  np.concatenate([m.rotations for m in pieces]))


def test_segments_are_counted_from_the_segment_length():
    assert long_take.n_segments(3660) == 1 and long_take.n_segments(3661) == 2
    assert long_take.n_segments(60 * 60 * 60) == 60
    assert long_take.n_segments(500, segment_s=2.0) == 5


def test_a_take_of_one_segment_is_generate_result_exactly(tiny):
    wave, spec = speech_like(2.0), StyleSpec(clip=gesture_motion(120))
    (only,) = list(long_take.generate_segments(wave, spec, tiny, seed=4, steps=3))
    np.testing.assert_array_equal(only.rotations, generate_result(wave, spec, tiny, seed=4, steps=3).motion.rotations)


@pytest.mark.parametrize("schedule", [False, True])
def test_segments_add_up_and_stay_bounded(tiny, monkeypatch, schedule):
    """6 s in 2 s segments: 3 pieces adding up to the take, the root continuing across the joins; no sampling call
    sees more than a segment plus its lead and look-ahead; the same seed gives the same take."""
    seen = []
    orig = long_take.generate_result

    def spy(audio, *a, **kw):
        seen.append(len(audio))
        return orig(audio, *a, **kw)

    monkeypatch.setattr(long_take, "generate_result", spy)
    wave = speech_like(6.0)
    style = StyleSpec(clip=gesture_motion(120, amp=0.8))
    if schedule:
        style = StyleSchedule([(0.0, style), (3.0, StyleSpec(clip=gesture_motion(120, amp=0.2, freq=0.7)))])
    pieces = list(long_take.generate_segments(wave, style, tiny, seed=1, segment_s=2.0, steps=3))
    assert [m.n_frames for m in pieces] == [120, 120, 120]
    per = 16000 / 60
    assert len(seen) == 3 and max(seen) <= round((120 + long_take.LEAD_FRAMES + long_take.LOOKAHEAD_FRAMES) * per) + 1
    take = _concat(pieces)
    root = take.world()[1][:, 0]
    steps = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=-1)
    assert steps[[119, 239]].max() <= 1.5 * np.percentile(steps, 99) + 1e-6, "the root jumped at a join"
    again = _concat(list(long_take.generate_segments(wave, style, tiny, seed=1, segment_s=2.0, steps=3)))
    np.testing.assert_array_equal(again.rotations, take.rotations)


@pytest.mark.slow
def test_the_bundled_model_joins_segments_without_a_pop():
    """The shipped model, 9 s of speech in 3 s segments: at each join the fastest joint moves no more than it does
    at the take's 90th-percentile frame (pinning alone left joins as fast as the take's fastest frame)."""
    from gesture_core.audio import load_audio

    wave = load_audio(EXAMPLES / "speech.wav")[: 16000 * 9]
    pieces = list(long_take.generate_segments(wave, StyleSpec(clip=EXAMPLES / "style_oration.bvh"), None, seed=0,
                                              segment_s=3.0, steps=8))
    assert [m.n_frames for m in pieces] == [180, 180, 180]
    wp = _concat(pieces).world()[1]
    step = np.linalg.norm(np.diff(wp, axis=0), axis=-1).max(axis=1)
    for j in (179, 359):
        assert step[j] <= np.percentile(step, 90), (j, step[j], np.percentile(step, [50, 90, 99]))


def test_segment_errors_come_before_any_work(tiny):
    with pytest.raises(ConfigError, match="segment_s must be at least 2"):
        next(long_take.generate_segments(speech_like(1.0), StyleSpec(clip=gesture_motion(120)), tiny, segment_s=1.0))
    from gesture_core.audio import compute_features

    with pytest.raises(ConfigError, match="as a file or a 16 kHz waveform"):
        next(long_take.generate_segments(compute_features(speech_like(1.0)), StyleSpec(clip=gesture_motion(120)), tiny))


def test_bvh_written_in_pieces_is_the_bvh_of_the_whole(tmp_path):
    m = gesture_motion(50)
    pieces = [Motion(m.skeleton, m.fps, m.positions[a:b], m.rotations[a:b]) for a, b in ((0, 20), (20, 21), (21, 50))]
    write_bvh(m, tmp_path / "whole.bvh")
    assert write_bvh_pieces(iter(pieces), tmp_path / "parts.bvh", m.skeleton, 50, m.fps) == 50
    assert (tmp_path / "parts.bvh").read_bytes() == (tmp_path / "whole.bvh").read_bytes()
    assert read_bvh(tmp_path / "parts.bvh").n_frames == 50
    for n, needle in ((49, "run past the 49 frames"), (51, "50 frames written, 51 announced")):
        with pytest.raises(ValueError, match=needle):
            write_bvh_pieces(iter(pieces), tmp_path / "bad.bvh", m.skeleton, n, m.fps)


def test_kept_frames_are_kept_exactly_and_checked(tiny):
    """generate_result(keep=(frames, features)): the output has exactly those features there and differs elsewhere;
    a wrong shape, frames outside the clip, every frame, or a kept frame beside a first pose is refused."""
    wave, spec = speech_like(2.0), StyleSpec(clip=gesture_motion(120))
    free = generate_result(wave, spec, tiny, seed=2, steps=3)
    at = np.r_[0:30, 100:120]
    given = free.features[40:90]
    r = generate_result(wave, spec, tiny, seed=2, steps=3, keep=(at, given))
    np.testing.assert_array_equal(r.features[at], given)
    assert not np.allclose(r.features[30:100], free.features[30:100])
    D = given.shape[1]
    for bad, needle in (((at, given[:, :5]), f"must be \\(frames, {D}\\) features"),
                        ((np.r_[0:49, 500], given), "distinct frames of the clip's 120"),
                        ((np.arange(120), free.features), "fewer than all")):
        with pytest.raises(ConfigError, match=needle):
            generate_result(wave, spec, tiny, steps=3, keep=bad)
    with pytest.raises(ConfigError, match="not both"):
        generate_result(wave, spec, tiny, steps=3, keep=(at, given), first_pose=gesture_motion(10))
