"""SamplingOptions: one declaration of the sampling options, checked in one place, read the same by every front end."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
import soundfile as sf
from test_checkpoint import make_tiny
from test_generate import gesture_motion, speech_like

from gesture_core.errors import ConfigError
from gesture_core.sampling import OPTION, OPTIONS, ModelSampling, SamplingOptions

MODEL = ModelSampling(diffusion_steps=1000, path="m.safetensors")


@pytest.mark.parametrize("field, value, message", [
    ("guidance", float("nan"), "guidance must be a number from 0 to 100 (1 = off), got nan"),
    ("guidance", float("inf"), "guidance must be a number from 0 to 100 (1 = off), got inf"),
    ("guidance", -1.0, "guidance must be a number from 0 to 100 (1 = off), got -1.0"),
    ("temperature", float("nan"), "temperature must be a number from 0 (the example's mean) to 10, got nan"),
    ("sampler", "euler", "unknown sampler 'euler'; choose one of ddpm, ddim, dpmpp"),
    ("steps", 0, "steps must be an integer from 1 to 1000, got 0"),
    ("steps", 2.5, "steps must be an integer from 1 to 1000, got 2.5"),
    ("end_t", 1000, "end_t must be a whole timestep in [0, 999], got 1000 (m.safetensors has 1000 diffusion steps)"),
    ("end_t", -1, "end_t must be a whole timestep in [0, 999], got -1"),
    ("retime", 0.6, "retime must be a number of seconds from 0 (off) to 0.5, got 0.6"),
    ("smooth", 11, "smooth must be a number of frames in [0, 10], got 11"),
    ("smooth", float("nan"), "smooth must be a number of frames in [0, 10], got nan"),
])  # fmt: skip
def test_validate_rejects_each_bad_field_naming_it(field, value, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        SamplingOptions(**{field: value}).validate(MODEL)
    flag = OPTION[field].flag  # the command line names the flag instead
    with pytest.raises(ConfigError, match=re.escape(flag) if field != "sampler" else "--sampler: unknown sampler"):
        SamplingOptions(**{field: value}).validate(MODEL, flags=True)


def test_validate_resolves_none_to_the_models_recommendation_and_the_samplers_steps():
    rec = ModelSampling(1000, {"guidance": 1.5, "end_t": 40, "retime": 0.25, "smooth": 2.0})
    assert SamplingOptions().validate(rec) == SamplingOptions("dpmpp", 12, 1.5, 40, 0.25, 2.0, 1.0)
    assert SamplingOptions(sampler="ddpm").validate(ModelSampling(50)) == SamplingOptions("ddpm", 50, 1.0, 0, 0.0, 0.0, 1.0)
    given = SamplingOptions("ddim", 7, 2.0, 0, 0.0, 0.0, 0.0)  # a given 0 switches a recommendation off
    assert given.validate(rec) == given


def test_the_cli_flags_and_csv_columns_are_exactly_the_option_fields():
    """Adding a field to SamplingOptions without an Option (and so a flag and a column) fails here."""
    from gesture_core.cli import CSV_COLUMNS, build_parser

    fields = dataclasses.fields(SamplingOptions)
    assert [f.name for f in fields] == [o.name for o in OPTIONS]
    assert all(f.default == OPTION[f.name].default for f in fields)
    generate = build_parser()._subparsers._group_actions[0].choices["generate"]
    flags = {s: a for a in generate._actions for s in a.option_strings}
    for f in fields:
        o = OPTION[f.name]
        assert o.flag in flags and flags[o.flag].dest == f.name and flags[o.flag].default == f.default
        assert CSV_COLUMNS[f.name] == o.help
    sampling_flags = {a.dest for a in generate._actions if a.dest in CSV_COLUMNS and a.dest not in (
        "audio", "style", "style_range", "label", "blend", "blend_weight", "out", "seed", "first_pose")}
    assert sampling_flags == {f.name for f in fields}


def test_cli_smooth_flag_and_column_give_generates_output(tmp_path, capsys):
    """--smooth 0 on the command line (and a smooth cell of a batch CSV) is generate(..., smooth=0)."""
    from gesture_core.bvh import read_bvh, write_bvh
    from gesture_core.cli import main
    from gesture_core.generate import StyleSpec, generate, load_style_motion

    ckpt, *_ = make_tiny(tmp_path / "rec.safetensors", sampling={"smooth": 3})
    sf.write(tmp_path / "s.wav", speech_like(1.0), 16000)
    write_bvh(gesture_motion(120), tmp_path / "style.bvh")
    args = ["generate", "--audio", tmp_path / "s.wav", "--style", tmp_path / "style.bvh", "--checkpoint", ckpt,
            "--steps", "2", "--seed", "4", "--quiet"]
    assert main([str(a) for a in [*args, "--out", tmp_path / "off.bvh", "--smooth", "0"]]) == 0
    assert main([str(a) for a in [*args, "--out", tmp_path / "rec.bvh"]]) == 0
    (tmp_path / "out").mkdir()
    (tmp_path / "jobs.csv").write_text("audio,style,out,steps,seed,smooth\ns.wav,style.bvh,off.bvh,2,4,0\n")
    assert main(["generate", "--csv", str(tmp_path / "jobs.csv"), "--out-dir", str(tmp_path / "out"), "--checkpoint",
                 str(ckpt), "--quiet"]) == 0
    capsys.readouterr()
    spec = StyleSpec(clip=load_style_motion(tmp_path / "style.bvh"))
    off = generate(str(tmp_path / "s.wav"), spec, ckpt, seed=4, steps=2, smooth=0)
    rec = generate(str(tmp_path / "s.wav"), spec, ckpt, seed=4, steps=2)
    assert np.abs(off.rotations - rec.rotations).max() > 1e-4, "the recommendation changed nothing"
    for name, want in (("off.bvh", off), ("rec.bvh", rec), ("out/off.bvh", off)):
        np.testing.assert_allclose(read_bvh(tmp_path / name).positions, want.positions, atol=1e-3, err_msg=name)


def test_options_and_keywords_are_one_or_the_other(tmp_path):
    from gesture_core.generate import StyleSpec, generate

    ckpt, *_ = make_tiny(tmp_path / "m.safetensors")
    wave, spec = speech_like(0.5), StyleSpec(clip=gesture_motion(90))
    by_kw = generate(wave, spec, ckpt, seed=1, steps=2, smooth=1.0, temperature=0.0)
    by_opts = generate(wave, spec, ckpt, seed=1, options=SamplingOptions(steps=2, smooth=1.0, temperature=0.0))
    np.testing.assert_array_equal(by_kw.rotations, by_opts.rotations)
    with pytest.raises(ConfigError, match="not both"):
        generate(wave, spec, ckpt, steps=2, options=SamplingOptions(steps=2))


def test_the_worker_json_round_trips_the_options(tmp_path):
    """The subprocess backend writes the job's options and reads back the same ones (None kept: the model's)."""
    from blender_addon import backend

    for options in (SamplingOptions(), SamplingOptions("ddim", 7, 2.0, 40, 0.2, 1.5, 0.5)):
        job = backend.WorkerJob(audio_path="a.wav", style=backend.StyleSource(label="calm"), options=options)
        assert backend.job_from_file(backend.job_to_files(job, tmp_path)).options == options
    with pytest.raises(ConfigError, match="unknown sampling option"):
        SamplingOptions.from_dict({"sampler": "ddim", "beat_guidance": 2})


def test_a_bad_option_is_named_by_its_flag_on_the_command_line_and_by_its_column_in_a_csv(tmp_path, capsys):
    from gesture_core.bvh import write_bvh
    from gesture_core.cli import main

    ckpt, *_ = make_tiny(tmp_path / "m.safetensors")
    sf.write(tmp_path / "s.wav", speech_like(0.5), 16000)
    write_bvh(gesture_motion(90), tmp_path / "style.bvh")
    assert main(["generate", "--audio", str(tmp_path / "s.wav"), "--style", str(tmp_path / "style.bvh"), "--out",
                 str(tmp_path / "o.bvh"), "--checkpoint", str(ckpt), "--smooth", "11"]) == 2
    assert "gesture: error: --smooth must be a number of frames in [0, 10], got 11.0" in capsys.readouterr().err
    (tmp_path / "out").mkdir()
    (tmp_path / "jobs.csv").write_text("audio,style,out,smooth\ns.wav,style.bvh,o.bvh,11\n")
    assert main(["generate", "--csv", str(tmp_path / "jobs.csv"), "--out-dir", str(tmp_path / "out"), "--checkpoint",
                 str(ckpt)]) == 2
    assert "jobs.csv, line 2: smooth must be a number of frames in [0, 10], got 11.0" in capsys.readouterr().err
    assert not list((tmp_path / "out").iterdir()) and not (tmp_path / "o.bvh").exists()
