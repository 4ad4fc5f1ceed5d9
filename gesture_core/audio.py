"""Speech audio in, per-frame features out, aligned with 60 fps motion frame for frame.

Frame f of a take stands for time f / 60 s. Every feature of frame f is computed from a window
centred on the sample nearest to f * 16000 / 60 (rounding error at most 1/3 sample, 21 us): the
frames are cut at fractional hops of 266.67 samples directly, instead of running an STFT at hop
200 (80 fps, ZeroEGGS) and interpolating to 60 fps. Direct cutting lands exactly on the motion
frame times, does not blur onsets by interpolation, and computes 25% fewer spectra.

Features per frame:
- mel:    natural log of an 80-band mel power spectrum (Slaney mel scale and filter norm,
          0-8 kHz) of a 25 ms Hann window (400 samples, FFT size 512), floored at MEL_FLOOR.
- energy: log RMS of the frame's own 267-sample chunk, floored at ENERGY_FLOOR.
- mfcc:   first 13 orthonormal DCT-II coefficients of that log-mel (natural log, not dB).
- raw:    267 waveform samples (one frame period at 16 kHz, rounded up), centre at index 133;
          zero padded beyond either end of the audio.
- fbank:  the 128-bin Kaldi fbank at 100 fps that the pretrained AudioSet AST reads (``fbank_window``), at its
          own rate: fbank_length(n) rows stand for n motion frames.
Silence is valid input: it gives the floor values, not NaN or -inf.
"""

from __future__ import annotations

import os
import stat
import struct
from dataclasses import dataclass

import numpy as np

from .errors import AudioError, ConfigError

SAMPLE_RATE = 16000
FPS = 60
N_MELS = 80
N_MFCC = 13
SAMPLES_PER_FRAME = 267  # ceil(16000 / 60)
AUDIO_DIM = {"mel": N_MELS, "energy": 1, "mfcc": N_MFCC, "raw": SAMPLES_PER_FRAME, "mel_energy": N_MELS + 1}

WIN_LENGTH = 400  # 25 ms at 16 kHz: the usual speech analysis window, short enough to keep onsets sharp
N_FFT = 512  # 257 bins of 31 Hz: with 80 Slaney mel bands over 0-8 kHz no filter is empty
MEL_FLOOR = 1e-10  # power floor before the log (about -100 dB re. full-scale amplitude)
ENERGY_FLOOR = 1e-5  # RMS floor before the log (-100 dBFS), matching MEL_FLOOR
# soxr "HQ": a linear-phase polyphase resampler in C (no time shift, 20-bit quality, passband to
# ~91% of Nyquist, i.e. ~7.3 kHz at 16 kHz, above the speech band that matters for gesture). It is
# librosa's default, ~0.15 s for 10 min at 44.1 kHz (far faster than resampy's kaiser_best or the
# FFT method) and streams in memory linear in the length.
RES_TYPE = "soxr_hq"
_BLOCK = 8192  # frames per STFT block: bounds temporary memory to ~60 MB for any length
# What a usable file holds: 4 h of speech; samples per byte beyond FLAC's most compressible (digital silence in
# its largest blocks, ~4700); float samples within 100x full scale (they should lie in [-1, 1]).
MAX_SECONDS = 4 * 3600
MAX_SAMPLES_PER_BYTE = 10_000
MAX_AMPLITUDE = 100.0

_KINDS = ("mel", "energy", "mfcc", "raw", "mel_energy")


def n_frames_for(n_samples: int, sr: int, fps: float = FPS) -> int:
    """Motion frames for n_samples at rate sr: round(n / sr * fps), the project-wide rule."""
    return int(round(n_samples / sr * fps))


# ----------------------------------------------------------------------------------------- loading


