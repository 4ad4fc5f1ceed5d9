"""The `gesture` CLI: outputs, batch CSV, info, and one-line exit-2 errors that leave no file behind."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch
from test_checkpoint import make_tiny
from test_generate import gesture_motion, speech_like

from gesture_core.bvh import read_bvh, write_bvh
from gesture_core.checkpoint import DEFAULT_CHECKPOINT
from gesture_core.cli import main
from gesture_core.motion import Motion
from gesture_core.skeleton import Skeleton

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    ckpt, *_ = make_tiny(d / "tiny.safetensors")
    sf.write(d / "speech.wav", speech_like(1.3), 16000)
    write_bvh(gesture_motion(150), d / "style.bvh")
    write_bvh(gesture_motion(100, 2.0, "LeftArm"), d / "style2.bvh")
    (d / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    (d / "notaudio.wav").write_text("this is not audio")
    small = Skeleton(["Hips", "Spine"], [-1, 0], [[0, 90, 0], [0, 10, 0]])
    write_bvh(Motion(small, 60, np.zeros((80, 2, 3)) + [0, 90, 0], np.tile([1.0, 0, 0, 0], (80, 2, 1))), d / "small.bvh")
    return {"dir": d, "ckpt": str(ckpt), "wav": str(d / "speech.wav"), "style": str(d / "style.bvh"),
            "style2": str(d / "style2.bvh")}  # fmt: skip


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def gen_args(f, out, *extra):
    return ["generate", "--audio", f["wav"], "--style", f["style"], "--out", out, "--checkpoint", f["ckpt"],
            "--steps", "2", "--quiet", *extra]  # fmt: skip


def test_generate_bvh_and_npz(files, capsys, tmp_path):
    out = tmp_path / "a.bvh"
    rc, _, err = run(capsys, *gen_args(files, out, "--seed", "3"))
    assert rc == 0, err
    m = read_bvh(out)
    assert m.skeleton.n_joints == 75 and abs(m.fps - 60) < 1e-6 and m.n_frames == round(1.3 * 60)
    out2 = tmp_path / "b.npz"
    rc, _, err = run(capsys, *gen_args(files, out2, "--seed", "3", "--sampler", "ddim", "--guidance", "2",
                                       "--temperature", "0", "--first-pose", files["style2"],
                                       "--blend", files["style2"], "--blend-weight", "0.3"))  # fmt: skip
    assert rc == 0, err
    z = np.load(out2)
    for key in ("positions", "rotations", "fps", "joint_names", "parents", "offsets", "features"):
        assert key in z.files, key
    assert z["positions"].shape == (78, 75, 3) and z["rotations"].shape == (78, 75, 4)
    assert z["features"].shape == (78, 1131) and float(z["fps"]) == 60.0 and len(z["joint_names"]) == 75
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bvh", "b.npz"]  # no temp files left


def test_label_and_range(files, capsys, tmp_path):
    out = tmp_path / "l.bvh"
    rc, _, err = run(capsys, "generate", "--audio", files["wav"], "--label", "Agreement", "--blend", "Sad",
                     "--blend-weight", "1", "--out", out, "--checkpoint", files["ckpt"], "--steps", "2", "--quiet")  # fmt: skip
    assert rc == 0, err
    assert out.is_file()
    out2 = tmp_path / "r.bvh"
    rc, _, err = run(capsys, *gen_args(files, out2, "--style-range", "10", "90"))
    assert rc == 0, err
    assert out2.is_file()


BAD = {
    "missing audio": (lambda f, d: ["--audio", d / "none.wav"], "does not exist"),
    "unreadable audio": (lambda f, d: ["--audio", f["dir"] / "notaudio.wav"], "notaudio.wav"),
    "broken bvh": (lambda f, d: ["--style", f["dir"] / "broken.bvh"], "broken.bvh"),
    "wrong skeleton": (lambda f, d: ["--style", f["dir"] / "small.bvh"], "missing: Spine1"),
    "range outside": (lambda f, d: ["--style-range", "100", "400"], "outside"),
    "range too short": (lambda f, d: ["--style-range", "0", "10"], "too short"),
    "unknown label": (lambda f, d: ["--style", None, "--label", "Nope"], "known labels: Laughing, Agreement"),
    "blend weight": (lambda f, d: ["--blend", f["style2"], "--blend-weight", "1.5"], "[0, 1]"),
    "missing checkpoint": (lambda f, d: ["--checkpoint", d / "none.safetensors"], "not found"),
    "steps zero": (lambda f, d: ["--steps", "0"], "steps"),
    "steps text": (lambda f, d: ["--steps", "many"], "integer"),
    "steps too many": (lambda f, d: ["--steps", "5000"], "steps"),
    "unknown sampler": (lambda f, d: ["--sampler", "euler"], "unknown sampler"),
    "bad extension": (lambda f, d: ["--out", d / "x.txt"], ".bvh or .npz"),
    "missing out dir": (lambda f, d: ["--out", d / "nodir" / "x.bvh"], "does not exist"),
    "style and label": (lambda f, d: ["--label", "Agreement"], "mutually exclusive"),
    "neither style nor label": (lambda f, d: ["--style", None], "required"),
    "bad first pose": (lambda f, d: ["--first-pose", f["dir"] / "small.bvh"], "missing"),
    "negative temperature": (lambda f, d: ["--temperature", "-1"], "temperature"),
    "removed audio guidance": (lambda f, d: ["--audio-guidance", "2"], "unrecognized arguments: --audio-guidance 2"),
    "removed beat guidance": (lambda f, d: ["--beat-guidance", "2"], "unrecognized arguments: --beat-guidance 2"),
    "end t too late": (lambda f, d: ["--end-t", "1000"], "--end-t must be a whole timestep in [0, 999]"),
    "end t negative": (lambda f, d: ["--end-t", "-5"], "got -5"),
    "end t text": (lambda f, d: ["--end-t", "late"], "--end-t must be an integer, got 'late'"),
    "retime too far": (lambda f, d: ["--retime", "0.6"], "--retime must be a number of seconds from 0 (off) to 0.5, got 0.6"),
    "retime negative": (lambda f, d: ["--retime", "-0.1"], "got -0.1"),
    "retime text": (lambda f, d: ["--retime", "soon"], "invalid float value: 'soon'"),
}


def _apply(base: list, extra: list) -> list:
    """Replace (or, with None, drop) flags of the base command line."""
    args = list(base)
    it = iter(range(0, len(extra), 2))
    for i in it:
        flag, val = extra[i], extra[i + 1] if i + 1 < len(extra) else None
        if flag == "--style-range":
            args += [flag, extra[i + 1], extra[i + 2]]
            next(it, None)
            break
        if flag in args:
            k = args.index(flag)
            if val is None:
                del args[k : k + 2]
            else:
                args[k + 1] = val
        elif val is not None:
            args += [flag, val]
    return args


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_one_line_exit_2_no_output(files, capsys, tmp_path, case):
    make, needle = BAD[case]
    out = tmp_path / "out.bvh"
    args = _apply(gen_args(files, out), [str(x) if x is not None else None for x in make(files, tmp_path)])
    rc, _, err = run(capsys, *args)
    assert rc == 2, (case, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert needle in lines[0], (needle, lines[0])
    assert list(tmp_path.iterdir()) == [], f"{case}: wrote {list(tmp_path.iterdir())}"


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_unavailable(files, capsys, tmp_path):
    rc, _, err = run(capsys, *gen_args(files, tmp_path / "c.bvh", "--device", "cuda"))
    assert rc == 2 and "CUDA" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_default_checkpoint_absent(files, capsys, tmp_path):
    if DEFAULT_CHECKPOINT.is_file():
        pytest.skip("the bundled model exists")
    args = gen_args(files, tmp_path / "d.bvh")
    k = args.index("--checkpoint")
    del args[k : k + 2]
    rc, _, err = run(capsys, *args)
    assert rc == 2 and "bundled model has not been trained yet" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run(capsys, "info")
    assert rc == 2 and "bundled model has not been trained yet" in err


def test_batch_csv(files, capsys, tmp_path):
    d = files["dir"]
    out_dir = tmp_path / "outs"
    out_dir.mkdir()
    csv = d / "jobs.csv"
    csv.write_text(
        "audio,style,style_range,label,blend,blend_weight,out,seed,sampler,steps,guidance,temperature,first_pose\n"
        "speech.wav,style.bvh,10 120,,,,one.bvh,1,dpmpp,2,,,\n"
        "speech.wav,,,Agreement,style2.bvh,0.5,two.npz,2,ddim,3,1.5,0,style2.bvh\n"
    )
    rc, out, err = run(capsys, "generate", "--csv", csv, "--out-dir", out_dir, "--checkpoint", files["ckpt"], "--quiet")
    assert rc == 0, err
    assert sorted(p.name for p in out_dir.iterdir()) == ["one.bvh", "two.npz"]
    assert read_bvh(out_dir / "one.bvh").n_frames == 78
    # a bad row stops the batch before anything is written, naming the row
    for p in out_dir.iterdir():
        p.unlink()
    csv.write_text("audio,label,out,steps\nspeech.wav,Agreement,ok.bvh,2\nspeech.wav,Nope,bad.bvh,2\n")
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", out_dir, "--checkpoint", files["ckpt"], "--quiet")
    assert rc == 2 and "line 3" in err and "Nope" in err and len(err.strip().splitlines()) == 1
    assert list(out_dir.iterdir()) == []
    csv.write_text("audio,colour,out\nspeech.wav,red,x.bvh\n")
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", out_dir, "--checkpoint", files["ckpt"])
    assert rc == 2 and "unknown column" in err
    csv.write_text("audio,style,out,beat_guidance\nspeech.wav,style.bvh,x.bvh,2\n")  # a removed option's column
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", out_dir, "--checkpoint", files["ckpt"])
    assert rc == 2 and "unknown column(s) beat_guidance" in err
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", tmp_path / "nodir", "--checkpoint", files["ckpt"])
    assert rc == 2 and "does not exist" in err


RECOMMENDED = {  # setting: (checkpoint's sampling, its flag, the recommended value, another value, info lines)
    "guidance": ({"guidance": 3.0}, "--guidance", "3", "1",
                 ["guidance:       style 3 (the default; 1 = off)", "sampling ends:  t = 0 (the whole chain)"]),
    "end_t": ({"end_t": 50}, "--end-t", "50", "0",
              ["sampling ends:  t = 50 (the chain stops there and keeps its clean estimate)"]),
    "retime": ({"retime": 0.3}, "--retime", "0.3", "0",
               ["retiming:       stroke ends moved onto the speech's onsets by up to 0.3 s"]),
    "smooth": ({"smooth": 3.0}, "--smooth", "3", "0", ["smoothing:      a Gaussian of sd 3 frames over time"]),
}


@pytest.mark.parametrize("key", list(RECOMMENDED))
def test_the_checkpoints_recommendation_is_the_default(files, capsys, tmp_path, key):
    """Without a flag (or CSV cell) generation uses what the checkpoint recommends (a guidance scale, the chain's
    end); a flag or cell overrides it, and `gesture info` shows it."""
    sampling, flag, rec, other, info = RECOMMENDED[key]
    ckpt, *_ = make_tiny(tmp_path / "rec.safetensors", sampling=sampling)
    feats = {}
    for name, extra in (("default", []), ("rec", [flag, rec]), ("other", [flag, other])):
        out = tmp_path / f"{name}.npz"
        rc, _, err = run(capsys, *_apply(gen_args(files, out), ["--checkpoint", str(ckpt), *extra]))
        assert rc == 0, err
        feats[name] = np.load(out)["features"]
    np.testing.assert_array_equal(feats["default"], feats["rec"])
    assert np.abs(feats["default"] - feats["other"]).mean() > 1e-4
    csv = files["dir"] / f"jobs_{key}.csv"
    csv.write_text(f"audio,style,out,steps,{key}\nspeech.wav,style.bvh,d.npz,2,\nspeech.wav,style.bvh,o.npz,2,{other}\n")
    out_dir = tmp_path / "rec_outs"
    out_dir.mkdir()
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", out_dir, "--checkpoint", ckpt, "--quiet")
    assert rc == 0, err
    np.testing.assert_array_equal(np.load(out_dir / "d.npz")["features"], feats["default"])
    np.testing.assert_array_equal(np.load(out_dir / "o.npz")["features"], feats["other"])
    rc, out, err = run(capsys, "info", "--checkpoint", ckpt)
    assert rc == 0 and all(line in out for line in info), out


def test_help_documents_csv_columns(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["generate", "--help"])
    assert ei.value.code == 0
    text = capsys.readouterr().out
    for col in ("audio", "style_range_start", "style_range_end", "blend_weight", "first_pose", "temperature"):
        assert col in text


def test_info(files, capsys):
    rc, out, err = run(capsys, "info", "--checkpoint", files["ckpt"])
    assert rc == 0, err
    assert "preset:         tiny" in out and "Agreement" in out and "parameters:" in out and "training:" in out
    assert "window:         32 frames" in out and "hidden: 64" in out


def test_python_m_entry_point(files, tmp_path):
    """Real process: `python -m gesture_core` exits 2 with one line and no traceback on bad input."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "gesture_core", "generate", "--audio", str(tmp_path / "no.wav"), "--label",
                        "Agreement", "--out", str(tmp_path / "o.bvh"), "--checkpoint", files["ckpt"]],
                       capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "gesture_core", "info", "--checkpoint", files["ckpt"]],
                       capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert p.returncode == 0 and "parameters" in p.stdout and p.stdout.rstrip().splitlines()[-1].strip()


