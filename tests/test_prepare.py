"""training.prepare_zeggs on a small fake corpus in the exact published ZeroEGGS layout."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

INFO_COLUMNS = [
    "audio_filename", "audio_start_time", "audio_end_time", "audio_duration", "audio_clap_time", "anim_fbx_file",
    "anim_start_time", "anim_end_time", "anim_duration", "anim_clap_time", "style", "capture_session",
    "acting_start_time", "acting_end_time", "anim_bvh", "validation",
]

FAKE_TAKES = [  # (name, style, validation, seconds)
    ("001_Neutral_0", "Neutral", False, 4.0),
    ("002_Neutral_1", "Neutral", True, 3.0),
    ("003_Happy_0", "Happy", False, 5.0),
    ("004_Sad_0", "Sad", False, 3.5),
]


def fake_motion(n_frames: int, seed: int, skeleton=None):
    """A plausible take on the ZeroEGGS skeleton: mean pose, arms and spine swaying, slowly turning root."""
    from gesture_core.motion import Motion
    from gesture_core.rotations import axis_angle_to_quat, quat_mul
    from gesture_core.skeleton import zeggs, zeggs_mean_pose

    skel = skeleton or zeggs()
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 60.0
    rot = np.repeat(zeggs_mean_pose()[None], n_frames, axis=0)
    for j, name in enumerate(skel.names):
        if any(k in name for k in ("Arm", "Spine", "Neck", "Head", "Hand")) and j < len(rot[0]):
            amp = rng.uniform(0.05, 0.3)
            freq = rng.uniform(0.3, 2.0)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            aa = (amp * np.sin(2 * np.pi * freq * t + rng.uniform(0, 6)))[:, None] * axis
            rot[:, j] = quat_mul(rot[:, j], axis_angle_to_quat(aa))
    yaw = 0.4 + 0.1 * np.sin(t)  # facing off +Z so normalize_facing has work to do
    root_q = axis_angle_to_quat(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], -1))
    rot[:, 0] = quat_mul(root_q, rot[:, 0])
    root = np.stack([10 + 2 * np.sin(t), np.full_like(t, skel.offsets[0, 1] or 95.0), -5 + np.cos(t)], -1)
    return Motion.from_root(skel, 60.0, root, rot)


def write_take(clean: Path, name: str, seconds: float, seed: int, audio_seconds: float | None = None, skeleton=None):
    import soundfile as sf

    from gesture_core.bvh import write_bvh

    n = int(round(seconds * 60))
    write_bvh(fake_motion(n, seed, skeleton), clean / f"{name}.bvh")
    sr = 16000
    a_s = seconds if audio_seconds is None else audio_seconds
    ts = np.arange(int(round(a_s * sr))) / sr
    rng = np.random.default_rng(seed)
    wave = 0.2 * np.sin(2 * np.pi * 180 * ts) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * ts)) + 0.01 * rng.normal(size=ts.size)
    sf.write(clean / f"{name}.wav", wave.astype(np.float32), sr)


def write_info(root: Path, takes, mirror_rows: bool = True) -> None:
    """info.csv with the published columns; like the release, each take also gets its _mirror row."""
    with (root / "info.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=INFO_COLUMNS)
        w.writeheader()
        rows = [(name, style, val, "") for name, style, val, _ in takes]
        if mirror_rows:
            rows += [(name, style, val, "_mirror") for name, style, val, _ in takes]
        for name, style, val, suffix in rows:
            row = dict.fromkeys(INFO_COLUMNS, "")
            row.update(audio_filename=f"{name}.wav", anim_bvh=f"{name}{suffix}.bvh", style=style,
                       validation="TRUE" if val else "FALSE", capture_session="1",
                       anim_fbx_file=f"20210604_{name}_01.fbx", audio_start_time="09:28:00:01")
            w.writerow(row)


def make_fake_dataset(root: Path, takes=FAKE_TAKES) -> Path:
    """DATA/info.csv + DATA/clean/NNN_Style_K.{bvh,wav}: the layout of the ZeroEGGS release."""
    clean = root / "clean"
    clean.mkdir(parents=True, exist_ok=True)
    for i, (name, _style, _val, secs) in enumerate(takes):
        write_take(clean, name, secs, seed=i)
    write_info(root, takes)
    return root


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path_factory.mktemp("zeggs_src"))
    out = tmp_path_factory.mktemp("prep") / "prepared"
    index = prepare(src, out, log=lambda *a: None)
    return src, out, index


def test_layout_and_index(prepared):
    src, out, index = prepared
    for f in ("motion.npy", "mel.npy", "energy.npy", "raw.npy", "stats.npz", "audio_stats.npz", "index.json"):
        assert (out / f).is_file(), f
    assert json.loads((out / "index.json").read_text()) == index
    assert not list(out.parent.glob(".prepared.tmp-*"))  # temporary folder renamed away
    motion = np.load(out / "motion.npy", mmap_mode="r")
    assert motion.shape == (index["n_frames"], 1131) and motion.dtype == np.float32
    mel = np.load(out / "mel.npy", mmap_mode="r")
    assert mel.shape == (index["n_audio_frames"], 80)
    assert np.load(out / "energy.npy").shape[1] == 1 and np.load(out / "raw.npy").shape[1] == 267
    assert index["labels"][index["takes"][0]["label"]] == index["takes"][0]["style"]


def test_mirror_doubles_takes_and_keeps_style(prepared):
    _, out, index = prepared
    takes = index["takes"]
    assert len(takes) == 2 * len(FAKE_TAKES)
    by_name = {t["name"]: t for t in takes}
    motion = np.load(out / "motion.npy", mmap_mode="r")
    for name, style, _, secs in FAKE_TAKES:
        a, b = by_name[name], by_name[name + "_mirror"]
        assert not a["mirrored"] and b["mirrored"]
        assert a["style"] == b["style"] == style and a["split"] == b["split"]
        assert a["end"] - a["start"] == b["end"] - b["start"] == int(round(secs * 60))
        assert (a["audio_start"], a["audio_end"]) == (b["audio_start"], b["audio_end"])  # audio shared
        assert not np.allclose(motion[a["start"] : a["end"]], motion[b["start"] : b["end"]])
    # takes tile the motion array without gaps
    spans = sorted((t["start"], t["end"]) for t in takes)
    assert spans[0][0] == 0 and spans[-1][1] == index["n_frames"]
    assert all(x[1] == y[0] for x, y in zip(spans, spans[1:]))


def test_split_style_ranges_and_stats(prepared):
    from gesture_core.features import FeatureStats

    _, out, index = prepared
    valid = {t["name"] for t in index["takes"] if t["split"] == "valid"}
    assert valid == {"002_Neutral_1", "002_Neutral_1_mirror"}
    assert sorted(index["style_ranges"]["train"]) == ["Happy", "Neutral", "Sad"]
    assert len(index["style_ranges"]["train"]["Neutral"]) == 2 and len(index["style_ranges"]["valid"]["Neutral"]) == 2
    with np.load(out / "stats.npz", allow_pickle=False) as z:
        mean, std = z["mean"], z["std"]
    assert mean.shape == (1131,) and std.shape == (1131,) and np.all(std > 0)
    motion = np.load(out / "motion.npy")
    train = [motion[t["start"] : t["end"]] for t in index["takes"] if t["split"] == "train"]
    ref = FeatureStats.compute(train)
    np.testing.assert_allclose(mean, ref.mean, rtol=1e-5, atol=1e-5)
    assert sum(t["mirrored"] for t in index["takes"] if t["split"] == "train") == 3  # mirrored takes counted


def test_facing_normalised(prepared):
    from gesture_core.features import features_to_motion, sequence_facing
    from gesture_core.skeleton import zeggs

    _, out, index = prepared
    t = index["takes"][0]
    feats = np.load(out / "motion.npy", mmap_mode="r")[t["start"] : t["end"]]
    m = features_to_motion(np.asarray(feats), zeggs())
    assert abs(sequence_facing(m)) < 0.2  # faces +Z (the raw take faced ~0.4 rad off)


def _expect_error(tmp_path, match, mutate):
    from gesture_core.errors import DatasetError
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path / "src", FAKE_TAKES[:2])
    mutate(src)
    with pytest.raises(DatasetError, match=match):
        prepare(src, tmp_path / "out", log=lambda *a: None)
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.tmp-*"))


def test_error_missing_file(tmp_path):
    _expect_error(tmp_path, r"002_Neutral_1\.wav.*missing", lambda s: (s / "clean" / "002_Neutral_1.wav").unlink())


def test_error_unmatched_file(tmp_path):
    def add(s):
        write_take(s / "clean", "009_Happy_3", 2.0, seed=9)

    _expect_error(tmp_path, r"009_Happy_3\.(bvh|wav).*not listed", add)


def test_error_unknown_style(tmp_path):
    def bad(s):
        write_info(s, [("001_Neutral_0", "Neutral", False, 4.0), ("002_Neutral_1", "Grumpy", True, 3.0)])

    _expect_error(tmp_path, r"info\.csv.*unknown style 'Grumpy'", bad)


def test_error_empty_corpus(tmp_path):
    def empty(s):
        write_info(s, [])
        for p in (s / "clean").iterdir():
            p.unlink()

    _expect_error(tmp_path, r"info\.csv.*empty", empty)


def test_error_length_mismatch(tmp_path):
    _expect_error(tmp_path, r"002_Neutral_1\.wav.*differ by 1\.50 s",
                  lambda s: write_take(s / "clean", "002_Neutral_1", 3.0, seed=1, audio_seconds=4.5))


def test_small_mismatch_trimmed(tmp_path):
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path / "src", FAKE_TAKES[:2])
    write_take(src / "clean", "001_Neutral_0", 4.0, seed=0, audio_seconds=4.1)
    index = prepare(src, tmp_path / "out", log=lambda *a: None)
    t = next(t for t in index["takes"] if t["name"] == "001_Neutral_0")
    assert t["end"] - t["start"] == 240 and t["audio_end"] - t["audio_start"] == 240


def test_error_wrong_topology(tmp_path):
    from gesture_core.skeleton import Skeleton, zeggs

    z = zeggs()
    keep = [j for j, n in enumerate(z.names) if "RightHandPinky" not in n]
    remap = {old: new for new, old in enumerate(keep)}
    small = Skeleton([z.names[j] for j in keep], [remap[z.parents[j]] if z.parents[j] >= 0 else -1 for j in keep],
                     z.offsets[keep])

    def bad(s):
        from gesture_core.bvh import write_bvh

        m = fake_motion(180, 1)
        from gesture_core.motion import Motion

        write_bvh(Motion(small, 60.0, m.positions[:, keep], m.rotations[:, keep]), s / "clean" / "002_Neutral_1.bvh")

    _expect_error(tmp_path, r"002_Neutral_1\.bvh.*missing joints \[.*RightHandPinky", bad)


def test_cli_reports_error(tmp_path, capsys):
    from training.prepare_zeggs import main

    assert main(["--src", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_root_joint_is_recorded_and_selectable(prepared, tmp_path):
    """The features' root joint is written to index.json (default Hips); --root-joint Spine2 gives ZeroEGGS's own
    features: the same motion (world positions agree), other root channels. An unknown joint is named."""
    from gesture_core.errors import ConfigError
    from gesture_core.features import ZEGGS_ROOT_JOINT, features_to_motion, motion_to_features
    from gesture_core.skeleton import zeggs
    from training.prepare_zeggs import main, prepare

    src, out, index = prepared
    assert index["root_joint"] == "Hips"
    assert main(["--src", str(src), "--out", str(tmp_path / "z"), "--root-joint", ZEGGS_ROOT_JOINT]) == 0
    other = json.loads((tmp_path / "z" / "index.json").read_text())
    assert other["root_joint"] == ZEGGS_ROOT_JOINT
    take = next(t for t in index["takes"] if not t["mirrored"])
    a = np.load(out / "motion.npy")[take["start"] : take["end"]]
    b = np.load(tmp_path / "z" / "motion.npy")[take["start"] : take["end"]]
    assert np.abs(a[:, :6] - b[:, :6]).max() > 0.1
    assert np.abs(motion_to_features(features_to_motion(b, zeggs(), root_joint=ZEGGS_ROOT_JOINT)) - a).max() < 2e-3  # the same motion
    with pytest.raises(ConfigError, match="Pelvis"):
        prepare(src, tmp_path / "bad", root_joint="Pelvis", log=lambda *a: None)