def _check_wave(
    wave: np.ndarray, sr: int, where: str, channels_last: bool | None = None, fps: float = FPS
) -> np.ndarray:
    """Mix (n,), (n, ch) or (ch, n) to mono float32 and reject what cannot give even one frame.

    channels_last=None guesses the layout: the channel axis is the short one.
    """
    wave = np.asarray(wave)
    if wave.dtype.kind not in "fiu":
        raise AudioError(where, f"audio samples must be numbers, got dtype {wave.dtype}")
    if wave.dtype.kind in "iu":  # integer PCM handed over in memory: scale to [-1, 1)
        half = float(2 ** (8 * wave.dtype.itemsize - 1))
        wave = (wave - half if wave.dtype.kind == "u" else wave) / half
    wave = wave.astype(np.float32, copy=False)
    if wave.ndim == 2 and wave.size == 0:
        raise AudioError(where, "contains no audio samples (header only, or truncated)")
    if wave.ndim == 2:
        # (ch, n) from librosa, (n, ch) from soundfile. A matrix product mixes ~10x faster than
        # mean() on the strided layout (0.04 s for 10 min of stereo).
        if channels_last is None:
            channels_last = wave.shape[1] <= wave.shape[0]
        if not channels_last:
            wave = np.full(wave.shape[0], 1.0 / wave.shape[0], np.float32) @ wave
        else:
            wave = wave @ np.full(wave.shape[1], 1.0 / wave.shape[1], np.float32)
    elif wave.ndim != 1:
        raise AudioError(where, f"audio must be 1-D (samples) or 2-D (samples x channels), got shape {wave.shape}")
    wave = np.ascontiguousarray(wave, dtype=np.float32)
    if not sr or sr <= 0:
        raise AudioError(where, f"invalid sample rate {sr}")
    n = wave.shape[0]
    if n == 0:
        raise AudioError(where, "contains no audio samples (header only, or truncated)")
    if n_frames_for(n, sr, fps) < 1:
        raise AudioError(
            where, f"audio is too short: {n} sample(s) at {sr} Hz is less than half a frame (1/{2 * fps:g} s)"
        )
    if not (wave.max() <= MAX_AMPLITUDE and wave.min() >= -MAX_AMPLITUDE):  # NaN fails too
        bad = ~np.isfinite(wave)
        if bad.any():
            first = int(np.argmax(bad))
            raise AudioError(
                where, f"contains {int(bad.sum())} NaN/inf sample(s), the first at sample {first} ({first / sr:.3f} s)"
            )
        first = int(np.argmax(np.abs(wave) > MAX_AMPLITUDE))
        raise AudioError(where, f"sample {first} ({first / sr:.3f} s) is {wave[first]:.3g}: float samples should lie "
                                f"in [-1, 1], at most +-{MAX_AMPLITUDE:g} is accepted")
    return wave


def _resample(wave: np.ndarray, sr: int, target_sr: int) -> np.ndarray:
    """soxr at RES_TYPE straight, not through librosa.resample (whose import pulls in scipy.signal, ~1.5 s), cut or
    zero-padded to ceil(len * target_sr / sr) samples as librosa does, so the features are the same."""
    if sr == target_sr:
        return wave
    import soxr

    out = soxr.resample(np.asarray(wave, dtype=np.float32), sr, target_sr, quality=RES_TYPE)
    n = int(np.ceil(len(wave) * float(target_sr) / sr))
    out = out[:n] if len(out) >= n else np.pad(out, (0, n - len(out)))
    return np.ascontiguousarray(out, np.float32)


def _wav_truncation(path: str, size: int) -> str | None:
    """A reason if a RIFF/WAVE file's data chunk is shorter than its header says.

    libsndfile silently reads what is there, so a half-copied WAV would otherwise pass as a
    shorter take and the motion would come out too short without any warning.
    """
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        pos = 12
        while pos + 8 <= size:
            fh.seek(pos)
            cid, csize = struct.unpack("<4sI", fh.read(8))
            if cid == b"data":
                have = size - (pos + 8)
                # Writers that stream to a pipe cannot seek back and leave a placeholder: 0, or a
                # value near 2 or 4 GiB (espeak-ng/sox --stdout write 0x7FFFF000, ffmpeg 0xFFFFFFFF).
                streamed = csize == 0 or csize >= 0x7FFF0000
                if not streamed and have < csize:
                    return f"truncated: the data chunk declares {csize} bytes but only {have} are present"
                return None
            pos += 8 + csize + (csize & 1)
    return None


