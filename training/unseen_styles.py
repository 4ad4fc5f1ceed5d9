"""Style examples no training take resembles, to test whether generation follows an example it has never seen.

Two families: ground-truth clips time-stretched (0.5-2x playback rate) and amplitude-scaled (each joint's rotation
about its own mean over the clip, scaled 0.3-2x), and clips of an arm-led generator unlike ``training.synth``:
sinusoids plus smoothed noise on the shoulders, elbows and wrists of the mean pose, with no speech behind them,
from very calm to very lively (over 10x in hand speed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gesture_core import rotations as R
from gesture_core.motion import Motion

FPS = 60
SPEEDS = (0.5, 2.0)  # playback rates of the stretched clips
AMPLITUDES = (0.3, 2.0)  # rotation scales of the stretched clips
TEMPI_HZ = (0.3, 1.8)  # the arm-led clips' main frequency, calm to lively
ARM_DEG = (2.0, 16.0)  # ... and their shoulder amplitude
ARM_SHARE = {"Arm": 1.0, "ForeArm": 0.8, "Hand": 0.5, "Shoulder": 0.15}  # of the amplitude, per joint of each side


@dataclass
class Example:
    name: str
    family: str  # "stretched" (a transformed ground-truth clip) or "arm-led" (the generator here)
    motion: Motion


def time_stretched(motion: Motion, speed: float, frames: int) -> Motion:
    """``frames`` frames of the motion played ``speed`` times as fast (resampled with Motion.at_frames); the clip must
    hold (frames - 1) * speed + 1 frames."""
    if (frames - 1) * speed > motion.n_frames - 1 + 1e-9:
        raise ValueError(f"{frames} frames at {speed}x need {(frames - 1) * speed + 1:.0f} source frames, "
                         f"the clip has {motion.n_frames}")
    return motion.at_frames(np.arange(frames) * speed)


def mean_rotation(q: np.ndarray) -> np.ndarray:
    """(J, 4) per-joint mean of (F, J, 4) unit quaternions (sign-aligned to frame 0, averaged, normalised)."""
    q = np.where((q * q[:1]).sum(-1, keepdims=True) < 0, -q, q)
    return R.quat_normalize(q.mean(0))


def amplitude_scaled(motion: Motion, factor: float) -> Motion:
    """Every joint's local rotation moved ``factor`` times as far from the clip's mean rotation (axis-angle about it);
    the root keeps its rotation and position, so the body stays where it stood."""
    q = motion.rotations
    mean = np.broadcast_to(mean_rotation(q), q.shape)
    dev = R.quat_to_axis_angle(R.quat_mul(R.quat_inv(mean), q))
    out = R.quat_mul(mean, R.axis_angle_to_quat(dev * factor))
    out[:, 0] = q[:, 0]
    return Motion(motion.skeleton, motion.fps, motion.positions.copy(), R.quat_normalize(out))


def _smooth_noise(rng: np.random.Generator, n: int, sigma_frames: float) -> np.ndarray:
    """Gaussian-smoothed white noise, unit std."""
    from scipy.ndimage import gaussian_filter1d

    x = gaussian_filter1d(rng.standard_normal(n + 200), max(sigma_frames, 0.5))[100:-100]
    return x / (x.std() + 1e-12)


def arm_led_clip(seconds: float, tempo_hz: float, amplitude_deg: float, seed: int = 0) -> Motion:
    """A ZeroEGGS-skeleton clip of the mean pose whose arms swing about three world axes at shoulder, elbow and wrist:
    two sinusoids (tempo and 1.7x tempo, random phases) plus noise smoothed to the tempo, scaled to the amplitude."""
    from gesture_core.skeleton import zeggs, zeggs_mean_pose

    skel, mean = zeggs(), zeggs_mean_pose()
    n = int(round(seconds * FPS))
    wrot = R.forward_kinematics(mean[None], skel.offsets[None], skel.parents)[0][0]
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    aa = np.zeros((n, skel.n_joints, 3))
    amp = np.deg2rad(amplitude_deg)
    for side in ("Right", "Left"):
        for joint, share in ARM_SHARE.items():
            j = skel.index(side + joint)
            for axis in np.eye(3):
                wave = (np.sin(2 * np.pi * tempo_hz * t + rng.uniform(0, 2 * np.pi))
                        + 0.5 * np.sin(2 * np.pi * 1.7 * tempo_hz * t + rng.uniform(0, 2 * np.pi))
                        + 0.5 * _smooth_noise(rng, n, FPS / (4 * tempo_hz)))
                local = R.quat_rotate(R.quat_inv(wrot[j]), axis)  # a world axis in the joint's frame at the mean pose
                aa[:, j] += (amp * share * rng.uniform(0.5, 1.0) * wave / 1.3)[:, None] * local
    rot = R.quat_mul(np.broadcast_to(mean, aa.shape[:2] + (4,)), R.axis_angle_to_quat(aa))
    return Motion.from_root(skel, FPS, np.broadcast_to(skel.offsets[0], (n, 3)), R.quat_normalize(rot))


def unseen_examples(sources: list[Motion], n: int, seconds: float, seed: int = 0) -> list[Example]:
    """n examples of ``seconds``: n - n // 2 stretched and scaled ground-truth clips (cycling over ``sources``, rates
    and scales spread log-evenly over their ranges, paired at random) and n // 2 arm-led clips whose tempo and
    amplitude both rise from the calmest to the liveliest (each jittered). A source too short for its rate gives a
    shorter example (at least one second)."""
    rng = np.random.default_rng(seed)
    frames = int(round(seconds * FPS))
    n_arm = n // 2
    n_gt = n - n_arm
    out = []
    if n_gt and not sources:
        raise ValueError("stretched examples need at least one source clip")
    speeds = np.geomspace(*SPEEDS, n_gt) if n_gt > 1 else np.ones(n_gt)
    amps = rng.permutation(np.geomspace(*AMPLITUDES, n_gt)) if n_gt > 1 else np.ones(n_gt)
    for k, (s, a) in enumerate(zip(speeds, amps)):
        src = sources[k % len(sources)]
        f = min(frames, int((src.n_frames - 1) / s) + 1)
        if f < FPS:
            raise ValueError(f"source clip {k % len(sources)} ({src.n_frames} frames) is too short for {s:.2f}x")
        out.append(Example(f"clip {k % len(sources)} at {s:.2f}x speed, {a:.2f}x amplitude", "stretched",
                           amplitude_scaled(time_stretched(src, float(s), f), float(a))))
    for k, u in enumerate(np.linspace(0.0, 1.0, n_arm) if n_arm > 1 else np.zeros(n_arm)):
        ju = np.clip(u + rng.uniform(-0.12, 0.12, 2) * (0 < k < n_arm - 1), 0.0, 1.0)  # the extremes exact
        tempo = TEMPI_HZ[0] * (TEMPI_HZ[1] / TEMPI_HZ[0]) ** ju[0]
        deg = ARM_DEG[0] * (ARM_DEG[1] / ARM_DEG[0]) ** ju[1]
        out.append(Example(f"arm-led {tempo:.2f} Hz, {deg:.1f} deg", "arm-led",
                           arm_led_clip(seconds, tempo, deg, seed=seed * 1000 + k)))
    return out
