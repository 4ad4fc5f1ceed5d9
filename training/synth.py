"""Synthetic stylised co-speech corpus in the published ZeroEGGS layout (info.csv + clean/NNN_Style_K.{wav,bvh}).

The real dataset cannot be shipped, so the bundled model learns from this: espeak-ng speech of our own
sentences with short breathing pauses (and 2-10 s silences in some takes), and procedural gesture on the ZeroEGGS
skeleton that moves when people do: phrases less than 1.5 s apart form a gesture unit, the hands rise 0.2-0.3 s
before it and drop back to rest after it; strokes on the strongest onsets (apex 50-100 ms before the acoustic
peak) are the biggest motion, and the hands hold through the pauses inside a unit; at rest only sway and
breathing. Head nods on stressed syllables, finger curl, and per-style parameter sets (stroke size, tempo,
height, symmetry). Per-joint motion ranges come from training/data/zeggs_motion_ranges.json (derived once from the
ZeroEGGS stats.npz, see derive_motion_ranges).

    python -m training.synth --out DIR --minutes M --seed S [--styles Neutral,Happy,...]
    python -m training.synth --report DIR   # hand speed in speech / short pauses / long pauses, per style
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from gesture_core import rotations as R
from gesture_core.errors import ConfigError, InputFileError
from gesture_core.skeleton import zeggs, zeggs_mean_pose
from training.metrics import LONG_PAUSE_S  # the evaluation's long pause: where the corpus's hands go back to rest

HERE = Path(__file__).resolve().parent
SENTENCES = HERE / "sentences.txt"
VALIDATION_FRACTION = 0.2  # of each style's takes, held out (plan_corpus)
RANGES = HERE / "data" / "zeggs_motion_ranges.json"
SR = 16000
FPS = 60
ESPEAK_SR = 22050
INFO_COLUMNS = (
    "audio_filename", "audio_start_time", "audio_end_time", "audio_duration", "audio_clap_time", "anim_fbx_file",
    "anim_start_time", "anim_end_time", "anim_duration", "anim_clap_time", "style", "capture_session",
    "acting_start_time", "acting_end_time", "anim_bvh", "validation",
)  # fmt: skip
AUDIO_TC_FPS = 30  # the published info.csv writes audio times at 30 frames/s (FF <= 29), animation times at 60
VOICES = (
    "en-us", "en", "en-gb-x-rp", "en+f3", "en+m3", "en-us+f2", "en-gb-scotland", "en-029",
    "en-us-nyc", "en+f4", "en-gb-x-gbclan", "en+m5", "en-us+f5", "en+m7",
)  # fmt: skip
VALIDATION_EVERY = 7  # every 7th sentence (from the 4th) is held out for validation takes
SILENCE_TAKES = 0.4  # chance that a take (of at least MIN_SILENCE_TAKE_S) holds long silences
SILENCE_S = (2.0, 10.0)  # their length
MIN_SILENCE_TAKE_S = 14.0


@dataclass(frozen=True)
class StyleParams:
    """One style's gesture character; amplitudes are multiples of the real per-joint rotation std."""

    amplitude: float  # beat stroke size
    beat_prob: float  # chance that a speech onset gets a beat
    min_gap: float  # s between beats (tempo ceiling)
    hand_height: float  # how far the hands rise into gesture space while speaking
    two_hands: float  # chance a phrase is gestured with both hands (else the dominant one)
    lean: float  # spine pitch, rad, + forward
    head: float  # nod size and head activity
    head_pitch: float  # head bias, rad, + down
    stroke_s: float  # stroke duration, s (speed of strokes)
    shoulder: float  # shoulder raise, rad (- drops and rounds)
    sway: float  # idle sway / weight shift size
    curl: float  # finger curl, 0 open .. 1 fist


STYLES: dict[str, StyleParams] = {
    "Neutral": StyleParams(1.20, 0.55, 0.40, 0.75, 0.35, 0.03, 1.0, 0.00, 0.24, 0.00, 1.0, 0.35),
    "Happy": StyleParams(1.60, 0.85, 0.28, 1.10, 0.55, -0.03, 1.3, -0.06, 0.20, 0.03, 1.3, 0.20),
    "Sad": StyleParams(1.05, 0.45, 0.60, 0.50, 0.15, 0.16, 0.5, 0.22, 0.38, -0.06, 0.6, 0.55),
    "Angry": StyleParams(1.50, 0.90, 0.25, 1.10, 0.60, 0.09, 1.6, 0.05, 0.15, 0.09, 0.8, 0.80),
    "Old": StyleParams(1.10, 0.50, 0.55, 0.50, 0.25, 0.20, 0.7, 0.08, 0.36, -0.03, 1.2, 0.50),
    "Tired": StyleParams(1.10, 0.45, 0.70, 0.40, 0.20, 0.11, 0.4, 0.15, 0.42, -0.07, 0.7, 0.45),
    "Speech": StyleParams(1.60, 0.75, 0.30, 1.30, 0.80, 0.06, 1.3, -0.04, 0.20, 0.04, 0.9, 0.25),
    "Still": StyleParams(0.55, 0.30, 1.00, 0.15, 0.10, 0.00, 0.25, 0.02, 0.40, 0.00, 0.25, 0.40),
    "Relaxed": StyleParams(1.15, 0.50, 0.45, 0.70, 0.30, -0.05, 0.8, 0.00, 0.30, -0.02, 1.4, 0.30),
    "Scared": StyleParams(1.10, 0.60, 0.30, 1.05, 0.70, 0.13, 1.2, 0.10, 0.17, 0.12, 0.6, 0.60),
    "Pensive": StyleParams(1.00, 0.45, 0.60, 0.70, 0.20, 0.08, 0.6, 0.12, 0.34, 0.00, 0.8, 0.50),
}
"""ZeroEGGS style names (their "Speech" is the oration style). Each is a stable set; takes jitter it by ~8%."""


# ----------------------------------------------------------------------------------------------------------------
# Motion ranges (derived once from the real statistics)