def _read_file(path) -> tuple[np.ndarray, int]:
    """The file's samples as (n, channels) float32 and its rate, or AudioError saying why not."""
    import soundfile as sf

    path = os.fspath(path)
    try:
        st = os.stat(path)  # before opening: opening a FIFO blocks, reading /dev/zero never ends
    except FileNotFoundError:
        raise AudioError(path, "file does not exist") from None
    except OSError as e:
        raise AudioError(path, f"cannot be opened ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        raise AudioError(path, "is a directory, not an audio file")
    if not stat.S_ISREG(st.st_mode):
        raise AudioError(path, "not a regular file (a device, FIFO or socket)")
    size = st.st_size
    if size == 0:
        raise AudioError(path, "file is empty (0 bytes)")
    try:
        with sf.SoundFile(path) as f:
            sr, declared, channels = f.samplerate, f.frames, f.channels
            if declared * channels > MAX_SAMPLES_PER_BYTE * size:
                raise AudioError(path, f"the header declares {declared} frames x {channels} channel(s), more than "
                                       f"its {size} bytes can hold (corrupt header?)")
            if declared > MAX_SECONDS * max(sr, 1):
                raise AudioError(path, f"the header declares {declared / max(sr, 1) / 3600:.1f} h of audio; at most "
                                       f"{MAX_SECONDS // 3600} h is accepted")
            if declared * channels <= 4 * size:  # any PCM, and FLAC of speech
                data = f.read(dtype="float32", always_2d=True)
            else:  # highly compressed: blocks, so memory follows what is decoded, not what the header says
                blocks = []
                while not blocks or len(blocks[-1]):  # the last read comes back empty
                    blocks.append(f.read(1 << 20, dtype="float32", always_2d=True))
                data = np.concatenate(blocks)
    except sf.LibsndfileError as e:
        msg = str(e.error_string) if hasattr(e, "error_string") else str(e)
        if "recognised" in msg or "recognized" in msg:
            raise AudioError(path, "not an audio file soundfile can read (format not recognised)") from None
        if "System error" in msg:
            raise AudioError(path, "cannot be opened (permission denied or unreadable)") from None
        raise AudioError(path, f"cannot decode the audio (corrupt or truncated file?): {msg}") from None
    except (RuntimeError, TypeError, ValueError, OSError) as e:
        raise AudioError(path, f"cannot read the audio: {e}") from None
    if data.shape[0] < declared:
        raise AudioError(
            path, f"truncated: the header declares {declared} samples but only {data.shape[0]} could be read"
        )
    reason = _wav_truncation(path, size)
    if reason is not None:
        raise AudioError(path, reason)
    return data, sr


def load_audio(path, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Read WAV/FLAC/OGG (anything libsndfile reads), mix to mono, resample to sr: float32 (n,)."""
    data, file_sr = _read_file(path)
    return _resample(_check_wave(data, file_sr, os.fspath(path), channels_last=True), file_sr, sr)


def load_audio_array(wave, sr: int, target_sr: int = SAMPLE_RATE, source: str = "<memory>") -> np.ndarray:
    """In-memory twin of load_audio: wave (n,), (n, ch) or (ch, n) at rate sr -> mono float32 at target_sr.

    Integer arrays are taken as PCM and scaled to [-1, 1). `source` names the audio in errors.
    """
    return _resample(_check_wave(wave, sr, source), sr, target_sr)


# ---------------------------------------------------------------------------------------- features


def wave_of_frames(wave: np.ndarray, lo: int, hi: int, sr: int = SAMPLE_RATE, fps: float = FPS) -> np.ndarray:
    """The part of a waveform that motion frames lo..hi-1 cover, exactly hi - lo frames long (zeros past its end)."""
    per = sr / fps
    s0, n = int(round(lo * per)), int(round((hi - lo) * per))
    out = np.asarray(wave[s0 : s0 + n], dtype=np.float32)
    return out if len(out) == n else np.concatenate([out, np.zeros(n - len(out), np.float32)])


def frame_centres(n_frames: int, sr: int = SAMPLE_RATE, fps: float = FPS) -> np.ndarray:
    """Sample index nearest to each frame time f / fps (half rounds up), int64 (n_frames,)."""
    return np.floor(np.arange(n_frames, dtype=np.float64) * (sr / fps) + 0.5).astype(np.int64)


def _gather(wave: np.ndarray, centres: np.ndarray, length: int, centre_index: int) -> np.ndarray:
    """(F, length) windows with sample `centres[f]` at column `centre_index`; zeros outside the audio."""
    lo = int(centres[0]) - centre_index if len(centres) else 0
    hi = int(centres[-1]) - centre_index + length if len(centres) else 0
    pad_l, pad_r = max(0, -lo), max(0, hi - len(wave))
    padded = np.pad(wave, (pad_l, pad_r)) if (pad_l or pad_r) else wave
    # Row-indexing a strided window view copies whole rows: ~2x faster than a (F, length) index array.
    return np.lib.stride_tricks.sliding_window_view(padded, length)[centres - centre_index + pad_l]


def _hz_to_mel(hz):
    """Slaney's mel scale: linear (200/3 Hz per mel) below 1 kHz, logarithmic (6.4x per 27 mels) above."""
    hz = np.asarray(hz, dtype=np.float64)
    log_part = 15.0 + np.log(np.maximum(hz, 1000.0) / 1000.0) / (np.log(6.4) / 27.0)
    return np.where(hz >= 1000.0, log_part, hz / (200.0 / 3.0))


def _mel_to_hz(mel):
    mel = np.asarray(mel, dtype=np.float64)
    return np.where(mel >= 15.0, 1000.0 * np.exp((np.log(6.4) / 27.0) * (mel - 15.0)), mel * (200.0 / 3.0))


def mel_filterbank(sr: int = SAMPLE_RATE, n_fft: int = N_FFT, n_mels: int = N_MELS) -> np.ndarray:
    """(1 + n_fft // 2, n_mels) Slaney-normalised triangular mel filters over 0 .. sr/2 (librosa.filters.mel's
    defaults, which the bundled model was trained on), built here because importing librosa's filters pulls in
    scipy.signal: about 1.5 s of every run."""
    bins = np.linspace(0.0, sr / 2.0, 1 + n_fft // 2)
    edges = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(sr / 2.0), n_mels + 2))
    width = np.diff(edges)
    rising = (bins[None] - edges[:-2, None]) / width[:-1, None]
    falling = (edges[2:, None] - bins[None]) / width[1:, None]
    weights = np.maximum(0.0, np.minimum(rising, falling)) * (2.0 / (edges[2:] - edges[:-2]))[:, None]
    return np.ascontiguousarray(weights.T.astype(np.float32))


def periodic_hann(n: int) -> np.ndarray:
    """Periodic Hann window of n samples: its peak (index n // 2) sits exactly on the frame's centre sample."""
    return (0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)).astype(np.float32)


