"""The synthetic corpus: ZeroEGGS layout, frame rule, determinism, style separation, beat timing, held-out split."""

from __future__ import annotations

import csv
import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("librosa")
if shutil.which("espeak-ng") is None:
    pytest.skip("espeak-ng is not installed", allow_module_level=True)

import soundfile as sf  # noqa: E402

from gesture_core.bvh import read_bvh  # noqa: E402
from gesture_core.errors import ConfigError  # noqa: E402
from gesture_core.skeleton import ZEGGS_JOINTS  # noqa: E402
from training import synth  # noqa: E402

TIMECODE = re.compile(r"^\d{2}:\d{2}:\d{2}:\d{2}$")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    results = synth.build_corpus(out, minutes=1.0, seed=5, styles=["Speech", "Still"], take_seconds=(9, 12))
    rows = list(csv.DictReader(open(out / "info.csv", newline="")))
    return out, rows, results


def _hand_kinematics(bvh_path: Path):
    m = read_bvh(bvh_path)
    _, wp = m.world()
    names = m.skeleton.names
    hands = [names.index("RightHand"), names.index("LeftHand")]
    speed = sum(np.linalg.norm(np.gradient(wp[:, j], axis=0), axis=1) * m.fps for j in hands)
    return m, speed, wp[:, hands, 1].mean()


def test_layout_matches_zeggs(corpus):
    out, rows, _ = corpus
    with open(out / "info.csv", newline="") as fh:
        assert tuple(next(csv.reader(fh))) == synth.INFO_COLUMNS
    assert len(rows) >= 4
    for r in rows:
        stem = r["audio_filename"][:-4]
        assert re.fullmatch(r"\d{3}_(Speech|Still)_\d+", stem), stem
        assert r["anim_bvh"] == stem + ".bvh" and r["style"] == stem.split("_")[1]
        assert (out / "clean" / r["audio_filename"]).is_file() and (out / "clean" / r["anim_bvh"]).is_file()
        assert r["validation"] in ("TRUE", "FALSE")
        for col in ("audio_start_time", "audio_end_time", "audio_duration", "anim_duration", "acting_end_time"):
            assert TIMECODE.match(r[col]), (col, r[col])
        assert int(r["audio_duration"].split(":")[3]) < synth.AUDIO_TC_FPS
    assert [int(r["audio_filename"][:3]) for r in rows] == list(range(1, len(rows) + 1))
    assert "synthetic" in (out / "README.txt").read_text().lower()


def test_header_equals_published_info_csv(zeggs_dir):
    with open(zeggs_dir / "info.csv", newline="") as fh:
        assert tuple(next(csv.reader(fh))) == synth.INFO_COLUMNS


def test_wav_and_bvh_follow_frame_rule(corpus):
    out, rows, _ = corpus
    for r in rows:
        info = sf.info(str(out / "clean" / r["audio_filename"]))
        assert info.channels == 1 and info.samplerate in (16000, 48000)
        secs = info.frames / info.samplerate
        assert 9 - 2 <= secs <= 12 + 1
        m = read_bvh(out / "clean" / r["anim_bvh"])
        assert m.fps == pytest.approx(60.0)
        assert m.n_frames == round(secs * 60)
        assert tuple(m.skeleton.names) == ZEGGS_JOINTS
        hh, mm, ss, ff = (int(x) for x in r["anim_duration"].split(":"))
        assert ((hh * 60 + mm) * 60 + ss) * 60 + ff == m.n_frames
        assert np.allclose(np.linalg.norm(m.rotations, axis=-1), 1.0, atol=1e-4)


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_deterministic_for_a_seed(tmp_path):
    kw = dict(minutes=0.1, styles=["Angry"], take_seconds=(4, 5), workers=1)
    digests = []
    for name, seed in (("a", 11), ("b", 11), ("c", 12)):
        synth.build_corpus(tmp_path / name, seed=seed, **kw)
        digests.append(_digest(tmp_path / name))
    assert digests[0] == digests[1]
    assert digests[2] != digests[0]


