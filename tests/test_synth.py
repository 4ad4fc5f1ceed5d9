"""The synthetic corpus: ZeroEGGS layout, frame rule, determinism, style separation, beat timing, held-out split,
and when the hands move (strokes in speech, holds in short pauses, rest in long silences) with its report."""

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
    assert synth.main(["--report", str(tmp_path / "no_corpus")]) == 2


def test_plan_holds_out_the_last_fifth_of_each_style():
    jobs = synth.plan_corpus("unused", 40.0, 7, list(synth.STYLES), 10.0, 40.0)
    for style in synth.STYLES:
        flags = [j.validation for j in jobs if j.style == style]
        assert len(flags) >= 8 and sum(flags) == 2  # 40 minutes: 8-9 takes per style, a fifth of them held out
        assert flags[-2:] == [True, True]  # the last ones, as the published split holds out the last


# -- when the hands move: strokes in speech, holds in short pauses, rest in long silences


@pytest.fixture(scope="module")
def silent_corpus(tmp_path_factory):
    """Two takes that are sure to hold a long silence (every eligible take draws one)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(synth, "SILENCE_TAKES", 1.0)
    out = tmp_path_factory.mktemp("silent")
    try:
        results = synth.build_corpus(out, minutes=0.6, seed=3, styles=["Neutral", "Angry"], take_seconds=(18, 22))
    finally:
        mp.undo()
    return out, results


def test_long_silences_leave_the_hands_at_rest(silent_corpus):
    out, results = silent_corpus
    assert len(results) >= 2
    for res in results:
        silences = res["speech"]["silences"]
        assert silences and all(2.0 <= s <= 10.0 for s in silences)
        stem = res["row"]["anim_bvh"][:-4]
        p = synth.hand_speed_profile(out / "clean" / f"{stem}.bvh", out / "clean" / f"{stem}.wav")
        assert p["long_s"] >= 1.5
        assert p["long"] < 0.3 * p["speech"], p
        long = p["mask"] == 2
        a = int(np.argmax(long))
        b = a + int(np.argmin(long[a:]))  # the first long pause: frames [a, b)
        # the silence is near-silent audio (room tone, quiet breaths), not speech the analysis missed
        wave, _ = sf.read(str(out / "clean" / f"{stem}.wav"), dtype="float32")
        inside = wave[int((a + 30) / 60 * 16000) : int((b - 30) / 60 * 16000)]
        assert np.sqrt(np.mean(inside**2)) < 0.03 * np.sqrt(np.mean(wave**2))
        # ...the hands are still once retracted, and move again as the next phrase starts
        still = p["speed"][a + (b - a) // 3 : b - 30]
        assert still.max() < 5.0
        assert p["speed"][b : b + 40].max() > 5 * still.mean()


def test_long_silences_are_deterministic(tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "SILENCE_TAKES", 1.0)
    train, _ = synth.load_sentences()
    (w1, i1), (w2, i2) = (synth.synth_speech(np.random.default_rng(4), train, 20, 24, str(tmp_path)) for _ in range(2))
    assert i1 == i2 and i1["silences"] and np.array_equal(w1, w2)


def test_short_pauses_are_held(corpus):
    out, _, _ = corpus
    table = synth.corpus_report(out)
    sp = table["Speech"]
    assert sp["short_s"] > 2.0  # the takes do pause between sentences
    assert sp["short"] < 0.25 * sp["speech"], sp


def test_readme_reports_hand_speed_per_style(silent_corpus, capsys):
    out, _ = silent_corpus
    readme = (out / "README.txt").read_text()
    assert "long pause cm/s" in readme and "| Neutral |" in readme and "| Angry |" in readme
    assert synth.main(["--report", str(out)]) == 0
    printed = capsys.readouterr().out
    # the report of the written files matches the one measured while generating (BVH text rounds a little)
    row = lambda text: next(line for line in text.splitlines() if line.startswith("| Angry |"))  # noqa: E731
    a, b = (np.array([float(x) for x in row(t).split("|")[3:6]]) for t in (readme, printed))
    assert np.allclose(a, b, rtol=0.02, atol=0.15), (a, b)


def test_strokes_end_just_before_acoustic_peaks():
    """One handmade phrase with two stressed syllables: the strokes end 20-120 ms before their acoustic peaks, are
    the fastest motion, and the hands are at rest before the preparation and after the retraction."""
    from dataclasses import replace

    from gesture_core.motion import Motion
    from gesture_core.rhythm import HAND_JOINTS, kinematic_beats

    peaks = np.array([1.56, 2.46])
    ac = synth.Acoustics(
        onsets=peaks - 0.06, onset_strength=np.ones(2), peaks=peaks, stress=np.zeros(0),
        stress_strength=np.zeros(0), phrases=[(1.3, 3.0)],
    )  # fmt: skip
    rig = synth.Rig()
    names = list(rig.skel.names)
    style = replace(synth.STYLES["Neutral"], beat_prob=1.0)
    t = np.arange(6 * 60) / 60
    hits = 0
    for seed in range(5):
        rot, root, facts = synth.synth_gesture(rig, style, ac, len(t), np.random.default_rng(seed))
        assert facts["beats"] == 2
        motion = Motion.from_root(rig.skel, 60, root, rot)
        speed = synth.hand_speed(motion)
        beats = kinematic_beats(motion.world()[1], [names.index(j) for j in HAND_JOINTS])
        hits += sum(np.any((beats >= pk - 0.12) & (beats <= pk - 0.02)) for pk in peaks)
        assert speed[(t > 0.3) & (t < 0.9)].max() < 3.5  # preparation starts 0.2-0.3 s before the phrase
        assert speed[t > 4.6].max() < 3.5  # back at rest ~1 s after the phrase
        assert speed[(t > 1.2) & (t < 2.5)].max() > 2 * speed[(t > 3.0) & (t < 4.6)].max()  # strokes beat retraction
    assert hits >= 8, hits  # of 10 strokes (the stroke-end detector misses the odd one)


def test_hand_speed_profile_of_a_handmade_take(tmp_path):
    """Speech 1-3 s, 3.8-5.8 s and 8.8-10 s: the wrists translate at 30 cm/s in speech, 6 in the short pause and
    1.5 in the long one (the mask is widened 0.15 s, plus half of a frame's 17 ms RMS chunk), 50 in the lead-in and tail."""
    from gesture_core.bvh import write_bvh
    from gesture_core.motion import Motion
    from gesture_core.skeleton import zeggs, zeggs_mean_pose

    sr, fps, n = 16000, 60, 636
    rng = np.random.default_rng(0)
    wave = 1e-4 * rng.standard_normal(n * sr // fps)
    for a, b in ((1.0, 3.0), (3.8, 5.8), (8.8, 10.0)):
        wave[int(a * sr) : int(b * sr)] = 0.3 * rng.standard_normal(int(b * sr) - int(a * sr))
    sf.write(tmp_path / "t.wav", wave.astype(np.float32), sr, subtype="PCM_16")
    t = np.arange(n) / fps
    w = 0.16
    v = np.full(n, 50.0)
    v[(t >= 1.0 - w) & (t < 10.0 + w)] = 30.0
    v[(t >= 3.0 + w) & (t < 3.8 - w)] = 6.0
    v[(t >= 5.8 + w) & (t < 8.8 - w)] = 1.5
    root = np.zeros((n, 3))
    root[:, 0] = np.cumsum(v) / fps
    root[:, 1] = 100.0
    skel = zeggs()
    rot = np.broadcast_to(zeggs_mean_pose(), (n, skel.n_joints, 4)).copy()
    write_bvh(Motion.from_root(skel, fps, root, rot), tmp_path / "t.bvh")
    p = synth.hand_speed_profile(tmp_path / "t.bvh", tmp_path / "t.wav")
    assert p["short_s"] == pytest.approx(0.45, abs=0.05) and p["long_s"] == pytest.approx(2.65, abs=0.05)
    assert p["speech"] == pytest.approx(30.0, rel=0.03)
    assert p["short"] == pytest.approx(6.0, abs=1.5) and p["long"] == pytest.approx(1.5, abs=0.5)
    assert p["mask"][int(0.5 * fps)] == -1 and p["mask"][-10] == -1  # lead-in and tail are not pauses