_MEL_BASIS: np.ndarray | None = None
_WINDOW: np.ndarray | None = None


def _mel_basis() -> tuple[np.ndarray, np.ndarray]:
    global _MEL_BASIS, _WINDOW
    if _MEL_BASIS is None:
        _MEL_BASIS, _WINDOW = mel_filterbank(), periodic_hann(WIN_LENGTH)
    return _MEL_BASIS, _WINDOW


def log_mel_frames(wave: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(F, 80) log mel power of 16 kHz `wave` around each centre sample (numpy's FFT: scipy.fft's import alone
    took 0.1-0.2 s of a run)."""
    basis, window = _mel_basis()
    out = np.empty((len(centres), N_MELS), np.float32)
    for a in range(0, len(centres), _BLOCK):
        frames = _gather(wave, centres[a : a + _BLOCK], WIN_LENGTH, WIN_LENGTH // 2) * window
        spec = np.fft.rfft(frames, n=N_FFT, axis=-1)
        power = (spec.real**2 + spec.imag**2).astype(np.float32)
        out[a : a + _BLOCK] = np.log(np.maximum(power @ basis, MEL_FLOOR))
    return out


def mfcc_from_log_mel(log_mel: np.ndarray, n_mfcc: int = N_MFCC) -> np.ndarray:
    """(F, n_mfcc) cepstra: orthonormal DCT-II over the mel axis of the log-mel, first coefficients."""
    import scipy.fft

    return scipy.fft.dct(log_mel, type=2, norm="ortho", axis=-1)[:, :n_mfcc].astype(np.float32)


def raw_frames(wave: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(F, 267) waveform chunks, centre sample at index 133."""
    return _gather(wave, centres, SAMPLES_PER_FRAME, SAMPLES_PER_FRAME // 2).astype(np.float32, copy=False)


def log_rms_frames(wave: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(F, 1) log RMS of each frame's 267-sample chunk (chunks tile the audio without gaps)."""
    chunks = raw_frames(wave, centres)
    rms = np.sqrt(np.einsum("ij,ij->i", chunks, chunks, dtype=np.float64) / SAMPLES_PER_FRAME)
    return np.log(np.maximum(rms, ENERGY_FLOOR)).astype(np.float32)[:, None]


@dataclass
class AudioFeatures:
    """Per-frame features of one take at `fps`; row f stands for time f / fps.

    duration: seconds of the source audio (frames past it, when n_frames asked for more, are silence).
    """

    mel: np.ndarray  # (F, 80)
    energy: np.ndarray  # (F, 1)
    mfcc: np.ndarray  # (F, 13)
    raw: np.ndarray  # (F, 267)
    fps: float = FPS
    duration: float = 0.0
    # the 16 kHz samples of the same frames (sample 0 = frame 0), for front ends at their own rate (the fbank)
    wave: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return self.mel.shape[0]

    def as_array(self, kind: str) -> np.ndarray:
        """(F, AUDIO_DIM[kind]) float32; "mel_energy" is [energy (1), mel (80)], the project's agreed order.

        (ZeroEGGS' own stats.npz puts its energy last; the order here only has to match training.)
        """
        if kind == "mel_energy":
            return np.concatenate([self.energy, self.mel], axis=1)
        if kind not in _KINDS:
            raise ConfigError(f"unknown audio feature kind {kind!r}; expected one of {', '.join(_KINDS)}")
        return getattr(self, kind)

    def as_dict(self, kinds=("mel", "energy", "raw")) -> dict[str, np.ndarray]:
        """{kind: (F, dim)} for the model's encode_audio."""
        return {k: self.as_array(k) for k in kinds}

    def slice(self, a: int, b: int) -> AudioFeatures:
        """Frames a:b (same convention as Motion.slice), duration clipped to the slice."""
        n = len(range(*slice(a, b).indices(self.n_frames)))
        wave = None
        if self.wave is not None:
            lo, hi = (round(f * SAMPLE_RATE / self.fps) for f in slice(a, b).indices(self.n_frames)[:2])
            wave = self.wave[lo:hi]
        return AudioFeatures(self.mel[a:b], self.energy[a:b], self.mfcc[a:b], self.raw[a:b], self.fps, n / self.fps,
                             wave)


def _features(wave16: np.ndarray, n_frames: int, fps: float, duration: float) -> AudioFeatures:
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    centres = frame_centres(int(n_frames), SAMPLE_RATE, fps)
    mel = log_mel_frames(wave16, centres)
    return AudioFeatures(
        mel=mel,
        energy=log_rms_frames(wave16, centres),
        mfcc=mfcc_from_log_mel(mel),
        raw=raw_frames(wave16, centres),
        fps=fps,
        duration=duration,
    )


def silence(kind: str, dim: int) -> np.ndarray:
    """The (dim,) feature values of silence for a kind: what frames past the ends of a clip or take read."""
    import math

    if kind == "mel":
        return np.full(dim, math.log(MEL_FLOOR), np.float32)
    if kind == "energy":
        return np.full(dim, math.log(ENERGY_FLOOR), np.float32)
    if kind == "mel_energy":
        return np.array([math.log(ENERGY_FLOOR)] + [math.log(MEL_FLOOR)] * (dim - 1), np.float32)
    if kind == "mfcc":
        return mfcc_from_log_mel(np.full((1, N_MELS), math.log(MEL_FLOOR), np.float32))[0]
    return np.zeros(dim, np.float32)


def window_features(wave: np.ndarray, a: int, b: int, kinds, fps: float = FPS) -> dict[str, np.ndarray]:
    """{kind: (b - a, dim)} features of frames a..b-1 of a 16 kHz waveform (frames outside it hear silence), computed
    for those frames only, so a long clip is never analysed at once; "fbank" is fbank_window's. Cepstra and raw
    chunks are computed only when asked for (the cepstra's DCT imported scipy.fft into every run)."""
    centres = np.floor(np.arange(a, b, dtype=np.float64) * (SAMPLE_RATE / fps) + 0.5).astype(np.int64)
    mel = log_mel_frames(wave, centres)
    feats = AudioFeatures(mel=mel, energy=log_rms_frames(wave, centres),
                          mfcc=mfcc_from_log_mel(mel) if "mfcc" in kinds else None,
                          raw=raw_frames(wave, centres) if "raw" in kinds else None)
    out = {k: feats.as_array(k) for k in kinds if k != "fbank"}
    if "fbank" in kinds:
        out["fbank"] = fbank_window(wave, a, b)
    return out


def compute_features(wave, sr: int = SAMPLE_RATE, fps: float = FPS, n_frames: int | None = None) -> AudioFeatures:
    """Features of a waveform (any rate; resampled to 16 kHz first).

    n_frames defaults to the frame rule on the input length; pass a motion's frame count to get
    exactly that many rows (extra rows are silence, missing ones are cut from the end).
    """
    mono = _check_wave(wave, sr, "<memory>", fps=fps)
    if n_frames is None:
        n_frames = n_frames_for(len(mono), sr, fps)
    return _features(_resample(mono, sr, SAMPLE_RATE), n_frames, fps, len(mono) / sr)


def features_for_file(path, n_frames: int | None = None, fps: float = FPS) -> AudioFeatures:
    """load_audio + compute_features; the default frame count comes from the file's own rate and length."""
    data, file_sr = _read_file(path)
    mono = _check_wave(data, file_sr, os.fspath(path), channels_last=True, fps=fps)
    if n_frames is None:
        n_frames = n_frames_for(len(mono), file_sr, fps)
    return _features(_resample(mono, file_sr, SAMPLE_RATE), n_frames, fps, len(mono) / file_sr)


# ------------------------------------------------------------------------------ fbank (pretrained AST)

FBANK_BINS = 128
FBANK_FPS = 100
FBANK_HOP = SAMPLE_RATE // FBANK_FPS  # 160 samples: 10 ms


def kaldi_fbank(wave: np.ndarray, n_mels: int = FBANK_BINS) -> np.ndarray:
    """(n, 128) Kaldi-style log mel fbank at 100 fps, normalised as the AudioSet AST expects:
    (fbank + 4.2677393) / (2 * 4.5689974); n = 1 + (len - 400) // 160.

    The settings the AST was trained with (torchaudio's kaldi.fbank as AST's recipe and Hugging Face's
    ASTFeatureExtractor call it): samples in [-1, 1] (not 16-bit values), 25 ms Hann ('hanning') window,
    10 ms hop, DC removed, pre-emphasis 0.97, no dither. tests/test_ast_port.py checks it against
    ASTFeatureExtractor."""
    win = WIN_LENGTH
    wave = np.asarray(wave, np.float64)
    if len(wave) < win:
        wave = np.pad(wave, (0, win - len(wave)))
    n = 1 + (len(wave) - win) // FBANK_HOP
    frames = wave[np.arange(n)[:, None] * FBANK_HOP + np.arange(win)]
    frames = frames - frames.mean(axis=1, keepdims=True)
    frames = np.concatenate([frames[:, :1] * (1 - 0.97), frames[:, 1:] - 0.97 * frames[:, :-1]], axis=1)
    hann = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(win) / (win - 1))
    power = np.abs(np.fft.rfft(frames * hann, n=N_FFT, axis=1)) ** 2
    mel = lambda f: 1127.0 * np.log1p(np.asarray(f) / 700.0)  # noqa: E731
    edges = np.linspace(mel(20.0), mel(SAMPLE_RATE / 2), n_mels + 2)
    fm = mel(np.arange(N_FFT // 2 + 1) * SAMPLE_RATE / N_FFT)
    left, centre, right = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    bank = np.maximum(0.0, np.minimum((fm - left) / (centre - left), (right - fm) / (right - centre)))
    fb = np.log(np.maximum(power @ bank.T, np.finfo(np.float32).eps))
    return ((fb + 4.2677393) / (2 * 4.5689974)).astype(np.float32)


def fbank_length(n_frames: int) -> int:
    """fbank rows that stand for n_frames motion frames, round(n * 100 / 60): one count per window length, so
    training batches stack and generation's windows match them."""
    return max(1, int(round(n_frames * FBANK_FPS / FPS)))


def fbank_window(wave: np.ndarray, a: int, b: int) -> np.ndarray:
    """(fbank_length(b - a), 128) fbank of motion frames a..b-1 of a 16 kHz wave (sample 0 = frame 0; zeros outside
    it): the one definition that generation, training and evaluation all feed the pretrained AST."""
    lo = int(round(a * SAMPLE_RATE / FPS))
    n = fbank_length(b - a)
    hi = lo + FBANK_HOP * (n - 1) + WIN_LENGTH
    seg = np.zeros(hi - lo, np.float32)
    s0, s1 = max(lo, 0), min(hi, len(wave))
    if s1 > s0:
        seg[s0 - lo : s1 - lo] = wave[s0:s1]
    return kaldi_fbank(seg)
