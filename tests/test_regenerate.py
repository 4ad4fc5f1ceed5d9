"""Regenerating part of a take: the frames outside kept exactly, the joins continuous, bad ranges refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from test_checkpoint import make_tiny
from test_generate import gesture_motion, speech_like

from gesture_core.bvh import read_bvh, write_bvh
from gesture_core.checkpoint import load_checkpoint
from gesture_core.cli import main
from gesture_core.errors import ConfigError
from gesture_core.generate import StyleSpec, generate_result
from gesture_core.motion import Motion
from gesture_core.regenerate import check_range, regenerate_range

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path, *_ = make_tiny(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")
    return load_checkpoint(path)


def test_outside_frames_are_the_takes_and_the_root_rejoins_it(tiny):
    """Frames 0..89 and 170.. are the take's exactly; inside, the motion is new; the root's ground position at the
    last new frame is the take's there (the root is landed), so nothing jumps where the kept frames resume."""
    wave, spec = speech_like(4.0), StyleSpec(clip=gesture_motion(120))
    take = generate_result(wave, spec, tiny, seed=0, steps=3).motion
    new = regenerate_range(take, wave, spec, 90, 170, tiny, seed=7, steps=3)
    out = np.r_[0:90, 170:take.n_frames]
    np.testing.assert_array_equal(new.rotations[out], take.rotations[out])
    np.testing.assert_array_equal(new.positions[out], take.positions[out])
    assert np.abs(new.rotations[100:160] - take.rotations[100:160]).max() > 0.1
    np.testing.assert_allclose(new.positions[169, 0, [0, 2]], take.positions[169, 0, [0, 2]], atol=2.0)


@pytest.mark.slow
def test_the_bundled_model_mends_a_second_without_a_pop():
    """The shipped model: regenerate 2 s of an 8 s take; at both joins the fastest joint moves no more than it does
    at the take's 90th-percentile frame (measured: 0.9 and 1.3 cm a frame, the take's median 1.1, its p90 2.9)."""
    from gesture_core.audio import load_audio

    wave = load_audio(EXAMPLES / "speech.wav")[: 16000 * 8]
    spec = StyleSpec(clip=EXAMPLES / "style_oration.bvh")
    take = generate_result(wave, spec, None, seed=0, steps=8).motion
    new = regenerate_range(take, wave, spec, 120, 240, None, seed=9, steps=8)
    step = np.linalg.norm(np.diff(new.world()[1], axis=0), axis=-1).max(axis=1)
    own = np.linalg.norm(np.diff(take.world()[1], axis=0), axis=-1).max(axis=1)
    assert step[[119, 239]].max() <= np.percentile(own, 90), (step[[119, 239]], np.percentile(own, [50, 90]))
    assert np.abs(new.world()[1][130:230] - take.world()[1][130:230]).mean() > 1.0, "nothing was regenerated"


def test_bad_ranges_and_takes_are_refused(tiny):
    wave, spec = speech_like(2.0), StyleSpec(clip=gesture_motion(120))
    take = generate_result(wave, spec, tiny, seed=0, steps=2).motion
    for a, b in ((-1, 10), (10, 10), (100, 130), (5, 6.5), (True, 10)):
        with pytest.raises(ConfigError, match="range to regenerate"):
            regenerate_range(take, wave, spec, a, b, tiny, steps=2)
    assert check_range(0, 120, 120) == (0, 120)
    with pytest.raises(ConfigError, match="shorter than the range"):
        regenerate_range(take, speech_like(1.0), spec, 10, 100, tiny, steps=2)
    slow = Motion(take.skeleton, 30.0, take.positions, take.rotations)
    with pytest.raises(ConfigError, match="60 fps"):
        regenerate_range(slow, wave, spec, 10, 100, tiny, steps=2)


def test_cli_keep_and_regenerate_copy_the_kept_frames_line_for_line(tiny, tmp_path, capsys):
    """gesture generate --keep take.bvh --regenerate START END: the output's lines outside the range are the kept
    file's, byte for byte; bad ranges and a missing partner flag are one line, exit 2, and write nothing."""
    wav = tmp_path / "s.wav"
    sf.write(wav, speech_like(3.0), 16000)
    style = tmp_path / "style.bvh"
    write_bvh(gesture_motion(150), style)
    base = ["generate", "--audio", str(wav), "--style", str(style), "--checkpoint", str(tiny.path), "--steps", "2",
            "--quiet"]
    assert main([*base, "--out", str(tmp_path / "take.bvh")]) == 0
    assert main([*base, "--seed", "4", "--keep", str(tmp_path / "take.bvh"), "--regenerate", "60", "120",
                 "--out", str(tmp_path / "mended.bvh")]) == 0
    a = (tmp_path / "take.bvh").read_text().splitlines()
    b = (tmp_path / "mended.bvh").read_text().splitlines()
    head = next(i for i, ln in enumerate(a) if ln.startswith("Frame Time")) + 1
    assert len(a) == len(b) and a[:head + 60] == b[:head + 60] and a[head + 120 :] == b[head + 120 :]
    assert a[head + 60 : head + 120] != b[head + 60 : head + 120]
    assert read_bvh(tmp_path / "mended.bvh").n_frames == 180
    capsys.readouterr()
    for extra, needle in ((["--regenerate", "60", "120"], "go together"),
                          (["--keep", str(tmp_path / "take.bvh"), "--regenerate", "150", "200"], "must lie inside"),
                          (["--keep", str(tmp_path / "nope.bvh"), "--regenerate", "1", "9"], "does not exist"),
                          (["--keep", str(tmp_path / "take.bvh"), "--regenerate", "1", "9", "--out",
                            str(tmp_path / "take.bvh")], "overwritten")):
        argv = [*base, *extra] + ([] if "--out" in extra else ["--out", str(tmp_path / "x.bvh")])
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
        assert not (tmp_path / "x.bvh").exists()
