"""Numerical gesture metrics: FGD, beat alignment, diversity, style accuracy, jitter, foot sliding, rest in pauses.

Every metric takes world joint positions (F, J, 3) in cm at 60 fps (from ``Motion.world()``), so
ground truth, generated motion and ablations are measured by exactly the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

# where the beats are is defined once, in gesture_core.rhythm, shared with the generator's retiming
from gesture_core.rhythm import (  # noqa: F401  (re-exported for the evaluation and the datasets)
    FPS,
    HAND_JOINTS,
    ONSET_DELTA,
    joint_speed,
    kinematic_beats,
    onset_times_from_mel,
)

BEAT_SIGMA_S = 0.1  # tolerance of the beat-alignment kernel, seconds (as in AIST++ / BEAT)
FGD_WINDOW = 60  # frames per autoencoder window (GENEA numerical evaluation)
FGD_LATENT = 32
FOOT_JOINTS = ("RightToeBase", "LeftToeBase", "RightFoot", "LeftFoot")
SPEECH_REL = 0.10  # speech: frame RMS above this fraction of the clip's 95th-percentile RMS...
SPEECH_WIDEN_S = 0.15  # ...widened by this much on each side
LONG_PAUSE_S = 1.5  # a pause at least this long is long: the hands should be back at rest


def root_relative(positions: np.ndarray, root_index: int = 0) -> np.ndarray:
    """Positions relative to the root joint's ground projection and its start: (F, J, 3)."""
    ground = positions[:, root_index : root_index + 1].copy()
    ground[..., 1] = 0.0
    return positions - ground


def beat_alignment(audio_onsets: np.ndarray, motion_beats: np.ndarray, sigma: float = BEAT_SIGMA_S) -> float:
    """Mean over kinematic beats of exp(-d^2 / 2 sigma^2), d = distance to the nearest audio onset.

    The outer loop is over motion beats (as AIST++'s beat-align score): speech has onsets on most
    syllables, and a gesture is not expected to mark every one, but each beat it makes should land on one.
    """
    if len(audio_onsets) == 0 or len(motion_beats) == 0:
        return 0.0
    d = np.abs(np.asarray(motion_beats)[:, None] - np.asarray(audio_onsets)[None, :]).min(axis=1)
    return float(np.mean(np.exp(-(d**2) / (2 * sigma**2))))


# ---------------------------------------------------------------- speech, pauses and rest


def speech_mask(energy: np.ndarray, fps: float = FPS, rel: float = SPEECH_REL, widen_s: float = SPEECH_WIDEN_S) -> np.ndarray:
    """(F,) bool from per-frame log RMS (AudioFeatures.energy): RMS above ``rel`` of the clip's 95th percentile,
    widened by ``widen_s`` each side. The one definition of speech every pause and silence metric uses."""
    from gesture_core.audio import ENERGY_FLOOR

    rms = np.exp(np.asarray(energy, dtype=np.float64).reshape(len(energy), -1)[:, 0])
    if len(rms) == 0:
        return np.zeros(0, bool)
    mask = rms > max(rel * np.percentile(rms, 95), 2 * ENERGY_FLOOR)  # digital silence is never speech
    w = int(round(widen_s * fps))
    if w and mask.any():
        mask = np.convolve(mask.astype(np.float64), np.ones(2 * w + 1), mode="same") > 0.5
    return mask


def pause_segments(mask: np.ndarray, fps: float = FPS, min_s: float = LONG_PAUSE_S) -> list[tuple[int, int]]:
    """[a, b) frame runs of non-speech at least ``min_s`` long with speech on both sides (a clip's lead-in and tail
    are not pauses: nothing says the speaker was talking around them)."""
    m = np.asarray(mask, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[1], m.astype(np.int8), [1]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])
            if a > 0 and b < len(m) and b - a >= min_s * fps]


def hand_speed(positions: np.ndarray, hand_ids: list[int], fps: float = FPS) -> np.ndarray:
    """(F,) mean speed (cm/s) of the hand/forearm joints: what a viewer reads as how lively the gesturing is."""
    return joint_speed(positions, fps)[:, hand_ids].mean(axis=1)


