"""Unseen style examples: valid ZeroEGGS motions that span calm to lively, and transforms that do what they say."""

import numpy as np
import pytest

from training import metrics
from training.unseen_styles import amplitude_scaled, arm_led_clip, time_stretched, unseen_examples


def _hands(motion):
    ids = [motion.skeleton.index(n) for n in metrics.HAND_JOINTS]
    return float(metrics.hand_speed(motion.world()[1], ids).mean())


def test_examples_are_valid_75_joint_motions_spanning_10x_in_hand_speed():
    sources = [arm_led_clip(14.0, 0.8, 8.0, seed=s) for s in range(2)]  # stand-ins for ground-truth takes
    examples = unseen_examples(sources, 20, 6.0)
    assert len(examples) == 20 and {e.family for e in examples} == {"stretched", "arm-led"}
    for e in examples:
        m = e.motion
        assert m.skeleton.n_joints == 75 and m.n_frames == 360 and m.fps == 60
        assert np.isfinite(m.world()[1]).all() and np.allclose(np.linalg.norm(m.rotations, axis=-1), 1.0)
    arm = [_hands(e.motion) for e in examples if e.family == "arm-led"]
    assert max(arm) / min(arm) >= 10 and arm[-1] / arm[0] >= 10  # the calmest first, the liveliest last
    every = [_hands(e.motion) for e in examples]
    assert max(every) / min(every) >= 10
    assert len({e.name for e in examples}) == 20


def test_stretching_and_scaling_change_hand_speed_as_asked():
    clip = arm_led_clip(12.0, 0.7, 6.0, seed=3)
    base = _hands(time_stretched(clip, 1.0, 300))
    assert _hands(time_stretched(clip, 2.0, 300)) == pytest.approx(2 * base, rel=0.15)
    assert _hands(time_stretched(clip, 0.5, 300)) == pytest.approx(0.5 * base, rel=0.15)
    same = amplitude_scaled(clip, 1.0)
    assert np.allclose(same.world()[1], clip.world()[1], atol=1e-6)
    big, small = amplitude_scaled(clip, 2.0), amplitude_scaled(clip, 0.3)
    assert _hands(big) == pytest.approx(2 * _hands(clip), rel=0.25)
    assert _hands(small) == pytest.approx(0.3 * _hands(clip), rel=0.25)
    assert np.array_equal(big.rotations[:, 0], clip.rotations[:, 0]) and np.array_equal(big.positions, clip.positions)
    with pytest.raises(ValueError, match="source frames"):
        time_stretched(clip, 2.0, 400)
