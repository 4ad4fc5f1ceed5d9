"""Time gesture_core.audio on 10 minutes of speech against the 10 s target, and against a naive loop.

Speech comes from espeak-ng (tiled to length) or, without it, a synthetic voiced signal. It is
written as a 44.1 kHz stereo WAV so the timed load includes decoding, mono mixing and resampling.
The naive baseline calls librosa once per frame on a 30 s subset and is extrapolated linearly;
its values are compared with the vectorised ones so that both compute the same thing.

    .venv/bin/python bench/audio_features.py [--minutes 10] [--naive-seconds 30]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gesture_core import audio as A  # noqa: E402

TARGET_S = 10.0
TEXT = (
    "Good morning everyone. Today I want to talk about how we move our hands while we speak, "
    "and why a character that gestures in time with its voice feels so much more alive. "
    "Notice how the rhythm of the words, the pauses and the emphasis all line up with the motion."
)


def speech(seconds: float, sr: int, workdir: Path) -> tuple[np.ndarray, str]:
    """Mono float32 speech of the given length at sr, and where it came from."""
    import librosa

    if shutil.which("espeak-ng"):
        out = workdir / "espeak.wav"
        subprocess.run(["espeak-ng", "-w", str(out), TEXT], check=True, capture_output=True, timeout=60)
        base, base_sr = sf.read(out, dtype="float32")
        base = np.concatenate([base, np.zeros(int(0.4 * base_sr), np.float32)])  # a pause between repeats
        base = librosa.resample(base, orig_sr=base_sr, target_sr=sr, res_type=A.RES_TYPE)
        source = f"espeak-ng ({len(base) / sr:.1f} s tiled)"
    else:
        rng = np.random.default_rng(0)
        t = np.arange(int(8 * sr)) / sr
        f0 = 140 + 30 * np.sin(2 * np.pi * 0.7 * t)
        phase = 2 * np.pi * np.cumsum(f0) / sr
        voiced = sum(np.sin(k * phase) / k for k in range(1, 20))
        syll = np.clip(np.sin(2 * np.pi * 4 * t), 0, None) * (np.sin(2 * np.pi * 0.25 * t) > -0.6)
        base = (0.2 * voiced * syll + 0.005 * rng.standard_normal(len(t))).astype(np.float32)
        source = "synthetic voiced signal (espeak-ng missing)"
    n = int(round(seconds * sr))
    return np.resize(base, n).astype(np.float32), source


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def naive(wave16: np.ndarray, n_frames: int):
    """Per-frame librosa calls: the obvious loop the vectorised code replaces."""
    import librosa
    import scipy.fft

    half_fft, half_raw = A.N_FFT // 2, A.SAMPLES_PER_FRAME // 2
    pad = max(half_fft, half_raw) + 1
    padded = np.pad(wave16, (pad, pad + A.N_FFT))
    mel, mfcc, energy, raw = [], [], [], []
    times = dict.fromkeys(("mel", "mfcc", "energy", "raw"), 0.0)
    for f in range(n_frames):
        c = int(np.floor(f * A.SAMPLE_RATE / A.FPS + 0.5)) + pad
        t0 = time.perf_counter()
        seg = padded[c - half_fft : c + half_fft]
        m = librosa.feature.melspectrogram(
            y=seg,
            sr=A.SAMPLE_RATE,
            n_fft=A.N_FFT,
            hop_length=A.N_FFT,
            win_length=A.WIN_LENGTH,
            window="hann",
            center=False,
            power=2.0,
            n_mels=A.N_MELS,
        )[:, 0]
        lm = np.log(np.maximum(m, A.MEL_FLOOR))
        t1 = time.perf_counter()
        cc = scipy.fft.dct(lm, type=2, norm="ortho")[: A.N_MFCC]
        t2 = time.perf_counter()
        chunk = padded[c - half_raw : c - half_raw + A.SAMPLES_PER_FRAME]
        r = librosa.feature.rms(y=chunk, frame_length=A.SAMPLES_PER_FRAME, hop_length=A.SAMPLES_PER_FRAME, center=False)
        e = np.log(max(float(r[0, 0]), A.ENERGY_FLOOR))
        t3 = time.perf_counter()
        raw.append(chunk.copy())
        t4 = time.perf_counter()
        mel.append(lm)
        mfcc.append(cc)
        energy.append(e)
        times["mel"] += t1 - t0
        times["mfcc"] += t2 - t1
        times["energy"] += t3 - t2
        times["raw"] += t4 - t3
    arrays = {"mel": np.array(mel), "mfcc": np.array(mfcc), "energy": np.array(energy)[:, None], "raw": np.array(raw)}
    return arrays, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--naive-seconds", type=float, default=30.0)
    args = ap.parse_args()
    seconds = args.minutes * 60

    # One-time costs (librosa's lazy imports, the mel filter bank) are timed apart.
    _, warm = timed(A.compute_features, np.zeros(48000, np.float32), 48000)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mono44, source = speech(seconds, 44100, tmp)
        stereo = np.stack([mono44, 0.8 * mono44], axis=1)
        path = tmp / "take_44k_stereo.wav"
        sf.write(path, stereo, 44100, subtype="PCM_16")
        del stereo, mono44

        # One-time costs (librosa's lazy imports, the mel filter bank) are timed apart.
        wave16, t_load = timed(A.load_audio, path)
        n_frames = A.n_frames_for(int(round(seconds * 44100)), 44100)
        centres, t_cent = timed(A.frame_centres, n_frames)
        mel, t_mel = timed(A.log_mel_frames, wave16, centres)
        _, t_mfcc = timed(A.mfcc_from_log_mel, mel)
        _, t_energy = timed(A.log_rms_frames, wave16, centres)
        _, t_raw = timed(A.raw_frames, wave16, centres)
        feats, t_feat = timed(A.compute_features, wave16, A.SAMPLE_RATE, A.FPS, n_frames)
        _, t_e2e = timed(A.features_for_file, path)

        n_sub = A.n_frames_for(int(args.naive_seconds * A.SAMPLE_RATE), A.SAMPLE_RATE)
        scale = n_frames / n_sub
        ref, nt = naive(wave16[: int(args.naive_seconds * A.SAMPLE_RATE)], n_sub)

    # Both paths must agree on the frames the subset shares (the last few see different padding).
    k = n_sub - 20
    diffs = {kind: float(np.abs(ref[kind][:k] - feats.as_array(kind)[:k]).max()) for kind in ref}

    print(f"audio: {seconds / 60:g} min of {source}, 44.1 kHz stereo PCM_16 WAV -> {n_frames} frames at 60 fps")
    print(f"one-time warm-up (lazy imports, filter bank): {warm:.2f} s, not included below")
    print(
        f"naive baseline: per-frame librosa loop on {args.naive_seconds:g} s ({n_sub} frames), x{scale:g} extrapolated\n"
    )
    rows = [
        ("load+resample (44.1k stereo)", t_load, None),
        ("frame centres", t_cent, None),
        ("mel (80, log)", t_mel, nt["mel"] * scale),
        ("mfcc (13)", t_mfcc, nt["mfcc"] * scale),
        ("energy (log RMS)", t_energy, nt["energy"] * scale),
        ("raw (267)", t_raw, nt["raw"] * scale),
        ("compute_features (all four)", t_feat, sum(nt.values()) * scale),
        ("total = load + compute_features", t_load + t_feat, t_load + sum(nt.values()) * scale),
        ("features_for_file end to end", t_e2e, None),
    ]
    print(f"| {'stage':34s} | {'seconds':>8s} | {'/ 10 s target':>13s} | {'naive (s)':>10s} | {'naive / ours':>12s} |")
    print(f"|{'-' * 36}|{'-' * 10}|{'-' * 15}|{'-' * 12}|{'-' * 14}|")
    for name, t, tn in rows:
        naive_s = f"{tn:10.2f}" if tn is not None else f"{'-':>10s}"
        ratio = f"{tn / t:11.1f}x" if tn is not None else f"{'-':>12s}"
        print(f"| {name:34s} | {t:8.3f} | {t / TARGET_S:13.3f} | {naive_s} | {ratio} |")
    ok = t_load + t_feat < TARGET_S
    print(f"\ntarget: total under {TARGET_S:g} s for 10 min -> {'met' if ok else 'MISSED'}")
    print("max |naive - vectorised| on the subset: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))


if __name__ == "__main__":
    main()