def test_styles_differ_and_are_stable(corpus):
    out, rows, _ = corpus
    stats = {"Speech": [], "Still": []}
    for r in rows:
        _, speed, wrist_y = _hand_kinematics(out / "clean" / r["anim_bvh"])
        stats[r["style"]].append((speed.mean(), wrist_y))
    sp, st = np.array(stats["Speech"]), np.array(stats["Still"])
    assert len(sp) >= 2 and len(st) >= 2
    # Speech (oration) moves hands much faster and higher than Still, take after take
    assert sp[:, 0].min() > 3 * st[:, 0].max()
    assert sp[:, 1].min() > st[:, 1].max() + 5.0
    # ...and a style is stable across takes: spread well below the gap between styles
    assert sp[:, 0].std() < 0.35 * sp[:, 0].mean()
    assert sp[:, 1].std() < 0.4 * (sp[:, 1].mean() - st[:, 1].mean())


def test_hand_speed_peaks_lead_audio_onsets(corpus):
    """Cross-correlate beat-scale hand speed with the onset envelope: motion must come 2-9 frames early."""
    import librosa
    from scipy.ndimage import gaussian_filter1d

    out, rows, _ = corpus
    lags = np.arange(-30, 31)
    curves = []
    for r in rows:
        if r["style"] != "Speech":
            continue
        wave, sr = sf.read(str(out / "clean" / r["audio_filename"]), dtype="float32")
        m, speed, _ = _hand_kinematics(out / "clean" / r["anim_bvh"])
        env = librosa.onset.onset_strength(y=wave, sr=sr, hop_length=200, n_fft=512, n_mels=40)
        env = np.interp(np.arange(m.n_frames) / 60, np.arange(len(env)) * 200 / sr, env)
        a = speed - gaussian_filter1d(speed, 15)  # keep beat-scale changes, drop phrase-scale rises
        b = env - gaussian_filter1d(env, 15)
        a, b = (a - a.mean()) / a.std(), (b - b.mean()) / b.std()
        n = len(a)
        # lag L < 0: the motion at frame f - |L| matches the audio at frame f (motion leads)
        curves.append([np.mean(a[max(0, -L) : n - max(0, L)] * b[max(0, L) : n - max(0, -L)]) for L in -lags])
    lag = lags[int(np.argmax(np.mean(curves, axis=0)))]
    assert -9 <= lag <= -2, lag


def test_validation_takes_use_held_out_sentences(corpus):
    out, rows, results = corpus
    train_pool, val_pool = synth.load_sentences()
    assert not set(train_pool) & set(val_pool)
    val = [res for res in results if res["row"]["validation"] == "TRUE"]
    train = [res for res in results if res["row"]["validation"] == "FALSE"]
    assert val and train
    for res in val:
        assert set(res["speech"]["sentences"]) <= set(val_pool)
    for res in train:
        assert set(res["speech"]["sentences"]) <= set(train_pool)
    # every style with several takes holds its last one out, like the published split
    for style in ("Speech", "Still"):
        flags = [r["validation"] for r in rows if r["style"] == style]
        if len(flags) >= 2:
            assert flags[-1] == "TRUE" and "FALSE" in flags


def test_motion_is_smooth(corpus):
    out, rows, _ = corpus
    for r in rows:
        m, speed, _ = _hand_kinematics(out / "clean" / r["anim_bvh"])
        assert speed.max() < 2 * 300.0  # two hands, cm/s: no pops
        jump = np.abs(np.diff(m.rotations, axis=0)).max()
        assert jump < 0.1


def test_motion_ranges_file_matches_stats(zeggs_dir, tmp_path):
    derived = synth.derive_motion_ranges(zeggs_dir / "stats.npz", tmp_path / "r.json")
    shipped = json.loads(synth.RANGES.read_text())
    assert shipped["joints"] == json.loads(json.dumps(derived["joints"]))
    assert shipped["joints"]["RightHand"]["rot_std_rad"] > 10 * shipped["joints"]["RightHandIndex4"]["rot_std_rad"]


def test_rejects_bad_arguments(tmp_path):
    with pytest.raises(ConfigError, match="unknown style"):
        synth.build_corpus(tmp_path, minutes=0.1, seed=0, styles=["Bogus"])
    with pytest.raises(ConfigError):
        synth.build_corpus(tmp_path, minutes=0.1, seed=0, styles=["Neutral"], take_seconds=(5, 2))


def test_plan_holds_out_the_last_fifth_of_each_style():
    jobs = synth.plan_corpus("unused", 40.0, 7, list(synth.STYLES), 10.0, 40.0)
    for style in synth.STYLES:
        flags = [j.validation for j in jobs if j.style == style]
        assert len(flags) >= 8 and sum(flags) == 2  # 40 minutes: 8-9 takes per style, a fifth of them held out
        assert flags[-2:] == [True, True]  # the last ones, as the published split holds out the last
