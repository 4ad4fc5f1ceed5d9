"""Batch mode: `python -m blender_addon.batch` and the `blender -b scene.blend -P batch.py -- ...` form.

The same job and seed must give the same motion as `gesture generate` (compared with the CLI's BVH).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .runner import REPO, audio_mode, require_bpy, run_blender
from .test_ui_ops import assets  # noqa: F401  (fixture)

pytestmark = pytest.mark.blender


def _batch(args, tmp_path, module=True, timeout=240):
    require_bpy()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "blender_addon.batch", *args]
    return subprocess.run(cmd, cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=timeout)


READ_BACK = """
from blender_addon import compat, reading
bpy.ops.wm.open_mainfile(filepath=PARAMS["blend"])
scene = bpy.context.scene
ob = bpy.data.objects[PARAMS.get("armature", "ZeroEGGS")]
act = ob.animation_data.action
m = reading.action_to_motion(ob, act)
np.savez(PARAMS["npz"], rot=m.rotations, root=m.root_positions)
strips = [[s.name, s.frame_final_start, s.frame_final_end] for s in compat.sequencer_strips(scene) if s.type == "SOUND"]
emit({"action": act.name, "actions": sorted(a.name for a in bpy.data.actions), "range": [scene.frame_start, scene.frame_end],
      "strips": strips, "fps": compat.scene_fps(scene), "objects": sorted(o.name for o in bpy.data.objects),
      "keys_from": reading.action_frame_range(act)[0]})
"""


def _quat_err(a, b):
    return float(np.abs(np.abs(np.sum(a * b, axis=-1)) - 1.0).max())


@pytest.mark.parametrize("model", ["ckpt", "ckpt_paper"])
def test_batch_builds_a_scene_equal_to_the_cli(assets, tmp_path, model):  # noqa: F811
    """The same job gives the same keys as the CLI's BVH, also for the paper's layout (pretrained AST on the fbank)."""
    from gesture_core.bvh import read_bvh
    from gesture_core.cli import main as cli_main

    cli_bvh = tmp_path / "cli.bvh"
    common = ["--audio", assets["wav"], "--style", assets["bvh"], "--checkpoint", assets[model], "--seed", "3"]
    assert cli_main(["generate", *common, "--out", str(cli_bvh), "--quiet"]) == 0
    out = tmp_path / "out.blend"
    png = tmp_path / "sheet.png"
    proc = _batch([*common, "--out", str(out), "--preview", str(png)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert out.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    info = run_blender(READ_BACK, tmp_path, blend=str(out), npz=str(tmp_path / "keys.npz"))
    assert info["action"] == "speech_style_s3" and info["fps"] == 60.0
    strip = audio_mode() == "STRIP"  # else a bpy without Audaspace: keyed from the file, no strip, a note says so
    assert info["strips"] == ([["speech", 1, 121]] if strip else []) and info["range"] == [1, 120]  # 2 s at 60 fps
    assert ("no sound strip was added" in proc.stdout) != strip and info["keys_from"] == 1
    keyed = np.load(tmp_path / "keys.npz")
    ref = read_bvh(cli_bvh)
    assert keyed["rot"].shape == ref.rotations.shape
    assert _quat_err(keyed["rot"], ref.rotations) < 1e-5  # BVH stores degrees with 6 decimals
    assert np.abs(keyed["root"] - ref.root_positions).max() < 1e-3


@pytest.mark.slow
def test_blender_P_form_on_an_existing_scene_with_csv(assets, tmp_path):  # noqa: F811
    """Emulates `blender -b scene.blend -P blender_addon/batch.py -- ...`: the file open, the script run as __main__."""
    jobs = tmp_path / "jobs.csv"
    jobs.write_text("seed,action,label\n5,take_a,\n6,take_b,\n")
    scene = tmp_path / "scene.blend"
    out = tmp_path / "out.blend"
    body = """
import runpy
from blender_addon import armature, compat
bpy.ops.import_anim.bvh(filepath=PARAMS["bvh"], update_scene_fps=True)
style = bpy.context.active_object
style.animation_data.action.name = "StyleTake"
ob = armature.create_zeggs_armature(bpy.context)
ob.name = "Rig"
bpy.context.view_layer.objects.active = ob
audio = []
if PARAMS["audio"] == "STRIP":
    compat.new_sound_strip(bpy.context.scene, "Speech", PARAMS["wav"], 1, 11)
else:  # no Audaspace: the scene cannot hold a strip, so the audio comes from the command line
    audio = ["--audio", PARAMS["wav"], "--frame-start", "11"]
bpy.context.scene.frame_start, bpy.context.scene.frame_end = 3, 90
bpy.ops.wm.save_as_mainfile(filepath=PARAMS["scene"])
bpy.ops.wm.open_mainfile(filepath=PARAMS["scene"])
sys.argv = ["blender", "-b", PARAMS["scene"], "-P", PARAMS["script"], "--", "--style-action", "StyleTake",
            "--armature", "Rig", "--csv", PARAMS["csv"], "--out", PARAMS["out"], "--checkpoint", PARAMS["ckpt"], *audio]
try:
    runpy.run_path(PARAMS["script"], run_name="__main__")
    code = 0
except SystemExit as e:
    code = e.code
