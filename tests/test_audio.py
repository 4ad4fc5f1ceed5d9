"""Audio loading, the frame-count rule, audio/motion alignment and the per-frame features."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from gesture_core import audio as A
from gesture_core.errors import AudioError, ConfigError

SR = A.SAMPLE_RATE


def tone(freq, seconds, sr=SR, amp=0.5):
    t = np.arange(int(round(seconds * sr))) / sr
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def clicks(times, seconds, sr, amp=0.9):
    """Silence with a 2 ms burst of noise starting at each time (pick times whose burst fits in one frame)."""
    x = np.zeros(int(round(seconds * sr)), np.float32)
    rng = np.random.default_rng(0)
    for t in times:
        a = int(round(t * sr))
        n = int(0.002 * sr)
        x[a : a + n] = amp * rng.uniform(-1, 1, n)
    return x


# --------------------------------------------------------------------------------- bad input


def _write_truncated(path, fmt):
    sf.write(path, tone(440, 2.0), SR, format=fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _bad_missing(p):
    return p


def _bad_empty(p):
    p.write_bytes(b"")
    return p


def _bad_truncated_wav(p):
    _write_truncated(p, "WAV")
    return p


def _bad_truncated_flac(p):
    p = p.with_suffix(".flac")
    _write_truncated(p, "FLAC")
    return p


def _bad_text(p):
    p.write_text("this is not audio\n" * 20)
    return p


def _bad_header_only(p):
    sf.write(p, np.zeros(0, np.float32), SR)
    return p


def _bad_header_only_stereo(p):
    sf.write(p, np.zeros((0, 2), np.float32), SR)
    return p


def _bad_one_sample(p):
    sf.write(p, np.zeros(1, np.float32), SR)
    return p


def _bad_nan(p):
    x = tone(440, 0.5)
    x[1000] = np.nan
    sf.write(p, x, SR, subtype="FLOAT")
    return p


def _bad_inf(p):
    x = np.stack([tone(440, 0.5), tone(440, 0.5)], axis=1)
    x[7000, 1] = np.inf
    sf.write(p, x, SR, subtype="FLOAT")
    return p


def _bad_directory(p):
    p.mkdir()
    return p


def _flac_declaring(p, frames, seconds=2.0):
    """A valid noise FLAC whose STREAMINFO total-samples field (36 bits) is patched to `frames`."""
    p = p.with_suffix(".flac")
    sf.write(p, np.random.default_rng(0).uniform(-0.5, 0.5, int(seconds * SR)).astype(np.float32), SR, subtype="PCM_16")
    data = bytearray(p.read_bytes())
    assert data[:4] == b"fLaC" and data[4] & 0x7F == 0  # STREAMINFO first: bytes 18..25 end with the 36-bit count
    field = int.from_bytes(data[18:26], "big")
    data[18:26] = ((field >> 36 << 36) | frames).to_bytes(8, "big")
    p.write_bytes(bytes(data))
    return p


def _bad_float_huge(p):
    x = tone(440, 0.5)
    x[5000] = 1e30
    sf.write(p, x, SR, subtype="FLOAT")
    return p


def _bad_fifo(p):
    import os

    os.mkfifo(p)  # opening it would wait for a writer forever
    return p


BAD = {
    "missing": (_bad_missing, "does not exist"),
    "empty": (_bad_empty, "empty"),
    "truncated_wav": (_bad_truncated_wav, "truncated"),
    "truncated_flac": (_bad_truncated_flac, "truncated"),
    "not_audio": (_bad_text, "not an audio file"),
    "header_only": (_bad_header_only, "no audio samples"),
    "header_only_stereo": (_bad_header_only_stereo, "no audio samples"),
    "one_sample": (_bad_one_sample, "too short"),
    "nan": (_bad_nan, "NaN/inf"),
    "inf": (_bad_inf, "NaN/inf"),
    "directory": (_bad_directory, "directory"),
    "flac_declares_2_32_frames": (lambda p: _flac_declaring(p, 2**32 - 1), "more than its"),
    "flac_declares_5_hours": (lambda p: _flac_declaring(p, 5 * 3600 * SR), "at most 4 h"),
    "flac_declares_3_hours": (lambda p: _flac_declaring(p, 3 * 3600 * SR), "truncated"),  # read in blocks
    "float_1e30": (_bad_float_huge, "sample 5000 (0.312 s) is 1e+30"),
    "dev_zero": (lambda p: Path("/dev/zero"), "not a regular file"),
    "fifo": (_bad_fifo, "not a regular file"),
}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_raises_audio_error_naming_the_file(tmp_path, case):
    make, words = BAD[case]
    path = make(tmp_path / "take.wav")
    for fn in (A.load_audio, A.features_for_file):
        with pytest.raises(AudioError) as info:
            fn(path)
        assert str(path) in str(info.value)
        assert info.value.path == str(path)
        assert words in info.value.reason


def test_bad_in_memory_input():
    x = tone(440, 0.5)
    x[10] = np.inf
    with pytest.raises(AudioError, match="<memory>.*NaN/inf"):
        A.compute_features(x)
    with pytest.raises(AudioError, match="clip.wav.*too short"):
        A.load_audio_array(np.zeros(1, np.float32), SR, source="clip.wav")
    with pytest.raises(AudioError, match="must be numbers"):
        A.load_audio_array(np.array(["a", "b"]), SR)
    with pytest.raises(ValueError, match="n_frames"):
        A.compute_features(tone(440, 0.5), n_frames=0)


def test_float_headroom_and_honest_flac_are_accepted(tmp_path):
    """Float samples a little past full scale are kept as they are; a FLAC whose header is honest reads whole."""
    sf.write(tmp_path / "hot.wav", 90 * tone(440, 0.5), SR, subtype="FLOAT")
    assert np.abs(A.load_audio(tmp_path / "hot.wav")).max() == pytest.approx(45, rel=1e-3)
    silence = tmp_path / "silence.flac"  # ~350 samples per byte: past the one-read ratio, read in blocks
    sf.write(silence, np.zeros(60 * SR, np.int16), SR, subtype="PCM_16")
    assert A.load_audio(silence).shape == (60 * SR,)
    assert A.load_audio(_flac_declaring(tmp_path / "noise", 2 * SR)).shape == (2 * SR,)


def test_stream_written_wav_with_placeholder_size_is_accepted(tmp_path):
    """WAVs piped from espeak-ng/sox/ffmpeg carry an unknown-length size; they are not truncated."""
    path = tmp_path / "streamed.wav"
    sf.write(path, tone(440, 0.5), SR, subtype="PCM_16")
    data = bytearray(path.read_bytes())
    i = data.index(b"data")
    data[4:8] = (0x7FFFF024).to_bytes(4, "little")
    data[i + 4 : i + 8] = (0x7FFFF000).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    assert A.load_audio(path).shape == (8000,)


# --------------------------------------------------------------------------- valid loading


def test_silent_audio_is_valid(tmp_path):
    path = tmp_path / "silence.wav"
    sf.write(path, np.zeros(SR, np.int16), SR, subtype="PCM_16")
    feats = A.features_for_file(path)
    assert feats.n_frames == 60
    for kind in ("mel", "energy", "mfcc", "raw"):
        assert np.isfinite(feats.as_array(kind)).all()
    np.testing.assert_allclose(feats.energy, np.log(A.ENERGY_FLOOR), rtol=1e-6)
    np.testing.assert_allclose(feats.mel, np.log(A.MEL_FLOOR), rtol=1e-6)
    assert not feats.raw.any()


@pytest.mark.parametrize("fmt,subtype", [("WAV", "PCM_16"), ("WAV", "FLOAT"), ("FLAC", "PCM_24"), ("OGG", "VORBIS")])
@pytest.mark.parametrize("sr", [8000, 22050, 44100, 48000])
def test_resampling_preserves_duration_and_pitch(tmp_path, fmt, sr, subtype):
    seconds = 1.37
    path = tmp_path / f"tone.{fmt.lower()}"
    sf.write(path, tone(1000, seconds, sr), sr, format=fmt, subtype=subtype)
    x = A.load_audio(path)
    assert x.dtype == np.float32 and x.ndim == 1
    assert abs(len(x) / SR - seconds) <= 1.0 / SR + 1.0 / sr
    spec = np.abs(np.fft.rfft(x[SR // 10 : -SR // 10]))
    peak_hz = np.argmax(spec) * SR / (len(x) - 2 * (SR // 10))
    assert abs(peak_hz - 1000) < 5


def test_mono_mixing(tmp_path):
    left = tone(440, 0.5)
    right = tone(660, 0.5, amp=0.25)
    path = tmp_path / "stereo.wav"
    sf.write(path, np.stack([left, right], axis=1), SR, subtype="FLOAT")
    mono = A.load_audio(path)
    np.testing.assert_allclose(mono, (left + right) / 2, atol=1e-7)

    six = np.stack([left] * 3 + [-left] * 3, axis=1)
    path6 = tmp_path / "six.wav"
    sf.write(path6, six, SR, subtype="FLOAT")
    np.testing.assert_allclose(A.load_audio(path6), 0.0, atol=1e-7)

    # in memory: (n, ch) and (ch, n) mean the same; int16 PCM is scaled to [-1, 1)
    stereo = np.stack([left, right], axis=1)
    np.testing.assert_allclose(A.load_audio_array(stereo, SR), A.load_audio_array(stereo.T, SR), atol=1e-7)
    pcm = (left * 32768).astype(np.int16)
    np.testing.assert_allclose(A.load_audio_array(pcm, SR), left, atol=1e-4)


# ------------------------------------------------------------------------- frame-count rule


def test_frame_rule_values():
    assert A.n_frames_for(16000, 16000) == 60
    assert A.n_frames_for(44100 * 10, 44100) == 600
    assert A.n_frames_for(133, 16000) == 0  # 0.5 frame rounds to even: too short, rejected on load
    assert A.n_frames_for(134, 16000) == 1
    assert A.n_frames_for(48000, 48000, fps=30) == 30


@pytest.mark.parametrize("sr", [8000, 16000, 22050, 44100, 48000])
def test_d_second_clip_gives_round_d_times_60_frames(sr):
    rng = np.random.default_rng(sr)
    # durations away from the half-frame boundaries (where a rounding tie is legitimately either way)
    ds = (rng.integers(1, 60 * 600, 500) + rng.uniform(-0.45, 0.45, 500)) / 60.0
    for d in ds:
        n = int(round(d * sr))
        assert A.n_frames_for(n, sr) == round(d * 60), (d, sr)


@pytest.mark.parametrize("sr", [8000, 22050, 44100, 48000])
def test_feature_frames_follow_the_rule_for_files(tmp_path, sr):
    for d in (0.05, 1.0, 2.345, 3.9917):
        path = tmp_path / f"{sr}_{d}.wav"
        sf.write(path, tone(300, d, sr), sr)
        feats = A.features_for_file(path)
        assert feats.n_frames == round(d * 60)
        assert abs(feats.duration - d) < 1.0 / sr
        for kind, dim in A.AUDIO_DIM.items():
            arr = feats.as_array(kind)
            assert arr.shape == (round(d * 60), dim) and arr.dtype == np.float32


# ------------------------------------------------------------------------------- alignment


@pytest.mark.parametrize("sr", [16000, 44100, 48000, 22050])
def test_click_lands_on_its_frame(tmp_path, sr):
    times = [0.25, 0.6931, 1.0 + 1 / 120 - 0.002, 1.9]
    path = tmp_path / "clicks.wav"
    sf.write(path, clicks(times, 2.5, sr), sr, subtype="FLOAT")
    feats = A.features_for_file(path)
    e = feats.energy[:, 0]
    for t in times:
        f = round(t * 60)
        lo, hi = max(0, f - 6), f + 7
        # frames are cut at their exact times, so the 2 ms click sits inside frame f's own chunk
        assert lo + int(np.argmax(e[lo:hi])) == f, t
        # the mel stream (wider 25 ms window) peaks within a frame of it
        m = feats.mel.mean(axis=1)
        assert abs(lo + int(np.argmax(m[lo:hi])) - f) <= 1, t


def test_audio_and_motion_of_one_take_line_up(tmp_path):
    from gesture_core.motion import Motion
    from gesture_core.skeleton import zeggs

    sr, d, t_click = 44100, 3.21, 2.0
    path = tmp_path / "take.wav"
    sf.write(path, clicks([t_click], d, sr), sr, subtype="FLOAT")
    skel = zeggs()
    frames = A.n_frames_for(int(round(d * sr)), sr)
    rot = np.zeros((frames, skel.n_joints, 4))
    rot[..., 0] = 1.0
    motion = Motion.from_root(skel, 60, np.zeros((frames, 3)), rot)
    feats = A.features_for_file(path, n_frames=motion.n_frames)
    assert feats.n_frames == motion.n_frames == round(d * 60)
    assert abs(motion.duration - d) <= 0.5 / 60
    assert int(np.argmax(feats.energy[:, 0])) == round(t_click * 60)


def test_n_frames_pads_with_silence_and_trims():
    x = tone(500, 1.0) * np.linspace(0, 1, SR, dtype=np.float32)
    full = A.compute_features(x)
    assert full.n_frames == 60
    longer = A.compute_features(x, n_frames=90)
    shorter = A.compute_features(x, n_frames=40)
    for kind in ("mel", "energy", "mfcc", "raw"):  # equal up to float32 rounding (the FFT's batch differs)
        np.testing.assert_allclose(longer.as_array(kind)[:60], full.as_array(kind), rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(shorter.as_array(kind), full.as_array(kind)[:40], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(longer.energy[62:], np.log(A.ENERGY_FLOOR))
    assert not longer.raw[62:].any()


def test_raw_chunk_is_centred_on_the_frame_time():
    x = (np.arange(SR, dtype=np.float32) + 1) / SR  # sample k holds (k + 1) / SR: nonzero, identifiable
    feats = A.compute_features(x)
    half = A.SAMPLES_PER_FRAME // 2
    padded = np.concatenate([np.zeros(half, np.float32), x, np.zeros(half + 1, np.float32)])
    for f in (0, 1, 2, 3, 30, 59):
        c = int(np.floor(f * SR / 60 + 0.5))
        assert abs(c - f * SR / 60) <= 1 / 3 + 1e-9
        row = feats.raw[f]
        assert row[half] == x[c]
        np.testing.assert_array_equal(row, padded[c : c + A.SAMPLES_PER_FRAME])


def test_features_resample_in_memory_like_files(tmp_path):
    x = clicks([0.4], 1.0, 48000)
    path = tmp_path / "c.wav"
    sf.write(path, x, 48000, subtype="FLOAT")
    a = A.compute_features(x, sr=48000)
    b = A.features_for_file(path)
    np.testing.assert_allclose(a.mel, b.mel, atol=1e-4)
    np.testing.assert_allclose(a.raw, b.raw, atol=1e-6)


# -------------------------------------------------------------------------------- features


@pytest.mark.parametrize("freq", [250.0, 1000.0, 3000.0, 6500.0])
def test_mel_of_pure_tone_peaks_in_its_band(freq):
    import librosa

    feats = A.compute_features(tone(freq, 0.5))
    centres = librosa.mel_frequencies(n_mels=A.N_MELS + 2, fmin=0.0, fmax=SR / 2)[1:-1]
    expect = int(np.argmin(np.abs(centres - freq)))
    got = np.argmax(feats.mel[5:-5], axis=1)
    assert np.all(np.abs(got - expect) <= 1), (freq, expect, np.unique(got))


def test_mel_matches_librosa_on_single_frames():
    """The vectorised fractional-hop STFT equals librosa's melspectrogram of the same 512-sample frame."""
    import librosa

    x = tone(700, 1.0) + 0.05 * np.random.default_rng(3).standard_normal(SR).astype(np.float32)
    feats = A.compute_features(x)
    for f in (7, 31, 50):
        c = int(np.floor(f * SR / 60 + 0.5))
        seg = x[c - A.N_FFT // 2 : c + A.N_FFT // 2]
        ref = librosa.feature.melspectrogram(
            y=seg,
            sr=SR,
            n_fft=A.N_FFT,
            hop_length=A.N_FFT,
            win_length=A.WIN_LENGTH,
            window="hann",
            center=False,
            power=2.0,
            n_mels=A.N_MELS,
        )[:, 0]
        np.testing.assert_allclose(feats.mel[f], np.log(np.maximum(ref, A.MEL_FLOOR)), atol=2e-3)


def test_energy_mfcc_and_layout():
    x = tone(440, 1.0, amp=0.5)
    feats = A.compute_features(x)
    # RMS of a full-scale-0.5 sine is 0.5 / sqrt(2), away from the zero-padded ends
    np.testing.assert_allclose(feats.energy[2:-2, 0], np.log(0.5 / np.sqrt(2)), atol=0.02)
    # c0 of an orthonormal DCT-II is the sum over bands / sqrt(n_mels)
    np.testing.assert_allclose(feats.mfcc[:, 0], feats.mel.sum(axis=1) / np.sqrt(A.N_MELS), rtol=1e-4, atol=1e-3)
    me = feats.as_array("mel_energy")
    assert me.shape == (60, 81)
    np.testing.assert_array_equal(me[:, 0], feats.energy[:, 0])
    np.testing.assert_array_equal(me[:, 1:], feats.mel)
    assert set(feats.as_dict()) == {"mel", "energy", "raw"}
    part = feats.slice(10, 25)
    assert part.n_frames == 15 and abs(part.duration - 0.25) < 1e-9
    with pytest.raises(ConfigError, match="wav2vec"):
        feats.as_array("wav2vec")


def test_real_speech_from_espeak(tmp_path):
    if shutil.which("espeak-ng") is None:
        pytest.skip("espeak-ng is not installed")
    speech = tmp_path / "speech.wav"
    subprocess.run(
        ["espeak-ng", "-w", str(speech), "Hello, this is a short test of the gesture audio features."],
        check=True,
        capture_output=True,
        timeout=30,
    )
    wav, sr = sf.read(speech, dtype="float32")
    pad = int(0.6 * sr)
    padded = tmp_path / "padded.wav"
    sf.write(padded, np.concatenate([np.zeros(pad, np.float32), wav, np.zeros(pad, np.float32)]), sr)
    feats = A.features_for_file(padded)
    assert feats.n_frames == A.n_frames_for(len(wav) + 2 * pad, sr)
    for kind in A.AUDIO_DIM:
        assert np.isfinite(feats.as_array(kind)).all()
    e = feats.energy[:, 0]
    lead = int(0.6 * 60) - 2
    silence = np.concatenate([e[:lead], e[-lead:]])
    voiced = e[lead + 4 : -(lead + 4)]
    assert voiced.mean() > silence.max() + 3.0  # > 20x louder in RMS
    assert np.percentile(voiced, 75) > np.log(0.01)
    assert feats.mel[lead + 4 : -(lead + 4)].mean() > feats.mel[:lead].mean() + 5.0


# ------------------------------------------------------------------------------------------- fbank


def test_fbank_window_is_the_whole_clip_fbank_cut_on_its_grid():
    """A window's fbank equals the rows of the whole clip's fbank where the grids meet (every 3 motion frames =
    5 fbank rows), has one row count per window length whatever its start, and reads silence outside the clip:
    so training windows (cut from a take) and generation windows (cut from a clip) feed the AST the same rows."""
    rng = np.random.default_rng(0)
    wave = (0.1 * rng.standard_normal(3 * A.SAMPLE_RATE)).astype(np.float32)
    whole = A.kaldi_fbank(wave)
    win = A.fbank_window(wave, 30, 90)  # frames 30..89 = samples 8000..24000: rows 50.. of the whole clip
    assert win.shape == (A.fbank_length(60), A.FBANK_BINS) == (100, 128)
    np.testing.assert_allclose(win, whole[50:150], atol=1e-5)
    assert {A.fbank_window(wave, a, a + 97).shape[0] for a in range(-40, 60)} == {A.fbank_length(97)}
    silent = A.kaldi_fbank(np.zeros(400, np.float32))[0]
    before = A.fbank_window(wave, -60, 0)  # a second before the clip: silence, except the frames that reach into it
    np.testing.assert_allclose(before[:-2], np.broadcast_to(silent, before[:-2].shape))
    assert not np.allclose(before[-1], silent)


def test_window_features_past_the_end_hear_the_silence_that_padding_uses():
    """Frames whose analysis window lies wholly past the waveform read exactly silence(kind), the value the dataset
    and generation pad with, and frames inside it match the whole clip's features."""
    from gesture_core.audio import compute_features, silence, window_features

    wave = (0.2 * np.sin(2 * np.pi * 220 * np.arange(16000) / 16000)).astype(np.float32)
    full = compute_features(wave)
    out = window_features(wave, full.n_frames - 20, full.n_frames + 20, ("mel", "energy"))
    for kind in ("mel", "energy"):
        arr = out[kind]
        assert arr.shape[0] == 40
        np.testing.assert_allclose(arr[:15], full.as_array(kind)[-20:-5], atol=1e-4)
        np.testing.assert_array_equal(arr[-10:], np.broadcast_to(silence(kind, arr.shape[1]), (10, arr.shape[1])))


def test_mel_filters_and_window_are_librosa_and_scipy_ones():
    """The filterbank and Hann window built here (no librosa or scipy.signal import on the generation path) are the
    ones the bundled model was trained with: librosa.filters.mel's Slaney filters and scipy's periodic Hann."""
    import librosa
    import scipy.signal

    want = librosa.filters.mel(sr=SR, n_fft=A.N_FFT, n_mels=A.N_MELS).T.astype(np.float32)
    np.testing.assert_allclose(A.mel_filterbank(), want, rtol=1e-6, atol=1e-9)
    other = librosa.filters.mel(sr=22050, n_fft=1024, n_mels=40).T.astype(np.float32)
    np.testing.assert_allclose(A.mel_filterbank(22050, 1024, 40), other, rtol=1e-6, atol=1e-9)
    for n in (A.WIN_LENGTH, 7, 512):
        np.testing.assert_array_equal(A.periodic_hann(n), scipy.signal.get_window("hann", n, fftbins=True).astype(np.float32))


@pytest.mark.parametrize("sr", [8000, 11025, 22050, 44100, 48000])
def test_resampling_is_librosa_soxr_hq_sample_for_sample(sr):
    """soxr called directly gives librosa.resample's soxr_hq output, same length (ceil of len x ratio) and values."""
    import librosa

    rng = np.random.default_rng(sr)
    for n in (sr * 2 + 7, 1, 333):
        wave = (0.1 * rng.standard_normal(n)).astype(np.float32)
        want = np.asarray(librosa.resample(wave, orig_sr=sr, target_sr=SR, res_type=A.RES_TYPE), np.float32)
        got = A._resample(wave, sr, SR)
        assert got.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_allclose(got, want, atol=1e-7)