def derive_motion_ranges(stats_path: str | os.PathLike, out_path: str | os.PathLike = RANGES) -> dict:
    """Write the per-joint rotation / angular-velocity std of the real data as a small JSON (run once, by hand).

    For a small rotation w (joint frame) of a joint with mean rotation M, the 6D x column moves by |w x ex| and
    the y column by |w x ey|, so the larger of the two column std norms estimates the dominant-axis angle std.
    """
    stats = np.load(stats_path)
    names = zeggs().names
    j = len(names)
    std = stats["anim_output_std"]
    rot = std[6 + 3 * j : 6 + 9 * j].reshape(j, 6)
    angvel = std[6 + 12 * j : 6 + 15 * j].reshape(j, 3)
    x_norm = np.linalg.norm(rot[:, :3], axis=1)
    y_norm = np.linalg.norm(rot[:, 3:], axis=1)
    joints = {}
    for i, name in enumerate(names):
        joints[name] = {
            "rot_std_rad": round(float(max(x_norm[i], y_norm[i])), 4),
            "xaxis_std": round(float(x_norm[i]), 4),
            "yaxis_std": round(float(y_norm[i]), 4),
            "angvel_std_rad_s": [round(float(v), 4) for v in angvel[i]],
        }
    data = {
        "source": "Derived from stats.npz (anim_output_std slices 231:681 and 906:1131) of the public ZeroEGGS release "
        "(Ghorbani et al., CGF 42(1) 2023, doi:10.1111/cgf.14734, CC BY-NC-ND 4.0); only these summary numbers are kept.",
        "method": "rot_std_rad = max(|std of 6D x column|, |std of 6D y column|) per joint (small-angle estimate of the "
        "dominant-axis rotation std around the mean pose); angvel_std_rad_s = std of local angular velocity.",
        "joints": joints,
    }
    body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in joints.items())
    head = {k: v for k, v in data.items() if k != "joints"}
    text = json.dumps(head, indent=1)[:-2] + ',\n "joints": {\n' + body + "\n }\n}\n"
    Path(out_path).write_text(text)
    return data


def load_motion_ranges(path: str | os.PathLike = RANGES) -> dict[str, float]:
    """Per-joint rotation std (rad) of real co-speech gesture, by joint name."""
    try:
        data = json.loads(Path(path).read_text())
        return {k: float(v["rot_std_rad"]) for k, v in data["joints"].items()}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputFileError(path, f"cannot read motion ranges: {exc}") from None


# ----------------------------------------------------------------------------------------------------------------
# Text and speech


def load_sentences(path: str | os.PathLike = SENTENCES) -> tuple[list[str], list[str]]:
    """(training sentences, held-out validation sentences); the split is fixed, independent of the seed."""
    try:
        lines = [s.strip() for s in Path(path).read_text(encoding="utf-8").splitlines()]
    except OSError as exc:
        raise InputFileError(path, f"cannot read sentences: {exc}") from None
    lines = [s for s in lines if s and not s.startswith("#")]
    if len(lines) < 2 * VALIDATION_EVERY:
        raise InputFileError(path, f"needs at least {2 * VALIDATION_EVERY} sentences, found {len(lines)}")
    val = [s for i, s in enumerate(lines) if i % VALIDATION_EVERY == 3]
    train = [s for i, s in enumerate(lines) if i % VALIDATION_EVERY != 3]
    return train, val


def espeak(text: str, voice: str, rate: int, pitch: int, workdir: str) -> np.ndarray:
    """espeak-ng speech of one sentence, float32 at ESPEAK_SR (deterministic for the same arguments)."""
    import soundfile as sf

    out = os.path.join(workdir, "s.wav")
    cmd = ["espeak-ng", "-v", voice, "-s", str(rate), "-p", str(pitch), "-w", out, "--", text]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=60)
    except FileNotFoundError:
        raise ConfigError("espeak-ng is not installed (apt-get install espeak-ng)") from None
    except subprocess.CalledProcessError as exc:
        raise ConfigError(
            f"espeak-ng failed for voice {voice!r}: {exc.stderr.decode(errors='replace').strip()}"
        ) from None
    wave, sr = sf.read(out, dtype="float32")
    if sr != ESPEAK_SR:
        raise ConfigError(f"espeak-ng wrote {sr} Hz audio, expected {ESPEAK_SR}")
    return wave if wave.ndim == 1 else wave.mean(axis=1)


def _breath(rng: np.random.Generator, seconds: float, level: float) -> np.ndarray:
    """A soft inhale: band-limited noise under a smooth swell (heard at phrase boundaries, like real takes)."""
    from scipy.signal import lfilter

    n = int(seconds * ESPEAK_SR)
    noise = rng.standard_normal(n)
    noise = lfilter([1.0, -0.6], [1.0], lfilter([0.15], [1.0, -0.85], noise))  # low-passed then tilted: breathy
    env = np.sin(np.linspace(0.0, np.pi, n)) ** 2
    return (level * env * noise / (np.std(noise) + 1e-9)).astype(np.float32)


def _pause_audio(rng: np.random.Generator, seconds: float) -> np.ndarray:
    """A pause: an inhale ending just before the next phrase; long silences also breathe slowly and quietly."""
    n = int(seconds * ESPEAK_SR)
    gap = np.zeros(n, np.float32)
    end = n - int(0.05 * ESPEAK_SR)
    b = _breath(rng, min(0.45, seconds * 0.7), rng.uniform(0.003, 0.008))
    gap[end - len(b) : end] += b
    at = rng.uniform(0.8, 1.5)
    while at + 2.5 < seconds:
        b = _breath(rng, rng.uniform(0.8, 1.2), rng.uniform(0.001, 0.0025))
        i = int(at * ESPEAK_SR)
        gap[i : i + len(b)] += b
        at += rng.uniform(2.5, 4.0)
    return gap


def _draw_silences(rng: np.random.Generator, target: float) -> list[float]:
    """Long silences (2-10 s) of one take: none in most takes, at most half of the take's length."""
    if target < MIN_SILENCE_TAKE_S or rng.random() >= SILENCE_TAKES:
        return []
    n = 2 if target > 28 and rng.random() < 0.4 else 1
    top = min(SILENCE_S[1], 0.5 * target / n)
    return [float(SILENCE_S[0] + (top - SILENCE_S[0]) * rng.random() ** 0.6) for _ in range(n)]  # more long than short