emit({"code": code})
"""
    res = run_blender(body, tmp_path, scene=str(scene), out=str(out), csv=str(jobs), audio=audio_mode(),
                      script=str(REPO / "blender_addon" / "batch.py"), **assets)  # fmt: skip
    assert res["code"] == 0
    info = run_blender(READ_BACK, tmp_path, blend=str(out), npz=str(tmp_path / "k.npz"), armature="Rig")
    assert info["action"] == "take_b" and {"take_a", "take_b", "StyleTake"} <= set(info["actions"])
    if audio_mode() == "STRIP":
        assert info["strips"] == [["Speech", 11, 11 + 120]]  # the scene's own strip was used, no new one added
    else:
        assert info["strips"] == []  # no Audaspace: keyed from --audio at --frame-start
    assert info["keys_from"] == 11
    assert info["range"] == [3, 90]  # an existing scene keeps its frame range
    assert np.load(tmp_path / "k.npz")["rot"].shape[0] == 120


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--audio", "missing.wav", "--label", "x"], "missing.wav"),
        (["--audio", "{wav}", "--style", "nothere.bvh"], "nothere.bvh"),
        (["--audio", "{wav}", "--label", "no_such_label"], "no_such_label"),
        (["--audio", "{wav}", "--style", "{bvh}", "--style-range", "100", "400"], "outside"),
        (["--audio", "{broken}", "--style", "{bvh}"], "broken.wav"),
        (["--audio", "{wav}", "--style", "{bvh}", "--beat-guidance", "2"], "unrecognized arguments: --beat-guidance 2"),
        (["--audio", "{wav}", "--style", "{bvh}", "--end-t", "1000"], "end_t must be a whole timestep in [0, 999]"),
        (["--audio", "{wav}", "--style", "{bvh}", "--retime", "0.7"], "retime must be a number of seconds from 0"),
        (["--audio", "{wav}", "--style", "{bvh}", "--smooth", "11"], "smooth must be a number of frames in [0, 10]"),
        (["--audio", "{wav}", "--style", "{bvh}", "--steps", "many"], "--steps must be an integer, got 'many'"),
        (["--audio", "{wav}", "--style", "{bvh}", "--preview-video", "v.avi"], "v.avi: the preview video must end in .mp4"),
        (["--audio", "{wav}", "--style", "{bvh}", "--preview-video", "no/v.mp4"], "does not exist"),
    ],
)
def test_batch_errors_are_one_line(assets, tmp_path, extra, needle):  # noqa: F811
    args = [a.format(**assets) for a in extra] + ["--checkpoint", assets["ckpt"], "--out", str(tmp_path / "o.blend")]
    proc = _batch(args, tmp_path)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("speech-gestures batch:")]
    assert proc.returncode == 2, proc.stderr[-1500:]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr
    assert not Path(tmp_path / "o.blend").exists()


def test_contact_sheet_png_roundtrip(tmp_path):
    """The tiny PNG writer produces a file a standard decoder reads back pixel for pixel."""
    plt = pytest.importorskip("matplotlib.pyplot")
    from blender_addon import batch  # importable without bpy: batch imports bpy only inside run()
    from gesture_core import rotations as rot
    from gesture_core.skeleton import zeggs

    sk = zeggs()
    _, wp = rot.forward_kinematics(rot.quat_identity((5, sk.n_joints)), np.broadcast_to(sk.offsets, (5, sk.n_joints, 3)), sk.parents)
    img = batch.contact_sheet(wp, sk.parents, n_cells=5, cols=3, cell=64)
    assert img.shape == (128, 192, 3) and (img < 255).any()
    batch.write_png(tmp_path / "s.png", img)
    back = (plt.imread(tmp_path / "s.png")[..., :3] * 255).round().astype(np.uint8)
    assert np.array_equal(back, img)


def test_batch_animates_an_imported_fbx_character(assets, tmp_path, zeggs_dir):  # noqa: F811
    """--character: the LaForge FBX rig (T-pose rest, 0.01 scale) gets the same motion as the CLI's BVH."""
    from gesture_core.bvh import read_bvh
    from gesture_core.cli import main as cli_main

    common = ["--audio", assets["wav"], "--style", assets["bvh"], "--checkpoint", assets["ckpt"], "--seed", "4"]
    assert cli_main(["generate", *common, "--out", str(tmp_path / "cli.bvh"), "--quiet"]) == 0
    out = tmp_path / "laforge.blend"
    proc = _batch([*common, "--character", str(zeggs_dir / "LaForgeFemale.fbx"), "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # what was imported, said once; the importer's 75 identical warnings counted, not printed
    assert "imported LaForgeFemale.fbx: armature" in proc.stdout and "(75 bones)" in proc.stdout
    assert "75 x \"User property type 'Short' is not supported\"" in proc.stdout
    assert (proc.stdout + proc.stderr).count("is not supported") == 1
    body = READ_BACK.replace('PARAMS.get("armature", "ZeroEGGS")',
                             '[o.name for o in bpy.data.objects if o.type == "ARMATURE"][0]')
    info = run_blender(body, tmp_path, blend=str(out), npz=str(tmp_path / "keys.npz"))
    assert any(o != info["objects"][0] for o in info["objects"])  # the mesh came along with the rig
    keyed, ref = np.load(tmp_path / "keys.npz"), read_bvh(tmp_path / "cli.bvh")
    assert info["fps"] == 60.0 and info["range"] == [1, 120]
    assert _quat_err(keyed["rot"], ref.rotations) < 1e-5


def test_batch_character_errors(assets, tmp_path):  # noqa: F811
    proc = _batch(["--audio", assets["wav"], "--label", "Neutral", "--checkpoint", assets["ckpt"],
                   "--character", str(tmp_path / "missing.fbx"), "--out", str(tmp_path / "o.blend")], tmp_path)
    assert proc.returncode == 2 and "missing.fbx: character file does not exist" in proc.stderr
    assert not (tmp_path / "o.blend").exists()