def test_the_command_skips_the_interpreters_teardown_but_loses_nothing(files, tmp_path):
    """`gesture` ends with os._exit after flushing (unloading torch took ~0.5 s a run): through pipes, the exit code,
    the whole progress output and a complete take still arrive, for a success and for a refusal."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = tmp_path / "take.bvh"
    p = subprocess.run([sys.executable, "-m", "gesture_core", "generate", "--audio", files["wav"], "--label", "Agreement",
                        "--out", str(out), "--checkpoint", files["ckpt"], "--steps", "3"],
                       capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr[-500:]
    assert "100%" in p.stderr.splitlines()[-1]  # the last progress update was flushed
    take = read_bvh(out)
    assert take.n_frames > 0 and out.read_text().endswith("\n")
    p = subprocess.run([sys.executable, "-m", "gesture_core", "generate", "--audio", files["wav"], "--label", "Nope",
                        "--out", str(tmp_path / "no.bvh"), "--checkpoint", files["ckpt"]],
                       capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert p.returncode == 2 and p.stderr.startswith("gesture: error:") and p.stderr.endswith("\n")


# ------------------------------------------------------------------------------------- hostile or careless input


@pytest.mark.parametrize("which", ["style", "audio", "blend", "first_pose"])
def test_an_output_never_replaces_an_input(files, capsys, tmp_path, which):
    """--out naming one of the job's own inputs (also through .. or a symlink) is refused before any work, and
    the input is left as it was."""
    import shutil

    d = tmp_path / "in"
    (d / "sub").mkdir(parents=True)
    style, style2, audio = d / "style.bvh", d / "style2.bvh", d / "speech.npz"  # audio by content, any name
    shutil.copy(files["style"], style)
    shutil.copy(files["style2"], style2)
    shutil.copy(files["wav"], audio)
    (d / "alias.bvh").symlink_to(style2)
    out, target = {"style": (d / "sub" / ".." / "style.bvh", style), "audio": (audio, audio),
                   "blend": (d / "alias.bvh", style2), "first_pose": (style2, style2)}[which]  # fmt: skip
    extra = {"blend": ["--blend", str(style2)], "first_pose": ["--first-pose", str(style2)]}.get(which, [])
    before = target.read_bytes()
    rc, _, err = run(capsys, "generate", "--audio", audio, "--style", style, "--out", out, "--checkpoint", files["ckpt"],
                     "--steps", "2", "--quiet", *extra)  # fmt: skip
    assert rc == 2 and "would be overwritten" in err and len(err.strip().splitlines()) == 1, err
    assert target.read_bytes() == before


def test_csv_outputs_stay_inside_out_dir_and_are_compared_as_files(files, capsys, tmp_path):
    import shutil

    d = tmp_path / "batch"
    (d / "out" / "sub").mkdir(parents=True)
    shutil.copy(files["wav"], d / "speech.wav")
    shutil.copy(files["style"], d / "style.bvh")
    csv = d / "jobs.csv"
    for out_cell, needle in [("../../escape.bvh", "outside --out-dir"), (str(tmp_path / "abs.bvh"), "outside --out-dir"),
                             ("../style.bvh", "outside --out-dir")]:  # fmt: skip
        csv.write_text(f"audio,style,out,steps\nspeech.wav,style.bvh,{out_cell},2\n")
        rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", d / "out", "--checkpoint", files["ckpt"], "--quiet")
        assert rc == 2 and needle in err and "line 2" in err, err
    assert not (tmp_path / "escape.bvh").exists() and not (tmp_path / "abs.bvh").exists()
    csv.write_text("audio,style,out,steps\nspeech.wav,style.bvh,x.bvh,2\nspeech.wav,style.bvh,sub/../x.bvh,2\n")
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", d / "out", "--checkpoint", files["ckpt"], "--quiet")
    assert rc == 2 and "line 3: writes the same output as line 2" in err
    csv.write_text("audio,style,out,steps\nspeech.wav,style.bvh,x.bvh,2,surplus\n")
    rc, _, err = run(capsys, "generate", "--csv", csv, "--out-dir", d / "out", "--checkpoint", files["ckpt"], "--quiet")
    assert rc == 2 and "line 2: 5 cells, but the header names 4" in err
    assert list((d / "out").rglob("*.bvh")) == []


def test_a_row_failing_at_run_time_does_not_stop_the_others(files, capsys, tmp_path, monkeypatch):
    """Every row is checked first; one that then fails while it runs is named by its line, the other rows are
    written, and the exit code says something failed. --stop-on-error stops there and says what did not run."""
    import shutil

    import gesture_core.cli as cli

    d = tmp_path / "b"
    (d / "out").mkdir(parents=True)
    shutil.copy(files["wav"], d / "speech.wav")
    csv = d / "jobs.csv"
    csv.write_text("audio,label,out,seed,steps\n" + "".join(f"speech.wav,Agreement,r{i}.bvh,{i},2\n" for i in range(3)))
    real = cli.run_job

    def flaky(p, *a, **k):
        if p.job.seed == 1:
            raise RuntimeError("out of memory")
        return real(p, *a, **k)

    monkeypatch.setattr(cli, "run_job", flaky)
    rc, out, err = run(capsys, "generate", "--csv", csv, "--out-dir", d / "out", "--checkpoint", files["ckpt"], "--quiet")
    assert rc == 1
    assert sorted(p.name for p in (d / "out").iterdir()) == ["r0.bvh", "r2.bvh"]
    assert out.split() == [str(d / "out" / "r0.bvh"), str(d / "out" / "r2.bvh")]
    assert f"{csv}, line 3: RuntimeError: out of memory" in err and "1 of 3 job(s) failed (line(s) 3)" in err
    for p in (d / "out").iterdir():
        p.unlink()
    rc, out, err = run(capsys, "generate", "--csv", csv, "--out-dir", d / "out", "--checkpoint", files["ckpt"], "--quiet",
                       "--stop-on-error")  # fmt: skip
    assert rc == 1 and [p.name for p in (d / "out").iterdir()] == ["r0.bvh"] and "line(s) 4 not run" in err


@pytest.mark.parametrize("flags, needle", [
    (["--guidance", "nan"], "--guidance must be a number from 0 to 100"),
    (["--guidance", "inf"], "--guidance must be a number"),
    (["--temperature", "inf"], "--temperature must be a number from 0"),
    (["--temperature", "1e30"], "--temperature must be a number from 0"),
    (["--temperature", "nan"], "--temperature must be a number from 0"),
    (["--seed", str(2**70)], "--seed must be an integer from 0 to 2**63 - 1"),
    (["--seed=-1"], "--seed must be an integer from 0"),
    (["--device", "foo"], "device must be cpu, cuda or cuda:N, got 'foo'"),
])  # fmt: skip
def test_numeric_flags_are_checked_before_any_work(files, capsys, tmp_path, monkeypatch, flags, needle):
    import gesture_core.generate as gen

    monkeypatch.setattr(gen, "generate_result", lambda *a, **k: pytest.fail("generation ran"))
    out = tmp_path / "o.bvh"
    rc, _, err = run(capsys, *gen_args(files, out, *flags))
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("case", ["directory", "read-only folder", "proc"])
def test_unwritable_outputs_are_refused_before_generation(files, capsys, tmp_path, monkeypatch, case):
    import gesture_core.generate as gen

    monkeypatch.setattr(gen, "generate_result", lambda *a, **k: pytest.fail("generation ran"))
    if case == "directory":
        out = tmp_path / "d.bvh"
        out.mkdir()
        needle = "not a regular file"
    elif case == "read-only folder":
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders")
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out, needle = ro / "o.bvh", "cannot write in"
    else:
        out, needle = Path("/proc/x.bvh"), "cannot write in"
    rc, _, err = run(capsys, *gen_args(files, out))
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err


def test_temp_files_are_short_and_a_killed_run_leaves_none_for_long(files, capsys, tmp_path):
    """A 250-character output name can be written (its temporary name is short); the temporary file a killed run
    left behind is removed by the next run that writes into the folder."""
    out = tmp_path / ("x" * 246 + ".bvh")
    rc, _, err = run(capsys, *gen_args(files, out))
    assert rc == 0, err
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".gesture-{dead.pid}-abcd1234.tmp.bvh"
    stale.write_text("half a take")
    rc, _, err = run(capsys, *gen_args(files, tmp_path / "next.bvh"))
    assert rc == 0, err
    assert not stale.exists() and sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, "next.bvh"])


def test_the_cli_asks_openmp_to_sleep_not_spin_unless_the_user_chose():
    """Spinning OpenMP threads made a job 5x slower than one thread when the cores were shared: `gesture` sets
    OMP_WAIT_POLICY=PASSIVE before torch loads, and leaves a policy the user set alone."""
    code = ("import os, sys; from gesture_core.cli import main; rc = main(['info']); "
            "print(os.environ['OMP_WAIT_POLICY'], 'torch' in sys.modules)")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert out.stdout.split()[-2:] == ["PASSIVE", "True"], out.stderr[-500:]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         cwd=REPO, timeout=120)  # fmt: skip
    assert out.stdout.split()[-2:] == ["ACTIVE", "True"], out.stderr[-500:]


def test_a_long_style_example_is_cut_to_its_first_minute_with_a_note(files, capsys, tmp_path):
    long = tmp_path / "long.bvh"
    write_bvh(gesture_motion(61 * 60), long)
    rc, _, err = run(capsys, "generate", "--audio", files["wav"], "--style", long, "--out", tmp_path / "o.bvh",
                     "--checkpoint", files["ckpt"], "--steps", "2", "--quiet")  # fmt: skip
    assert rc == 0
    assert err.strip().splitlines() == [f"gesture: note: {long}: style example is 61.0 s long; only its first 60 s are used"]


def test_a_long_take_is_written_in_segments_equal_to_the_api(files, capsys, tmp_path, monkeypatch):
    """Over a minute of speech the CLI writes the BVH a segment at a time (gesture_core.long_take): the file has every
    frame and equals the API's pieces; a take of one segment stays the plain generation."""
    from gesture_core import long_take
    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.generate import StyleSpec

    monkeypatch.setattr(long_take, "SEGMENT_S", 2.0)  # the CLI's segment, made short to keep the test quick
    wav = tmp_path / "long.wav"
    sf.write(wav, speech_like(5.0), 16000)
    out = tmp_path / "long.bvh"
    rc, _, err = run(capsys, "generate", "--audio", wav, "--style", files["style"], "--out", out, "--checkpoint",
                     files["ckpt"], "--steps", "2", "--quiet", "--seed", "5")
    assert rc == 0, err
    m = read_bvh(out)
    assert m.n_frames == 300
    pieces = list(long_take.generate_segments(str(wav), StyleSpec(clip=files["style"]), load_checkpoint(files["ckpt"]),
                                              seed=5, segment_s=2.0, steps=2))
    assert len(pieces) == 3
    np.testing.assert_allclose(m.positions[:, 0], np.concatenate([p.positions[:, 0] for p in pieces]), atol=1e-4)
    assert not list(tmp_path.glob(".gesture-*"))


def test_a_generation_imports_neither_librosa_nor_scipy(tmp_path):
    """Importing librosa's filters and resampler, scipy.signal and scipy.fft cost about 3 s of every 60 s job here;
    the mel filters, window and FFT (numpy), soxr resampling and onset peaks are built in gesture_core, so a whole
    `gesture generate` of 44.1 kHz speech with retiming (the defaults) loads none of them."""
    wav = tmp_path / "speech44k.wav"
    t = np.arange(int(1.5 * 44100)) / 44100
    sf.write(wav, (0.3 * np.sin(2 * np.pi * 180 * t) * (np.sin(2 * np.pi * 2 * t) > 0)).astype(np.float32), 44100)
    args = ["generate", "--audio", str(wav), "--style", str(REPO / "examples" / "style_oration.bvh"),
            "--out", str(tmp_path / "take.bvh"), "--steps", "2", "--quiet"]  # fmt: skip
    code = (f"import sys; from gesture_core.cli import main; rc = main({args!r}); "
            "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in ('librosa', 'scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.stdout.split(None, 1) == ["0", "[]\n"], (out.stdout, out.stderr[-800:])
    assert (tmp_path / "take.bvh").stat().st_size > 0