def synth_speech(rng: np.random.Generator, sentences: list[str], lo: float, hi: float, workdir: str):
    """Concatenate sentences with short breathing pauses (and, in some takes, 2-10 s silences) into one take
    of lo..hi seconds at 16 kHz.

    The voice, rate and pitch are drawn here from the take's own speech stream, never from its style.
    Returns (wave (n,), info dict).
    """
    from scipy.signal import resample_poly

    voice = VOICES[rng.integers(len(VOICES))]
    rate = int(rng.integers(125, 191))
    pitch = int(rng.integers(25, 76))
    target = rng.uniform(lo, hi)
    silences = _draw_silences(rng, target)
    quiet = sum(silences)
    order = rng.permutation(len(sentences))
    lead = rng.uniform(0.4, 1.0)
    total, waves, pauses, used = lead, [], [], []
    for k in order:
        s_rate = int(np.clip(rate * rng.uniform(0.92, 1.08), 80, 260))
        s_pitch = int(np.clip(pitch + rng.integers(-6, 7), 0, 99))
        w = espeak(sentences[k], voice, s_rate, s_pitch, workdir)
        loud = np.flatnonzero(np.abs(w) > 0.01 * (np.abs(w).max() + 1e-9))
        if len(loud):  # espeak pads ~0.4 s of silence: trim it, so the drawn pause is the pause heard
            w = w[max(0, loud[0] - 220) : loud[-1] + 1100]
        pause = rng.uniform(0.4, 1.3)
        dur = len(w) / ESPEAK_SR
        if used and (total + pause + dur > hi - quiet or total + pause + dur / 2 > target - quiet):
            if total >= lo - quiet:
                break  # stop near the drawn length rather than overshooting it by a sentence
            if total + pause + dur > hi - quiet:
                continue
        if used:
            pauses.append(pause)
            total += pause
        waves.append(w.astype(np.float32))
        total += dur
        used.append(int(k))
        if total >= target - quiet:
            break
    slots = sorted(rng.choice(len(pauses), size=min(len(silences), len(pauses)), replace=False)) if pauses else []
    for i, s in zip(slots, silences):  # the long silences replace some of the short pauses between sentences
        pauses[i] = s
    parts = [np.zeros(int(lead * ESPEAK_SR), np.float32)]
    for i, w in enumerate(waves):
        if i:
            parts.append(_pause_audio(rng, pauses[i - 1]))
        parts.append(w)
    parts.append(np.zeros(int(rng.uniform(0.5, 1.0) * ESPEAK_SR), np.float32))
    wave = np.concatenate(parts)
    wave = resample_poly(wave, 320, 441).astype(np.float64)  # 22050 -> 16000
    wave *= rng.uniform(0.45, 0.85) / (np.max(np.abs(wave)) + 1e-9)
    wave += 10 ** (-62 / 20) * rng.standard_normal(len(wave))  # room tone: no digital silence
    info = {
        "voice": voice, "rate": rate, "pitch": pitch, "sentences": [sentences[k] for k in used],
        "silences": [round(pauses[i], 3) for i in slots],
    }  # fmt: skip
    return np.clip(wave, -1.0, 1.0).astype(np.float32), info


# ----------------------------------------------------------------------------------------------------------------
# Acoustic events (from the WAV, as a listener or the model would get them)


@dataclass
class Acoustics:
    onsets: np.ndarray  # s
    onset_strength: np.ndarray  # normalised 0..~1.5, one per onset
    peaks: np.ndarray  # s, acoustic (energy) peak following each onset
    stress: np.ndarray  # s, energy peaks (stressed syllables)
    stress_strength: np.ndarray
    phrases: list[tuple[float, float]]  # speech runs (s)