def pause_and_speech_speed(positions: np.ndarray, energy: np.ndarray, hand_ids: list[int],
                           fps: float = FPS) -> dict:
    """Hand speed summed and counted over the clip's speech frames and its long-pause frames, so clips can be pooled
    frame-weighted: {"speech_sum", "speech_n", "pause_sum", "pause_n"}."""
    n = min(len(positions), len(energy))
    speed, mask = hand_speed(positions[:n], hand_ids, fps), speech_mask(energy[:n], fps)
    pause = np.zeros(n, bool)
    for a, b in pause_segments(mask, fps):
        pause[a:b] = True
    return {"speech_sum": float(speed[mask].sum()), "speech_n": int(mask.sum()),
            "pause_sum": float(speed[pause].sum()), "pause_n": int(pause.sum())}


# ---------------------------------------------------------------- rank and power-law fits


def spearman(x, y) -> float:
    """Spearman rank correlation (average ranks for ties). NaN for fewer than 3 points or a constant x (nothing to
    follow); 0 for a constant y with varying x (it follows none of it)."""
    from scipy.stats import rankdata

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 3 or np.ptp(x) == 0:
        return float("nan")
    if np.ptp(y) == 0:
        return 0.0
    rx, ry = rankdata(x), rankdata(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def loglog_slope(x, y) -> tuple[float, float]:
    """(slope b, intercept a) of the least-squares fit log y = a + b log x: b = 0.5 means 10x in x gives ~3.2x in y."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or (x <= 0).any() or (y <= 0).any() or np.ptp(np.log(x)) == 0:
        return float("nan"), float("nan")
    b, a = np.polyfit(np.log(x), np.log(y), 1)
    return float(b), float(a)


# ---------------------------------------------------------------- smoothness and contact


def jitter(positions: np.ndarray, fps: float = FPS) -> float:
    """Mean jerk magnitude (cm/s^3) over all joints and frames."""
    if len(positions) < 4:
        return 0.0
    jerk = np.diff(positions, n=3, axis=0) * fps**3
    return float(np.linalg.norm(jerk, axis=-1).mean())


def foot_sliding(positions: np.ndarray, foot_ids: list[int], fps: float = FPS, contact_cm: float = 2.5) -> float:
    """Mean horizontal foot speed (cm/s) on frames where the foot is within contact_cm of its lowest height."""
    total, count = 0.0, 0
    for j in foot_ids:
        p = positions[:, j]
        vel = np.diff(p[:, [0, 2]], axis=0) * fps
        contact = p[1:, 1] < p[:, 1].min() + contact_cm
        if contact.any():
            total += float(np.linalg.norm(vel[contact], axis=-1).sum())
            count += int(contact.sum())
    return total / max(count, 1)


def diversity(samples: list[np.ndarray]) -> float:
    """Mean pairwise distance (cm per joint per frame) between generations of the same input."""
    if len(samples) < 2:
        return 0.0
    n = min(len(s) for s in samples)
    rel = [root_relative(s[:n]) for s in samples]
    dists = [np.linalg.norm(a - b, axis=-1).mean() for i, a in enumerate(rel) for b in rel[i + 1 :]]
    return float(np.mean(dists))


# ---------------------------------------------------------------- FGD


class MotionAutoencoder(nn.Module):
    """Conv1d autoencoder over 60-frame windows of root-relative joint positions (GENEA-style FGD)."""

    def __init__(self, dim: int, latent: int = FGD_LATENT, hidden: int = 128):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv1d(dim, hidden, 5, stride=2, padding=2), nn.LeakyReLU(0.2),
            nn.Conv1d(hidden, hidden, 5, stride=2, padding=2), nn.LeakyReLU(0.2),
            nn.Conv1d(hidden, latent, 5, stride=1, padding=2),
        )  # (B, dim, 60) -> (B, latent, 15)
        self.decoder = nn.Sequential(
            nn.ConvTranspose1d(latent, hidden, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.ConvTranspose1d(hidden, hidden, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.Conv1d(hidden, dim, 5, padding=2),
        )

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 60, dim) -> (B, latent): mean over time of the latent sequence."""
        return self.encoder(x.transpose(1, 2)).mean(dim=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x.transpose(1, 2))).transpose(1, 2)


def motion_windows(clips: list[np.ndarray], window: int = FGD_WINDOW, stride: int = 30) -> np.ndarray:
    """Cut root-relative position clips (F, J, 3) into (N, window, J*3) windows."""
    out = []
    for c in clips:
        rel = root_relative(c).reshape(len(c), -1)
        for s in range(0, len(rel) - window + 1, stride):
            out.append(rel[s : s + window])
    if not out:
        raise ValueError(f"no clip is at least {window} frames long")
    return np.stack(out).astype(np.float32)


@dataclass
class FGDModel:
    """A trained FGD autoencoder plus the input normalisation it was trained with."""

    net: MotionAutoencoder
    mean: np.ndarray
    std: np.ndarray

    def latents(self, clips: list[np.ndarray]) -> np.ndarray:
        w = (motion_windows(clips) - self.mean) / self.std
        with torch.no_grad():
            return self.net.encode(torch.from_numpy(w)).numpy().astype(np.float64)


def train_fgd_autoencoder(train_clips: list[np.ndarray], steps: int = 1500, seed: int = 0) -> FGDModel:
    """Fit the autoencoder on training-split ground truth (reconstruction MSE, Adam)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    w = motion_windows(train_clips)
    mean = w.reshape(-1, w.shape[-1]).mean(0)
    std = w.reshape(-1, w.shape[-1]).std(0) + 1e-2
    data = torch.from_numpy((w - mean) / std)
    net = MotionAutoencoder(w.shape[-1])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        idx = torch.randint(0, len(data), (min(64, len(data)),), generator=gen)
        loss = torch.mean((net(data[idx]) - data[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    return FGDModel(net, mean, std)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to two latent sets (N, D)."""
    from scipy import linalg

    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    eps = np.eye(len(s1)) * 1e-8
    covmean = np.real(linalg.sqrtm((s1 + eps) @ (s2 + eps)))
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(s1 + s2 - 2 * covmean))


# ---------------------------------------------------------------- style classifier


def style_descriptor(positions: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Per-clip summary a classifier can read: mean/std of root-relative positions and of joint speeds."""
    rel = root_relative(positions)
    speed = joint_speed(positions, fps)
    return np.concatenate([rel.mean(0).ravel(), rel.std(0).ravel(), speed.mean(0), speed.std(0)]).astype(np.float64)


@dataclass
class StyleClassifier:
    """Multinomial logistic regression on standardised style descriptors."""

    weights: np.ndarray
    bias: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def predict(self, descriptors: np.ndarray) -> np.ndarray:
        z = (descriptors - self.mean) / self.std
        return np.argmax(z @ self.weights + self.bias, axis=1)


# Floor of each descriptor dimension's spread (cm for positions, cm/s for speeds), added in quadrature before
# standardising. Without it, dimensions that hardly vary in the training takes (the synthetic legs: spread below
# 0.03 cm) get standardised into the largest numbers, and a clip whose legs drift by 1 cm/s is labelled by that
# drift: ground-truth accuracy fell from 0.79 to 0.15 under such a drift (52 validation clips), 0.83 with the
# floor (0.81 without the drift). Chosen on ground truth alone: clean and drifted accuracy.
STYLE_STD_FLOOR = 1.0


def train_style_classifier(descriptors: np.ndarray, labels: np.ndarray, n_classes: int, steps: int = 800,
                           l2: float = 1e-3, seed: int = 0, std_floor: float = STYLE_STD_FLOOR) -> StyleClassifier:
    """Full-batch gradient descent on softmax cross-entropy; small and deterministic."""
    torch.manual_seed(seed)
    mean = descriptors.mean(0)
    std = np.sqrt(descriptors.std(0) ** 2 + std_floor**2) + 1e-6
    x = torch.from_numpy((descriptors - mean) / std).float()
    y = torch.from_numpy(np.asarray(labels)).long()
    w = torch.zeros(x.shape[1], n_classes, requires_grad=True)
    b = torch.zeros(n_classes, requires_grad=True)
    opt = torch.optim.Adam([w, b], lr=0.05)
    for _ in range(steps):
        loss = nn.functional.cross_entropy(x @ w + b, y) + l2 * (w**2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return StyleClassifier(w.detach().numpy().astype(np.float64), b.detach().numpy().astype(np.float64), mean, std)


def clip_windows(positions: np.ndarray, window: int, stride: int) -> list[np.ndarray]:
    """Fixed-length windows of a clip, for classifying styles on equal footing."""
    return [positions[s : s + window] for s in range(0, len(positions) - window + 1, stride)]