def analyse_speech(wave: np.ndarray, sr: int = SR) -> Acoustics:
    """Onsets, energy peaks and phrase runs of a take, from the audio alone (librosa)."""
    import librosa
    from scipy.ndimage import uniform_filter1d
    from scipy.signal import find_peaks

    hop = 200  # 80 Hz analysis
    env = librosa.onset.onset_strength(y=wave, sr=sr, hop_length=hop, n_fft=512, n_mels=40)
    onsets = librosa.onset.onset_detect(onset_envelope=env, sr=sr, hop_length=hop, units="frames", backtrack=False)
    rms = librosa.feature.rms(y=wave, frame_length=512, hop_length=hop)[0]
    db = 20 * np.log10(rms + 1e-6)
    db = uniform_filter1d(db, 3)
    top = np.percentile(db, 99)
    voiced = db > top - 26  # quieter than this is breath or room tone
    # phrases: voiced runs, bridging gaps shorter than 0.3 s (stops, word gaps)
    runs, start = [], None
    for i, v in enumerate(np.append(voiced, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            runs.append([start, i])
            start = None
    merged: list[list[int]] = []
    for a, b in runs:
        if merged and (a - merged[-1][1]) * hop / sr < 0.3:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    phrases = [(a * hop / sr, b * hop / sr) for a, b in merged if (b - a) * hop / sr > 0.15]
    scale = np.percentile(env[onsets], 90) if len(onsets) else 1.0
    keep = [i for i in onsets if voiced[min(i + 2, len(voiced) - 1)]]
    onsets = np.array(keep, dtype=np.int64)
    nxt = np.append(onsets[1:], len(db))
    # acoustic peak: loudest frame before the next onset, within 150 ms
    peaks = np.array([o + np.argmax(db[o : max(o + 1, min(o + 12, n))]) for o, n in zip(onsets, nxt)], dtype=np.int64)
    pk, _ = find_peaks(db, prominence=5.0, distance=int(0.18 * sr / hop))
    pk = pk[db[pk] > top - 18]
    return Acoustics(
        onsets=onsets * hop / sr,
        onset_strength=np.clip(env[onsets] / (scale + 1e-9), 0.0, 1.5),
        peaks=peaks * hop / sr,
        stress=pk * hop / sr,
        stress_strength=np.clip((db[pk] - (top - 18)) / 18, 0.0, 1.0),
        phrases=phrases,
    )


# ----------------------------------------------------------------------------------------------------------------
# Gesture synthesis


def _mj(x: np.ndarray) -> np.ndarray:
    """Minimum-jerk 0 -> 1 profile (zero velocity and acceleration at both ends)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def _pulse(t: np.ndarray, start: float, rise: float, hold: float, fall: float) -> np.ndarray:
    """0 -> 1 in `rise` s, hold, back to 0 in `fall` s; C2-smooth."""
    return _mj((t - start) / rise) - _mj((t - start - rise - hold) / fall)


def _stroke(t: np.ndarray, apex: float, rise: float, hold: float, fall: float) -> np.ndarray:
    """A beat, 0 -> 1 in `rise` s ending at `apex`, hold, back to 0 in `fall` s; C2-smooth.

    The stroke is warped (x -> x**2) so it accelerates into a firm stop, as beat strokes do: the speed peak moves
    late in the stroke, near the apex, while velocity and acceleration still vanish at both ends.
    """
    x = np.clip((t - apex + rise) / rise, 0.0, 1.0)
    return _mj(x**2) - _mj((t - apex - hold) / fall)


def _steps(t: np.ndarray, times, values, durs) -> np.ndarray:
    """Piecewise-constant targets joined by minimum-jerk transitions (value[k] reached dur[k] after time[k])."""
    out = np.full_like(t, values[0] if len(values) else 0.0)
    for k in range(1, len(values)):
        out += (values[k] - values[k - 1]) * _mj((t - times[k]) / durs[k])
    return out


def _noise(rng: np.random.Generator, n: int, sigma_s: float) -> np.ndarray:
    """Smooth unit-variance noise (Gaussian-filtered white noise), for sway and drift."""
    from scipy.ndimage import gaussian_filter1d

    sig = sigma_s * FPS
    pad = int(4 * sig) + 1
    w = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sig, mode="wrap")[pad : pad + n]
    return w * np.sqrt(2.0 * np.sqrt(np.pi) * sig)


class Rig:
    """Joint indices and anatomical rotation axes (in each joint's local frame) at the mean pose."""

    def __init__(self):
        self.skel = zeggs()
        self.mean = zeggs_mean_pose()
        self.ranges = load_motion_ranges()
        wr, wp = R.forward_kinematics(self.mean[None], self.skel.offsets[None], self.skel.parents)
        self.wrot, self.wpos = wr[0], wp[0]
        self.idx = {n: i for i, n in enumerate(self.skel.names)}

    def j(self, name: str) -> int:
        return self.idx[name]

    def std(self, name: str) -> float:
        return self.ranges[name]

    def local_axis(self, joint: str, world_axis) -> np.ndarray:
        """A world-space axis (at the mean pose) in the joint's local frame, so q = mean * aa(axis * angle)."""
        a = np.asarray(world_axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        return R.quat_rotate(R.quat_inv(self.wrot[self.j(joint)]), a)

    def dir(self, a: str, b: str) -> np.ndarray:
        v = self.wpos[self.j(b)] - self.wpos[self.j(a)]
        return v / np.linalg.norm(v)

    def arm_axes(self, side: str) -> dict[str, tuple[str, np.ndarray]]:
        """Semantic axes of one arm; positive angles mean the same movement on either side (mirrored)."""
        s = -1.0 if side == "Right" else 1.0  # character's right is -X (faces +Z, Y up)
        upper = self.dir(f"{side}Arm", f"{side}ForeArm")
        fore = self.dir(f"{side}ForeArm", f"{side}Hand")
        hand = self.dir(f"{side}Hand", f"{side}HandMiddle1")
        elbow = np.cross(upper, fore)
        elbow /= np.linalg.norm(elbow)
        # positive elbow rotation must bring the hand closer to the shoulder
        test = R.quat_rotate(R.axis_angle_to_quat(elbow * 0.3), fore)
        if np.dot(test, upper) > np.dot(fore, upper):
            elbow = -elbow
        knuckles = self.wpos[self.j(f"{side}HandIndex1")] - self.wpos[self.j(f"{side}HandPinky1")]
        palm = np.cross(knuckles, hand) * (1.0 if side == "Right" else -1.0)
        palm /= np.linalg.norm(palm)
        wrist = np.cross(hand, palm)  # + flexes the palm-ward side
        return {
            "clav_raise": (f"{side}Shoulder", self.local_axis(f"{side}Shoulder", [0, 0, s])),
            "arm_flex": (f"{side}Arm", self.local_axis(f"{side}Arm", [-1, 0, 0])),
            "arm_abduct": (f"{side}Arm", self.local_axis(f"{side}Arm", [0, 0, s])),
            "arm_twist": (f"{side}Arm", self.local_axis(f"{side}Arm", upper * s)),
            "elbow": (f"{side}ForeArm", self.local_axis(f"{side}ForeArm", elbow)),
            "supinate": (f"{side}ForeArm", self.local_axis(f"{side}ForeArm", fore * s)),
            "wrist_flex": (f"{side}Hand", self.local_axis(f"{side}Hand", wrist)),
            "wrist_dev": (f"{side}Hand", self.local_axis(f"{side}Hand", palm)),
            "palm": (f"{side}Hand", palm),
        }

    def finger_axes(self, side: str) -> list[tuple[str, np.ndarray, float]]:
        """(joint, local curl axis, weight) for every finger segment; + curls toward the palm."""
        palm = self.arm_axes(side)["palm"][1]
        out = []
        for finger, w_f in (("Thumb", 0.45), ("Index", 0.85), ("Middle", 1.0), ("Ring", 1.05), ("Pinky", 1.15)):
            f_dir = self.dir(f"{side}Hand{finger}1", f"{side}Hand{finger}4")
            axis = np.cross(f_dir, palm)
            for seg, w_s in ((1, 0.9), (2, 1.1), (3, 0.8)):
                joint = f"{side}Hand{finger}{seg}"
                out.append((joint, self.local_axis(joint, axis), w_f * w_s))
        return out


def jitter_style(p: StyleParams, rng: np.random.Generator, amount: float = 0.08) -> StyleParams:
    """Per-take variation: multiplicative jitter on sizes/rates, additive on angles."""
    vals = {}
    for f in fields(p):
        v = getattr(p, f.name)
        if f.name in ("lean", "head_pitch", "shoulder"):
            vals[f.name] = v + rng.normal(0.0, 0.015)
        else:
            vals[f.name] = v * float(np.exp(rng.normal(0.0, amount)))
    vals["beat_prob"] = min(vals["beat_prob"], 0.95)
    vals["two_hands"] = min(vals["two_hands"], 0.95)
    vals["curl"] = min(vals["curl"], 1.0)
    return replace(p, **vals)


def gesture_units(phrases, max_gap: float = LONG_PAUSE_S) -> list[list[int]]:
    """Phrase indices grouped into gesture units: phrases less than max_gap apart share one preparation and
    retraction, and the hands hold in the pauses between them."""
    units: list[list[int]] = []
    for i, (a, _) in enumerate(phrases):
        if units and a - phrases[units[-1][-1]][1] < max_gap:
            units[-1].append(i)
        else:
            units.append([i])
    return units


def synth_gesture(rig: Rig, style: StyleParams, ac: Acoustics, n_frames: int, rng: np.random.Generator):
    """Local rotations (F, 75, 4) and root positions (F, 3): mean pose * per-joint deltas driven by the speech."""
    t = np.arange(n_frames) / FPS
    aa = np.zeros((n_frames, rig.skel.n_joints, 3))

    def add(joint: str, axis: np.ndarray, angle: np.ndarray):
        aa[:, rig.j(joint)] += angle[:, None] * axis[None]

    sides = ("Right", "Left")
    axes = {s: rig.arm_axes(s) for s in sides}
    dominant = "Right" if rng.random() < 0.7 else "Left"
    std_arm, std_fore, std_hand = rig.std("RightArm"), rig.std("RightForeArm"), rig.std("RightHand")
    tempo = (style.stroke_s / 0.24) ** 0.5  # slow styles prepare and retract slowly too

    # -- gesture units: preparation from rest 0.2-0.3 s before the first phrase, a stance per phrase (changed as
    # the phrase starts, held through the short pauses), retraction to rest once the unit's last phrase ends
    phrases = ac.phrases
    units = gesture_units(phrases)
    unit_of = {i: u for u, members in enumerate(units) for i in members}
    engage = np.zeros(n_frames)
    pose = {
        s: {k: [0.0] for k in ("arm_flex", "arm_abduct", "elbow", "supinate", "wrist_flex", "wrist_dev", "arm_twist")}
        for s in sides
    }
    key_t, key_d, two_handed, active, retract = [0.0], [1.0], [], [], []
    for members in units:
        a0, b1 = phrases[members[0]][0], phrases[members[-1]][1]
        start = a0 - rng.uniform(0.2, 0.32)
        prep = rng.uniform(0.5, 0.75) * tempo
        ret_t = max(b1 + rng.uniform(0.0, 0.12), start + prep)
        ret_d = rng.uniform(0.8, 1.15) * tempo**0.5  # the hands drop back, unhurried
        retract.append((ret_t, ret_d))
        engage = np.maximum(engage, _pulse(t, start, prep, ret_t - start - prep, ret_d))
        lead = dominant if rng.random() < 0.8 else ("Left" if dominant == "Right" else "Right")
        active.append(lead)
        hh = style.hand_height * rng.uniform(0.85, 1.15)
        base = {  # a gesture-space stance: upper arm forward and in, forearm raised, palms opening
            "arm_flex": hh * rng.uniform(0.55, 1.1) * std_arm,
            "arm_abduct": -rng.uniform(0.0, 0.5) * std_arm * (0.5 + 0.5 * min(hh, 1.2)),
            "elbow": (0.1 + 1.25 * hh) * rng.uniform(0.95, 1.5) * std_fore,
            "supinate": rng.uniform(-0.4, 1.0) * std_fore,
            "wrist_flex": rng.uniform(-0.6, 0.4) * std_hand,
            "wrist_dev": rng.uniform(-0.4, 0.4) * std_hand,
            "arm_twist": rng.uniform(-0.6, 0.0) * std_arm,
        }
        for n, i in enumerate(members):  # the lead hand gestures every phrase; the other joins in some
            both = rng.random() < style.two_hands
            two_handed.append(both)
            shift = {k: v * rng.uniform(0.8, 1.2) for k, v in base.items()} if n else base
            for s in sides:
                gain = 1.0 if (both or s == lead) else rng.uniform(0.1, 0.3)
                for k, v in shift.items():
                    pose[s][k].append(gain * v * (rng.uniform(0.9, 1.1) if both else 1.0))
            key_t.append(start if n == 0 else phrases[i][0] - 0.1)
            key_d.append(prep if n == 0 else 0.45 * tempo)
        for s in sides:
            for k in pose[s]:
                pose[s][k].append(0.0)
        key_t.append(ret_t)
        key_d.append(ret_d)
    for s in sides:
        for k, vals in pose[s].items():
            add(*axes[s][k], _steps(t, key_t, vals, key_d))

    # -- beats: strokes on onsets; apex leads the acoustic peak by 50-100 ms
    def phrase_of(time: float) -> int:
        for i, (a, b) in enumerate(phrases):
            if a - 0.2 <= time <= b + 0.2:
                return i
        return -1

    beat = {
        s: {k: np.zeros(n_frames) for k in ("elbow", "arm_flex", "arm_abduct", "wrist_flex", "open")} for s in sides
    }
    # Accented syllables first: onsets are visited strongest first, each taken with the style's beat probability
    # unless a beat already lies within the style's minimum gap, so strokes land on the locally strongest onsets
    # (gesture apexes align with stressed syllables, not with every syllable onset). Visiting them in time order
    # put as many strokes on weak onsets as on strong ones, and ground truth's kinematic beats were then hardly
    # closer to the (strong) onsets an evaluation detects than to another take's.
    chosen: list[int] = []
    for k in np.argsort(-ac.onset_strength, kind="stable"):
        if phrase_of(ac.onsets[k]) < 0 or rng.random() > style.beat_prob:
            continue
        gap = style.min_gap * rng.uniform(0.85, 1.2)
        if all(abs(ac.onsets[k] - ac.onsets[c]) >= gap for c in chosen):
            chosen.append(int(k))
    n_beats = 0
    for k in sorted(chosen):
        pk, st = ac.peaks[k], ac.onset_strength[k]
        p = phrase_of(ac.onsets[k])
        u = unit_of[p]
        n_beats += 1
        amp = style.amplitude * (0.6 + 0.4 * min(st, 1.3)) * rng.uniform(0.85, 1.15)
        rise = max(style.stroke_s * rng.uniform(0.85, 1.15), 0.16 * amp)  # big strokes take longer: peaks < 3 m/s
        apex = pk - rng.uniform(0.05, 0.10)
        hold = rng.uniform(0.03, 0.1)
        fall = max(1.5 * rise, style.stroke_s * rng.uniform(2.5, 3.5))  # the recovery keeps the style's tempo
        if apex + hold + fall > phrases[p][1] + 0.15:  # the recovery would fill the pause: hold the stroke instead
            if p + 1 < len(phrases) and unit_of[p + 1] == u:  # ...and recover as the next phrase starts
                hold = max(hold, phrases[p + 1][0] - 0.15 - apex)
            else:  # ...or with the retraction
                hold = max(hold, retract[u][0] - apex)
                fall = max(fall, retract[u][1])
        shape = _stroke(t, apex, rise, hold, fall)
        lateral = rng.uniform(-0.25, 0.25)
        who = sides if two_handed[p] else (active[u],)
        for s in who:
            g = amp * (rng.uniform(0.85, 1.0) if two_handed[p] else 1.0)
            beat[s]["elbow"] -= g * rng.uniform(0.65, 0.9) * std_fore * shape
            beat[s]["arm_flex"] -= g * rng.uniform(0.15, 0.35) * std_arm * shape
            beat[s]["arm_abduct"] += g * lateral * std_arm * shape
            beat[s]["wrist_flex"] += g * rng.uniform(0.15, 0.45) * std_hand * shape
            beat[s]["open"] += min(g, 1.5) * 0.35 * shape
        if style.shoulder > 0.05:  # tense styles lift the shoulders on strong strokes
            for s in who:
                add(*axes[s]["clav_raise"], 0.4 * style.shoulder * amp * shape)
    for s in sides:
        for k in ("elbow", "arm_flex", "arm_abduct", "wrist_flex"):
            add(*axes[s][k], beat[s][k])

    # -- breathing: an inhale at every pause (and slow quiet breaths in long ones)
    breath = np.zeros(n_frames)
    starts = [0.4] + [a for a, _ in phrases]
    for a in starts:
        breath += _pulse(t, a - 0.6, 0.45, 0.05, rng.uniform(1.5, 3.0))
    quiet = 0.5 + 0.5 * np.sin(2 * np.pi * rng.uniform(0.2, 0.3) * t + rng.uniform(0, 2 * np.pi))
    breath = np.clip(breath, 0, 1.2) * 0.7 + 0.3 * quiet * (1.0 - engage)
    for sp, w in (("Spine2", 0.010), ("Spine3", 0.014)):
        add(sp, rig.local_axis(sp, [-1, 0, 0]), -w * breath)  # chest lifts back on inhale
    for s in sides:
        add(*axes[s]["clav_raise"], (0.012 * breath + style.shoulder) * np.ones(n_frames))

    # -- posture and idle sway
    for sp, w in (("Spine1", 0.3), ("Spine2", 0.35), ("Spine3", 0.35)):
        add(sp, rig.local_axis(sp, [1, 0, 0]), np.full(n_frames, w * style.lean))
        add(sp, rig.local_axis(sp, [0, 1, 0]), 0.025 * style.sway * _noise(rng, n_frames, 1.2))
        add(sp, rig.local_axis(sp, [0, 0, 1]), 0.015 * style.sway * _noise(rng, n_frames, 1.5))
        add(sp, rig.local_axis(sp, [1, 0, 0]), 0.015 * style.sway * _noise(rng, n_frames, 1.8))
    emphasis = sum((beat[s]["open"] for s in sides), np.zeros(n_frames))
    add("Spine3", rig.local_axis("Spine3", [1, 0, 0]), 0.02 * style.amplitude * np.tanh(emphasis))
    hips_roll = 0.025 * style.sway * _noise(rng, n_frames, 2.0)
    hips_yaw = 0.035 * style.sway * _noise(rng, n_frames, 2.5)
    add("Hips", rig.local_axis("Hips", [0, 0, 1]), hips_roll)
    add("Hips", rig.local_axis("Hips", [0, 1, 0]), hips_yaw)
    for s in sides:  # arms drift a little even at rest
        add(*axes[s]["arm_flex"], 0.03 * style.sway * std_arm * _noise(rng, n_frames, 1.0))
        add(*axes[s]["elbow"], 0.05 * style.sway * std_fore * _noise(rng, n_frames, 1.0))
        add(*axes[s]["wrist_flex"], 0.15 * std_hand * _noise(rng, n_frames, 0.8))
        add(*axes[s]["wrist_dev"], 0.1 * std_hand * _noise(rng, n_frames, 0.9))
        add(*axes[s]["clav_raise"], 0.15 * style.sway * rig.std(f"{s}Shoulder") * _noise(rng, n_frames, 1.5))

    # -- head: nods on stressed syllables, slow looking around, posture bias
    nod = np.zeros(n_frames)
    for tm, st in zip(ac.stress, ac.stress_strength):
        if phrase_of(tm) < 0 or rng.random() > min(0.85, 0.35 + 0.4 * style.head):
            continue
        rise = rng.uniform(0.12, 0.2) * (1.15 if style.head < 0.6 else 1.0)
        nod += (0.3 + 0.7 * st) * _pulse(t, tm - rng.uniform(0.03, 0.1) - rise, rise, 0.02, rng.uniform(0.25, 0.4))
    nod = 0.07 * style.head * np.tanh(nod)
    look_yaw = 0.16 * style.head * _noise(rng, n_frames, 0.9) * (0.4 + 0.6 * engage)
    look_pitch = 0.06 * style.head * _noise(rng, n_frames, 1.1)
    tilt = 0.07 * style.head * _noise(rng, n_frames, 1.6)
    for nk, w in (("Neck", 0.45), ("Neck1", 0.2), ("Head", 0.35)):
        add(nk, rig.local_axis(nk, [1, 0, 0]), w * (nod + look_pitch + style.head_pitch - 0.6 * style.lean))
        add(nk, rig.local_axis(nk, [0, 1, 0]), w * look_yaw)
        add(nk, rig.local_axis(nk, [0, 0, 1]), w * tilt)

    # -- fingers: style curl, opening on strokes, slow variation
    for s in sides:
        level = (
            style.curl
            + 0.2 * _noise(rng, n_frames, 0.8)
            - 0.25 * engage * (1 - style.curl)
            - np.tanh(beat[s]["open"]) * 0.4
        )
        curl = 0.9 * np.clip(level, -0.15, 1.1)
        for joint, axis, w in rig.finger_axes(s):
            add(joint, axis, w * (curl + 0.08 * _noise(rng, n_frames, 0.7)))

    # -- assemble: q = mean * exp(delta); legs counter-rotate the hips so the feet stay planted
    delta = R.axis_angle_to_quat(aa)
    rot = R.quat_mul(np.broadcast_to(rig.mean, delta.shape), delta)
    hips_delta = delta[:, rig.j("Hips")]
    for leg in ("RightUpLeg", "LeftUpLeg"):
        rot[:, rig.j(leg)] = R.quat_mul(R.quat_inv(hips_delta), np.broadcast_to(rig.mean[rig.j(leg)], hips_delta.shape))
    rot = R.quat_unroll(R.quat_normalize(rot), axis=0)
    root = np.broadcast_to(rig.skel.offsets[0], (n_frames, 3)).copy()
    return rot, root, {"beats": n_beats, "phrases": len(phrases)}


# ----------------------------------------------------------------------------------------------------------------
# Measurement

PROFILE_KEYS = ("speech", "short", "long")


def speech_mask(wave: np.ndarray, n_frames: int, sr: int = SR, fps: float = FPS) -> np.ndarray:
    """(n_frames,) bool: the evaluation's speech (training.metrics.speech_mask) of the wave's per-frame RMS."""
    from gesture_core.audio import compute_features
    from training.metrics import speech_mask as speech_of

    return speech_of(compute_features(wave, sr, fps, n_frames).energy, fps)


def hand_speed(motion) -> np.ndarray:
    """(F,) mean hand and forearm speed, cm/s, as the evaluation measures it (training.metrics.hand_speed)."""
    from gesture_core.rhythm import HAND_JOINTS
    from training.metrics import hand_speed as speed_of

    ids = [motion.skeleton.names.index(j) for j in HAND_JOINTS]
    return speed_of(motion.world()[1], ids, motion.fps)


def pause_profile(speed: np.ndarray, wave: np.ndarray, sr: int = SR, fps: float = FPS) -> dict:
    """Mean of a per-frame `speed` in speech, short pauses (< LONG_PAUSE_S) and long pauses, and their seconds.

    Pauses are the non-speech runs between two stretches of speech (a take's lead-in and tail are not pauses).
    Also returns the per-frame `mask` (0 speech, 1 short, 2 long pause, -1 lead-in or tail); an empty class is NaN.
    """
    speech = speech_mask(wave, len(speed), sr, fps)
    label = np.where(speech, 0, -1)
    edges = np.flatnonzero(np.diff(np.concatenate([[1], speech.astype(np.int8), [1]])))
    for a, b in zip(edges[::2], edges[1::2]):  # non-speech runs [a, b)
        if a > 0 and b < len(speed):
            label[a:b] = 1 if (b - a) / fps < LONG_PAUSE_S else 2
    out = {"mask": label}
    for k, name in enumerate(PROFILE_KEYS):
        sel = label == k
        out[name] = float(speed[sel].mean()) if sel.any() else float("nan")
        out[f"{name}_s"] = float(sel.sum() / fps)
    return out


def hand_speed_profile(bvh_path: str | os.PathLike, wav_path: str | os.PathLike) -> dict:
    """Mean hand speed (cm/s) of one take in speech, short pauses and long pauses (pause_profile), plus `speed`."""
    import soundfile as sf

    from gesture_core.bvh import read_bvh

    m = read_bvh(bvh_path)
    wave, sr = sf.read(str(wav_path), dtype="float32")
    speed = hand_speed(m)
    return {"speed": speed, **pause_profile(speed, wave if wave.ndim == 1 else wave.mean(axis=1), sr, m.fps)}


def style_table(profiles) -> dict[str, dict[str, float]]:
    """Per style, frame-weighted means over (style, pause_profile) pairs, with take counts."""
    acc: dict[str, dict[str, float]] = {}
    for style, p in profiles:
        a = acc.setdefault(style, {"takes": 0, "long_takes": 0, **{f"{k}_sum": 0.0 for k in PROFILE_KEYS}})
        a["takes"] += 1
        a["long_takes"] += p["long_s"] > 0
        for k in PROFILE_KEYS:
            if p[f"{k}_s"] > 0:
                a[f"{k}_sum"] += p[k] * p[f"{k}_s"]
                a[f"{k}_s"] = a.get(f"{k}_s", 0.0) + p[f"{k}_s"]
    for a in acc.values():
        for k in PROFILE_KEYS:
            a[k] = a.pop(f"{k}_sum") / a[f"{k}_s"] if f"{k}_s" in a else float("nan")
    return acc


def corpus_report(folder: str | os.PathLike) -> dict[str, dict[str, float]]:
    """style_table of every take in a corpus folder (info.csv + clean/)."""
    folder = Path(folder)
    try:
        with open(folder / "info.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InputFileError(folder / "info.csv", f"not a corpus folder: {exc.strerror or exc}") from None
    clean = folder / "clean"
    return style_table(
        (r["style"], hand_speed_profile(clean / r["anim_bvh"], clean / r["audio_filename"])) for r in rows
    )


def format_report(table: dict[str, dict[str, float]]) -> str:
    """style_table as a markdown table."""
    lines = [
        "| style | takes (with long pause) | speech cm/s | short pause cm/s | long pause cm/s | short/speech | long/speech |",
        "|---|---|---|---|---|---|---|",
    ]

    def num(x: float, f: str) -> str:
        return "-" if np.isnan(x) else f"{x:{f}}"  # "-": a style without long pauses

    for s, a in table.items():
        lines.append(
            f"| {s} | {a['takes']} ({a['long_takes']}) | {num(a['speech'], '.1f')} | {num(a['short'], '.1f')} | "
            f"{num(a['long'], '.1f')} | {num(a['short'] / a['speech'], '.2f')} | {num(a['long'] / a['speech'], '.2f')} |"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------
# Corpus


@dataclass(frozen=True)
class TakeJob:
    out_dir: str
    stem: str
    style: str
    validation: bool
    seed: int
    take_id: int
    lo: float
    hi: float


def timecode(seconds: float, fps: int) -> str:
    """HH:MM:SS:FF as in the published info.csv."""
    f = int(round(seconds * fps))
    ss, ff = divmod(f, fps)
    mm, ss = divmod(ss, 60)
    hh, mm = divmod(mm, 60)
    return f"{hh:02d}:{mm:02d}:{ss:02d}:{ff:02d}"


def make_take(job: TakeJob) -> dict:
    """Synthesise and write one take (WAV + BVH); returns its info.csv row plus a few facts for the README."""
    import soundfile as sf

    from gesture_core.bvh import write_bvh
    from gesture_core.motion import Motion

    split = 1 if job.validation else 0
    ss = np.random.SeedSequence([job.seed, split, job.take_id])
    speech_ss, style_ss, motion_ss = ss.spawn(3)
    train_s, val_s = load_sentences()
    with tempfile.TemporaryDirectory(prefix="synth_") as tmp:
        wave, speech = synth_speech(
            np.random.default_rng(speech_ss), val_s if job.validation else train_s, job.lo, job.hi, tmp
        )
    n_frames = int(round(len(wave) / SR * FPS))
    ac = analyse_speech(wave)
    style = jitter_style(STYLES[job.style], np.random.default_rng(style_ss))
    rig = Rig()
    rot, root, facts = synth_gesture(rig, style, ac, n_frames, np.random.default_rng(motion_ss))
    clean = Path(job.out_dir) / "clean"
    sf.write(clean / f"{job.stem}.wav", wave, SR, subtype="PCM_16")
    motion = Motion.from_root(rig.skel, FPS, root, rot)
    write_bvh(motion, clean / f"{job.stem}.bvh")
    profile = pause_profile(hand_speed(motion), wave)
    facts["hand_speed"] = {k: v for k, v in profile.items() if k != "mask"}
    secs = len(wave) / SR
    row = {c: "" for c in INFO_COLUMNS}
    row.update(
        audio_filename=f"{job.stem}.wav", audio_start_time=timecode(0, AUDIO_TC_FPS),
        audio_end_time=timecode(secs, AUDIO_TC_FPS), audio_duration=timecode(secs, AUDIO_TC_FPS),
        anim_start_time=timecode(0, FPS), anim_end_time=timecode(n_frames / FPS, FPS),
        anim_duration=timecode(n_frames / FPS, FPS), style=job.style, capture_session="1",
        acting_start_time=timecode(0, FPS), acting_end_time=timecode(n_frames / FPS, FPS),
        anim_bvh=f"{job.stem}.bvh", validation="TRUE" if job.validation else "FALSE",
    )  # fmt: skip
    return {"row": row, "seconds": secs, "frames": n_frames, "speech": speech, "style": asdict(style), **facts}


def plan_corpus(out_dir: str, minutes: float, seed: int, styles: list[str], lo: float, hi: float) -> list[TakeJob]:
    """Take lengths and styles (round robin), numbered NNN_Style_K by style like the real data; the last fifth
    of every style's takes (at least one, when it has two or more) is held out for validation (at least one take
    overall when possible). One validation take per style gave an evaluation only 11 takes: too few to tell a
    beat-alignment gain of 0.05 from noise."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
    budget = minutes * 60.0
    counts = dict.fromkeys(styles, 0)
    total, i = 0.0, 0
    while total < budget or i == 0:
        counts[styles[i % len(styles)]] += 1
        total += rng.uniform(lo, hi)
        i += 1
    jobs, n = [], 1
    any_val = any(c >= 2 for c in counts.values())
    used = [s for s in styles if counts[s]]
    for s in used:
        n_val = min(counts[s] - 1, max(1, round(VALIDATION_FRACTION * counts[s])))
        for k in range(counts[s]):
            val = (counts[s] >= 2 and k >= counts[s] - n_val) or (not any_val and i >= 2 and s == used[-1])
            jobs.append(TakeJob(out_dir, f"{n:03d}_{s}_{k}", s, val, seed, n, lo, hi))
            n += 1
    return jobs


README = """SYNTHETIC DATA - not motion capture, not recorded speech.

This folder imitates the published ZeroEGGS layout (info.csv + clean/NNN_Style_K.wav/.bvh) so the
training pipeline can run without the real dataset. Everything in it was generated by
training/synth.py of the Speech Gestures project:

- Speech: espeak-ng (voices {voices}; rates 125-190 wpm, pitch 25-75, drawn per take
  independently of the style) reading sentences written for the project (training/sentences.txt),
  several per take with breathing pauses of 0.4-1.3 s; 40% of the takes of 14 s or more also hold
  silences of 2-10 s (room tone and quiet breaths only). Resampled to 16 kHz mono 16-bit.
- Motion: procedural gesture on the 75-joint ZeroEGGS skeleton at 60 fps, rotations relative to
  the dataset's mean pose. Speech phrases less than {long_pause:g} s apart form a gesture unit: the hands rise
  from rest 0.2-0.3 s before it, take a stance per phrase, hold still through the pauses inside it and drop back
  to rest once it ends. Beat strokes of arms, forearms and hands are timed to the strongest onsets found in
  the audio (stroke apex 50-100 ms before the acoustic peak); head nods on stressed syllables; sway and
  breathing at rest; finger curl; minimum-jerk trajectories. Per-joint ranges are scaled from the ZeroEGGS
  per-joint rotation statistics (training/data/zeggs_motion_ranges.json).
- Styles: {styles}; each a fixed parameter set (stroke size, tempo, hand height, one or both hands, posture)
  with ~8% per-take jitter.
- Validation (validation=TRUE) takes use held-out sentences and their own random streams.
- info.csv: audio times are HH:MM:SS:FF at 30 frames/s, animation times at 60 frames/s (as in the
  published file); every take starts at 00:00:00:00 with audio and motion aligned frame for frame.
  BVH frames = round(audio_seconds * 60).

Command: {command}
Takes: {n_takes} ({n_val} validation), {seconds:.1f} s of speech in total.

Mean hand (wrist) speed per style, cm/s, in speech (frame RMS above 10% of the take's 95th percentile,
widened by 0.15 s), in short pauses (< {long_pause:g} s) and in long pauses; `python -m training.synth --report DIR`
measures any corpus folder the same way:

{table}
"""


def build_corpus(out: str | os.PathLike, minutes: float, seed: int, styles: list[str] | None = None,
                 take_seconds: tuple[float, float] = (10.0, 40.0), workers: int = 2) -> list[dict]:  # fmt: skip
    """Write the whole corpus; deterministic for (minutes, seed, styles, take_seconds)."""
    styles = list(styles or STYLES)
    unknown = [s for s in styles if s not in STYLES]
    if unknown:
        raise ConfigError(f"unknown style(s) {unknown}; known: {', '.join(STYLES)}")
    lo, hi = take_seconds
    if not (1.0 <= lo <= hi):
        raise ConfigError(f"take seconds must satisfy 1 <= min <= max, got {lo}, {hi}")
    if minutes <= 0:
        raise ConfigError(f"--minutes must be positive, got {minutes}")
    out = Path(out)
    (out / "clean").mkdir(parents=True, exist_ok=True)
    jobs = plan_corpus(str(out), minutes, seed, styles, lo, hi)
    workers = max(1, min(2, workers, len(jobs)))
    if workers == 1:
        results = [make_take(j) for j in jobs]
    else:
        # compile librosa's numba functions here first: forked workers that compile them at the same moment write
        # numba's on-disk cache together, and a torn cache entry makes every later load segfault (seen in a new venv)
        analyse_speech(np.random.default_rng(0).normal(0.0, 0.1, SR).astype(np.float32))
        with mp.get_context("fork").Pool(workers) as pool:
            results = pool.map(make_take, jobs, chunksize=1)
    with open(out / "info.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=INFO_COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in results:
            w.writerow(r["row"])
    cmd = f"python -m training.synth --out DIR --minutes {minutes:g} --seed {seed} --styles {','.join(styles)}"
    if (lo, hi) != (10.0, 40.0):
        cmd += f" --take-seconds {lo:g},{hi:g}"
    (out / "README.txt").write_text(
        README.format(
            voices=", ".join(VOICES),
            styles=", ".join(styles),
            command=cmd,
            n_takes=len(results),
            n_val=sum(r["row"]["validation"] == "TRUE" for r in results),
            seconds=sum(r["seconds"] for r in results),
            long_pause=LONG_PAUSE_S,
            table=format_report(style_table((r["row"]["style"], r["hand_speed"]) for r in results)),
        )  # fmt: skip
    )
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.synth", description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="output folder (info.csv, clean/, README.txt)")
    ap.add_argument("--minutes", type=float, default=30.0, help="total speech to generate")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--styles", default=",".join(STYLES), help="comma-separated ZeroEGGS style names")
    ap.add_argument("--take-seconds", default="10,40", help="min,max length of one take in seconds")
    ap.add_argument("--workers", type=int, default=2, help="processes (at most 2)")
    ap.add_argument("--report", metavar="DIR", help="print per-style hand speed in speech / pauses of a corpus")
    ap.add_argument(
        "--derive-ranges",
        metavar="STATS_NPZ",
        help="(maintainers) rewrite the motion-range file from a ZeroEGGS stats.npz",
    )
    a = ap.parse_args(argv)
    try:
        if a.derive_ranges:
            derive_motion_ranges(a.derive_ranges)
            print(f"wrote {RANGES}")
            return 0
        if a.report:
            print(format_report(corpus_report(a.report)))
            return 0
        if not a.out:
            ap.error("--out is required")
        lo, hi = (float(x) for x in a.take_seconds.split(","))
        t0, c0 = time.time(), time.process_time()
        res = build_corpus(
            a.out, a.minutes, a.seed, [s.strip() for s in a.styles.split(",") if s.strip()], (lo, hi), a.workers
        )
        secs = sum(r["seconds"] for r in res)
        print(f"wrote {len(res)} takes, {secs / 60:.2f} min to {a.out} in {time.time() - t0:.1f} s wall "
              f"(parent CPU {time.process_time() - c0:.1f} s)")  # fmt: skip
    except (ConfigError, InputFileError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
