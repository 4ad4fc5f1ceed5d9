"""Generate operator end to end in headless Blender: keys, scene safety, frame rates, paths, bad input, backends.

Blender runs in a subprocess (tests/blender/runner.py), so pytest never imports bpy. The model is a
tiny random-weight checkpoint saved through gesture_core.checkpoint.save_checkpoint.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from .runner import audio_mode, require_sound_strips, run_blender

pytestmark = pytest.mark.blender

TESTS = Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """A tiny checkpoint, 2 s of speech-like audio (44.1 kHz), a 150-frame style BVH, a corrupt 'wav'."""
    import soundfile as sf
    from test_checkpoint import make_tiny
    from test_generate import gesture_motion

    from gesture_core.bvh import write_bvh

    d = tmp_path_factory.mktemp("assets")
    ckpt, *_ = make_tiny(d / "tiny.safetensors")
    make_tiny(d / "paper_layout.safetensors", **PAPER_LAYOUT)
    sr = 44100
    t = np.arange(int(2.0 * sr)) / sr
    wave = 0.3 * np.clip(np.sin(2 * np.pi * 3 * t), 0, None) ** 2 * np.sin(2 * np.pi * 180 * t)
    sf.write(d / "speech.wav", wave.astype(np.float32), sr)
    write_bvh(gesture_motion(150, sway=5.0), d / "style.bvh")
    (d / "broken.wav").write_bytes(b"RIFF\x10\x00\x00\x00WAVEjunkjunkjunk")
    return {k: str(d / v) for k, v in
            dict(ckpt="tiny.safetensors", wav="speech.wav", bvh="style.bvh", broken="broken.wav",
                 ckpt_paper="paper_layout.safetensors").items()}  # fmt: skip


# the paper preset's audio layout on the tiny model: the pretrained AST reads the 100 fps fbank of the waveform
PAPER_LAYOUT = dict(ast_pretrained=True, ast_mel_bins=128, ast_patch=(16, 16), ast_stride=(10, 10), ast_frames=64,
                    ast_hidden=32, ast_heads=2)


# Shared scene: the style BVH imported with Blender's importer, our ZeroEGGS armature with a user action,
# an unrelated object, a sound strip; helpers to snapshot the file and to read keys back.
SETUP = """
import os
import blender_addon
from blender_addon import armature, backend, compat, keying, operators, properties
from gesture_core.errors import GestureError
blender_addon.register()
import atexit
atexit.register(blender_addon.unregister)
os.environ["SPEECH_GESTURES_CHECKPOINT"] = PARAMS["ckpt"]
ctx = bpy.context
scene = ctx.scene

def build(fps=30, fps_base=1.0, strip_at=10, trim=0, audio="STRIP"):
    # audio "STRIP": a sound strip at strip_at (returned); "FILE": the audio file keyed from strip_at (None returned)
    scene.render.fps, scene.render.fps_base = fps, fps_base
    scene.frame_start, scene.frame_end = 5, 77
    bpy.ops.import_anim.bvh(filepath=PARAMS["bvh"], update_scene_fps=False)
    style_ob = ctx.active_object
    ob = armature.create_zeggs_armature(ctx)
    ob.location = (1.0, 0.0, 0.0)
    ob.keyframe_insert("location", frame=1)
    ob.animation_data.action.name = "UserAction"
    bpy.data.objects.new("Other", None)
    scene.collection.objects.link(bpy.data.objects["Other"])
    ctx.view_layer.objects.active = ob
    s = scene.gesture_settings
    s.style_action = style_ob.animation_data.action
    if audio == "FILE":
        s.audio_source, s.audio_file, s.audio_start = "FILE", PARAMS["wav"], strip_at
        return ob, style_ob, None
    strip = compat.new_sound_strip(scene, "Speech", PARAMS["wav"], 1, strip_at)
    if trim:
        strip.frame_offset_start = trim
    return ob, style_ob, strip

def snapshot():
    acts = {}
    for a in bpy.data.actions:
        fcs = compat.action_fcurves(a)
        acts[a.name] = [(fc.data_path, fc.array_index, len(fc.keyframe_points),
                         round(float(sum(k.co[1] for k in fc.keyframe_points)), 5)) for fc in fcs]
    objs = {}
    for o in bpy.data.objects:
        ad = o.animation_data
        objs[o.name] = (tuple(round(v, 6) for v in o.matrix_world.translation),
                        ad.action.name if ad and ad.action else None, len(ad.nla_tracks) if ad else 0)
    return {"actions": acts, "objects": objs, "range": [scene.frame_start, scene.frame_end],
            "n_actions": len(bpy.data.actions)}

def keys_of(action, ob):
    out = {}
    for fc in compat.action_fcurves(action, ob=ob):
        co = np.empty(2 * len(fc.keyframe_points), np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co.reshape(-1, 2)
    return out

def key_errors(keys, ob, m, fps):
    # largest key errors (quaternion, cm) against motion m resampled to fps and converted to ob's pose
    r, p = keying.resample(m.rotations, m.root_positions, m.fps, fps)
    basis, loc = armature.rig_conversion(ob).to_pose(r, p)
    err_rot = max(float(np.abs(keys[(keying.ROT_PATH.format(n), i)][:, 1] - basis[:, j, i]).max())
                  for j, n in enumerate(armature.zeggs().names) for i in range(4))
    err_loc = max(float(np.abs(keys[(keying.LOC_PATH.format("Hips"), i)][:, 1] - loc[:, i]).max()) for i in range(3))
    return err_rot, err_loc


def run_op():
    try:
        res = bpy.ops.gesture.generate()
        return sorted(res), None
    except RuntimeError as e:
        return ["CANCELLED"], " ".join(str(e).split())
"""


@pytest.mark.parametrize("model", ["tiny", "paper layout"])
def test_generate_operator_keys_the_strip(assets, tmp_path, model):
    """A trimmed sound strip drives the model (its fbank too, for the paper's pretrained-AST layout); keys equal the
    job run directly, and nothing else in the scene changes."""
    require_sound_strips()
    if model == "paper layout":
        assets = {**assets, "ckpt": assets["ckpt_paper"]}
    body = (
        SETUP
        + """
ob, style_ob, strip = build(fps=30, strip_at=10, trim=6)
before = snapshot()
res, err = run_op()
after = snapshot()
new = [n for n in after["actions"] if n not in before["actions"]]
act = ob.animation_data.action
keys = keys_of(act, ob)
# expected: the same job run directly, resampled to the scene rate and converted to the rig's pose
prep = operators.prepare_job(ctx, **{**properties.keywords(scene.gesture_settings)})
m = operators.fit_to_scene_frames(backend.run_job(prep.job)[0], prep.n_frames, 30.0)
err_rot, err_loc = key_errors(keys, ob, m, 30.0)
frames = sorted({tuple(v[:, 0]) for v in keys.values()})
emit({"res": res, "err": err, "new": new, "n_fc": len(keys), "frames": [float(frames[0][0]), float(frames[0][-1]), len(frames[0])],
      "n_frame_sets": len(frames), "strip": [strip.frame_final_start, strip.frame_final_end],
      "err_rot": err_rot, "err_loc": err_loc, "user_kept": before["actions"]["UserAction"] == after["actions"]["UserAction"],
      "other": before["objects"]["Other"] == after["objects"]["Other"],
      "style_kept": before["actions"][style_ob.animation_data.action.name] == after["actions"][style_ob.animation_data.action.name],
      "range": after["range"], "offset": prep.job.audio_offset, "action_name": act.name})
"""
    )
    out = run_blender(body, tmp_path, **assets)
    assert out["res"] == ["FINISHED"], out["err"]
    assert out["new"] == [out["action_name"]] and out["action_name"].startswith("speech_style_s0")
    assert out["n_fc"] == 75 * 4 + 3  # rotation quaternion of every bone + the Hips location
    assert out["n_frame_sets"] == 1
    start, end = out["strip"]
    assert start == 16 and out["frames"] == [start, end - 1, end - start]  # every scene frame of the trimmed strip
    assert out["offset"] == pytest.approx(6 / 30)
    assert out["err_rot"] < 1e-5 and out["err_loc"] < 1e-3
    assert out["user_kept"] and out["other"] and out["style_kept"]
    assert out["range"] == [5, 77]


def test_generate_operator_keys_an_audio_file(assets, tmp_path):
    """Audio source "File" (no sound strip: runs on every bpy, Audaspace or not): keys from audio_start on."""
    body = (
        SETUP
        + """
ob, style_ob, _ = build(fps=30, strip_at=10, audio="FILE")
before = snapshot()
res, err = run_op()
after = snapshot()
new = [n for n in after["actions"] if n not in before["actions"]]
act = ob.animation_data.action
keys = keys_of(act, ob)
prep = operators.prepare_job(ctx, **properties.keywords(scene.gesture_settings))
m = backend.run_job(prep.job)[0]  # the same job run directly: keyed as is (no strip length to fit), resampled to 30 fps
err_rot, err_loc = key_errors(keys, ob, m, 30.0)
frames = sorted({tuple(v[:, 0]) for v in keys.values()})
# a '//' path relative to the saved .blend resolves to the same file
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(PARAMS["tmp"], "scene.blend"))
scene.gesture_settings.audio_file = bpy.path.relpath(PARAMS["wav"])
rel = [scene.gesture_settings.audio_file.startswith("//"),
       operators.prepare_job(ctx, **properties.keywords(scene.gesture_settings)).job.audio_path == os.path.normpath(PARAMS["wav"])]
emit({"res": res, "err": err, "new": new, "n_fc": len(keys), "frames": [float(frames[0][0]), float(frames[0][-1]), len(frames[0])],
      "n_frame_sets": len(frames), "err_rot": err_rot, "err_loc": err_loc, "n_strips": len(compat.sequencer_strips(scene)),
      "user_kept": before["actions"]["UserAction"] == after["actions"]["UserAction"],
      "other": before["objects"]["Other"] == after["objects"]["Other"], "range": after["range"], "rel": rel,
      "job": [prep.job.audio_offset, prep.job.audio_duration, prep.n_frames], "action_name": act.name})
"""
    )
    out = run_blender(body, tmp_path, tmp=str(tmp_path), **assets)
    assert out["res"] == ["FINISHED"], out["err"]
    assert out["new"] == [out["action_name"]] and out["action_name"].startswith("speech_style_s0")
    assert out["n_strips"] == 0 and out["job"] == [0.0, None, None]  # the whole file, nothing from a strip
    assert out["n_fc"] == 75 * 4 + 3 and out["n_frame_sets"] == 1
    assert out["frames"] == [10, 10 + 60 - 1, 60]  # 2 s of audio at 30 fps from the start frame
    assert out["err_rot"] < 1e-5 and out["err_loc"] < 1e-3
    assert out["user_kept"] and out["other"] and out["range"] == [5, 77]
    assert out["rel"] == [True, True]


def test_thread_runner_cancel_and_takes(assets, tmp_path):
    body = (
        SETUP
        + """
import time
ob, style_ob, strip = build(fps=24, audio=PARAMS["audio"])
s = scene.gesture_settings
s.takes, s.seed, s.push_to_nla = 2, 7, True
kw = properties.keywords(s)
before = snapshot()
# cancelled mid-run (after the first diffusion step): nothing changes
prep = operators.prepare_job(ctx, **kw)
runner = backend.Runner(prep.job, backend.choose_backend()).start()
t0 = time.time()
while runner.done == 0 and runner.busy and time.time() - t0 < 60:
    time.sleep(0.01)
runner.cancel(); runner.join(60)
msgs = []
res_cancel = operators.finish(ctx, lambda k, m: msgs.append(m), prep, runner)
mid = snapshot()
# a worker failure (the audio vanished after prepare): nothing changes either
prep_f = operators.prepare_job(ctx, **kw)
prep_f.job.audio_path = PARAMS["broken"]
rf = backend.Runner(prep_f.job, backend.choose_backend()).start(); rf.join(60)
res_fail = operators.finish(ctx, lambda k, m: msgs.append(m), prep_f, rf)
mid2 = snapshot()
# two takes in a worker thread, pushed to the NLA
prep2 = operators.prepare_job(ctx, **kw)
r2 = backend.Runner(prep2.job, backend.choose_backend()).start(); r2.join(120)
res_ok = operators.finish(ctx, lambda k, m: msgs.append(m), prep2, r2)
after = snapshot()
tracks = [t.strips[0].action.name for t in ob.animation_data.nla_tracks]
emit({"cancel": [sorted(res_cancel), runner.state], "fail": [sorted(res_fail), rf.state], "ok": [sorted(res_ok), r2.state],
      "same_after_cancel": before == mid, "same_after_fail": before == mid2, "msgs": msgs, "tracks": tracks,
      "frac": r2.fraction, "user_in_file": "UserAction" in bpy.data.actions, "range": after["range"]})
"""
    )
    out = run_blender(body, tmp_path, audio=audio_mode(), **assets)
    assert out["cancel"] == [["CANCELLED"], "cancelled"]
    assert out["fail"] == [["CANCELLED"], "failed"] and "broken.wav" in out["msgs"][1]
    assert out["same_after_cancel"] and out["same_after_fail"]
    assert out["ok"] == [["FINISHED"], "done"], out["msgs"]
    assert [t.rsplit("_s", 1)[1] for t in out["tracks"]] == ["7", "8"]
    assert out["frac"] == 1.0 and out["user_in_file"] and out["range"] == [5, 77]


@pytest.mark.slow
def test_frame_rates_relative_and_packed_sounds(assets, tmp_path):
    require_sound_strips()
    body = (
        SETUP
        + """
import shutil
ob, style_ob, strip = build(fps=30, strip_at=3)
res = {}
for fps, base in [(24, 1.0), (25, 1.0), (50, 1.0), (60, 1.0), (30000, 1001.0)]:
    scene.render.fps, scene.render.fps_base = fps, base
    strip.frame_start = 3  # re-derive the strip length at the new rate is Blender's job; we follow its frames
    prep = operators.prepare_job(ctx, **properties.keywords(scene.gesture_settings))
    r = backend.Runner(prep.job, backend.choose_backend()).run_here()
    made = operators.apply_result(ctx, prep, r.result)
    fc = compat.action_fcurves(made[0].action, ob=ob)[0]
    res[f"{fps}/{base:g}"] = [float(fc.keyframe_points[0].co[0]), float(fc.keyframe_points[-1].co[0]), len(fc.keyframe_points),
                               strip.frame_final_start, strip.frame_final_end]
# '//' relative path after saving the file next to a copy of the audio
blend = os.path.join(PARAMS["tmp"], "scene.blend")
shutil.copy(PARAMS["wav"], os.path.join(PARAMS["tmp"], "speech_rel.wav"))
strip.sound.filepath = os.path.join(PARAMS["tmp"], "speech_rel.wav")
bpy.ops.wm.save_as_mainfile(filepath=blend, relative_remap=True)
strip.sound.filepath = "//speech_rel.wav"
prep = operators.prepare_job(ctx, **properties.keywords(scene.gesture_settings))
rel = [prep.job.audio_path, os.path.isfile(prep.job.audio_path)]
# packed: the file is gone, the sound lives in the .blend
strip.sound.pack()
os.remove(os.path.join(PARAMS["tmp"], "speech_rel.wav"))
prep = operators.prepare_job(ctx, **properties.keywords(scene.gesture_settings))
r = backend.Runner(prep.job, backend.choose_backend()).run_here()
tmp_dir = prep.job.temp_dir
prep.job.cleanup()
packed = [r.state, tmp_dir is not None and not os.path.exists(tmp_dir)]
emit({"rates": res, "rel": rel, "packed": packed})
"""
    )
    out = run_blender(body, tmp_path, tmp=str(tmp_path), **assets)
    for key, (k0, k1, n, s0, s1) in out["rates"].items():
        assert (k0, k1, n) == (s0, s1 - 1, s1 - s0), key
    assert out["rel"][1] and Path(out["rel"][0]).name == "speech_rel.wav"
    assert out["packed"] == ["done", True]


@pytest.mark.parametrize("audio", ["STRIP", "FILE"])
def test_bad_input_reports_and_changes_nothing(assets, tmp_path, audio):
    if audio == "STRIP":
        require_sound_strips()
    body = (
        SETUP
        + """
ob, style_ob, strip = build(audio=PARAMS["audio"])
s = scene.gesture_settings
cases = {}
def case(name, setup, undo):
    setup()
    before = snapshot()
    res, err = run_op()
    cases[name] = [res, err, before == snapshot()]
    undo()

# wrong armature: a 2-bone rig is active
def wrong():
    global other_arm
    data = bpy.data.armatures.new("Small")
    other_arm = bpy.data.objects.new("Small", data)
    scene.collection.objects.link(other_arm)
    ctx.view_layer.objects.active = other_arm
    bpy.ops.object.mode_set(mode="EDIT")
    for n in ("Hips", "Spine"):
        b = data.edit_bones.new(n); b.tail = (0, 1, 0)
    bpy.ops.object.mode_set(mode="OBJECT")
def unwrong():
    bpy.data.objects.remove(other_arm); ctx.view_layer.objects.active = ob
case("wrong_armature", wrong, unwrong)

def noarm():
    for o in (ob, style_ob):
        for c in o.users_collection: c.objects.unlink(o)
    ctx.view_layer.objects.active = None
def unnoarm():
    scene.collection.objects.link(ob); scene.collection.objects.link(style_ob); ctx.view_layer.objects.active = ob
case("no_armature", noarm, unnoarm)

if strip is not None:
    case("muted_strip", lambda: setattr(strip, "mute", True), lambda: setattr(strip, "mute", False))
    def zero(): strip.frame_offset_end = strip.frame_duration
    case("zero_strip", zero, lambda: setattr(strip, "frame_offset_end", 0))
    path = strip.sound.filepath
    def missing(): strip.sound.filepath = PARAMS["wav"] + ".gone.wav"
    case("missing_audio", missing, lambda: setattr(strip.sound, "filepath", path))
    def broken(): strip.sound.filepath = PARAMS["broken"]
    case("unreadable_audio", broken, lambda: setattr(strip.sound, "filepath", path))
else:
    restore = lambda: setattr(s, "audio_file", PARAMS["wav"])
    case("missing_audio", lambda: setattr(s, "audio_file", PARAMS["wav"] + ".gone.wav"), restore)
    case("unreadable_audio", lambda: setattr(s, "audio_file", PARAMS["broken"]), restore)
    case("no_audio_file", lambda: setattr(s, "audio_file", ""), restore)

style = s.style_action
empty = bpy.data.actions.new("EmptyAction")
case("empty_style", lambda: setattr(s, "style_action", empty), lambda: setattr(s, "style_action", style))
other = bpy.data.objects["Other"]
other.keyframe_insert("location", frame=1); other.keyframe_insert("location", frame=200)
foreign = other.animation_data.action
case("non_zeggs_style", lambda: setattr(s, "style_action", foreign), lambda: setattr(s, "style_action", style))
def rng(): s.style_use_range, s.style_frame_start, s.style_frame_end = True, 100, 400
case("range_outside", rng, lambda: setattr(s, "style_use_range", False))
def short(): s.style_use_range, s.style_frame_start, s.style_frame_end = True, 1, 20
case("range_too_short", short, lambda: setattr(s, "style_use_range", False))
def nock(): os.environ["SPEECH_GESTURES_CHECKPOINT"] = PARAMS["ckpt"] + ".nothere.safetensors"
case("missing_checkpoint", nock, lambda: os.environ.__setitem__("SPEECH_GESTURES_CHECKPOINT", PARAMS["ckpt"]))
def label(): s.style_source = "LABEL"
case("label_ok_check", label, lambda: setattr(s, "style_source", "ACTION"))

# the panel, drawn into a layout that records what it is given (headless Blender draws no UI)
import types
from blender_addon import panels
class Recorder:
    def __init__(self, log, parent=None):
        self.log, self.parent, self.enabled, self.scale_y = log, parent, True, 1.0
    def child(self, *a, **k):
        return Recorder(self.log, self)
    box = row = column = child
    def live(self):
        return self.enabled and (self.parent is None or self.parent.live())
    def prop(self, obj, name, text=None, **k):
        self.log.append([name, text, self.live()])
    def label(self, text="", icon="NONE"):
        pass
    def operator(self, idname, **k):
        pass
def draw():
    log = []
    for panel in panels.classes:  # the main panel and its sub-panels
        panel.draw(types.SimpleNamespace(layout=Recorder(log)), ctx)
    return {name: [text, live] for name, text, live in log}
cases["subpanels"] = {p.bl_idname: [getattr(p, "bl_parent_id", None), sorted(getattr(p, "bl_options", ()))]
                      for p in panels.classes}
cases["no_tooltip"] = [p.identifier for p in properties.GESTURE_PG_settings.bl_rna.properties
                       if p.identifier not in ("rna_type", "name") and not p.description.strip()]
s.guidance, s.end_t, s.retime, s.smooth = 2.0, 30, 0.2, 1.5
own = {}
for use in (True, False):
    s.use_model_guidance = use
    o = properties.keywords(s)["options"]
    own[str(use)] = {"drawn": draw(), "keywords": o.guidance, "end_t": o.end_t, "retime": o.retime, "smooth": o.smooth}
s.use_model_guidance, s.guidance, s.end_t, s.retime, s.smooth = True, 1.0, 0, 0.0, 0.0
cases["panel"] = own
emit(cases)
"""
    )
    out = run_blender(body, tmp_path, audio=audio, **assets)
    strip_cases = {"muted_strip": "muted", "zero_strip": "zero length"}
    file_cases = {"no_audio_file": "no audio file given"}
    want = {
        **(strip_cases if audio == "STRIP" else file_cases),
        "wrong_armature": "Small",
        "no_armature": "no armature",
        "missing_audio": "not found",
        "unreadable_audio": "broken.wav",
        "empty_style": "EmptyAction",
        "non_zeggs_style": "none of the 75 ZeroEGGS bones",
        "range_outside": "outside",
        "range_too_short": "need at least 60",
        "missing_checkpoint": "nothere",
    }
    panel = out.pop("panel")
    # Blender's conventions: the sampling and guidance settings in sub-panels, collapsed; a tooltip on every field
    assert out.pop("subpanels") == {"GESTURE_PT_main": [None, []],
                                    "GESTURE_PT_sampling": ["GESTURE_PT_main", ["DEFAULT_CLOSED"]],
                                    "GESTURE_PT_guidance": ["GESTURE_PT_main", ["DEFAULT_CLOSED"]]}
    assert out.pop("no_tooltip") == []
    on, off = panel["True"], panel["False"]
    assert on["drawn"]["use_model_guidance"][0] == "Model's Guidance (off)"  # the tiny model recommends none
    assert on["keywords"] is None and off["keywords"] == 2.0  # None: generation takes the model's scale
    assert on["end_t"] is None and off["end_t"] == 30  # ... and its chain end
    assert on["retime"] is None and off["retime"] == pytest.approx(0.2)  # ... and its retiming
    assert on["smooth"] is None and off["smooth"] == pytest.approx(1.5)  # ... and its smoothing
    for name in ("guidance", "end_t", "retime", "smooth"):  # greyed while the model's are used
        assert on["drawn"][name][1] is False and off["drawn"][name][1] is True, name
    assert on["drawn"]["seed"][1] is True and on["drawn"]["steps"][1] is True
    assert set(out) == set(want) | {"label_ok_check"}
    for name, needle in want.items():
        res, err, unchanged = out[name]
        assert res == ["CANCELLED"] and err and needle in err, (name, err)
        assert unchanged, name
    assert "missing" in out["wrong_armature"][1] or "bones" in out["wrong_armature"][1]
    assert out["label_ok_check"][0] == ["FINISHED"], out["label_ok_check"]  # the tiny checkpoint's first label


@pytest.mark.slow
def test_subprocess_backend_matches_in_process(assets, tmp_path):
    body = (
        SETUP
        + """
ob, style_ob, strip = build(fps=60, audio=PARAMS["audio"])
kw = properties.keywords(scene.gesture_settings)
prep = operators.prepare_job(ctx, **kw)
a = backend.Runner(prep.job, backend.choose_backend()).run_here()
sub = backend.choose_backend(PARAMS["python"], prefer_subprocess=True)
seen = []
def prog(d, t): seen.append((d, t))
motions = backend.run_subprocess(prep.job, PARAMS["python"], prog)
bad = backend.choose_backend("/nonexistent/python", prefer_subprocess=True)
os.environ["SPEECH_GESTURES_SUBPROCESS"] = "1"
os.environ["SPEECH_GESTURES_PYTHON"] = PARAMS["python"]
res, err = run_op()
emit({"kind": sub.kind, "diff": float(np.abs(a.result[0].rotations - motions[0].rotations).max()),
      "progress": [seen[0], seen[-1]] if seen else None, "bad": [bad.kind, bad.detail, bad.advice()], "op": [res, err]})
"""
    )
    out = run_blender(body, tmp_path, python=sys.executable, audio=audio_mode(), **assets)
    assert out["kind"] == "subprocess"
    assert out["diff"] < 1e-6
    assert out["progress"][-1][0] == out["progress"][-1][1]
    assert out["bad"][0] is None and "no such file" in out["bad"][1] and "pip install torch" in out["bad"][2]
    assert out["op"] == [["FINISHED"], None]


def test_backend_constants_match_gesture_core():
    """backend repeats gesture_core values so the panel works without torch; they must agree."""
    from blender_addon import backend  # no bpy needed
    from gesture_core.checkpoint import DEFAULT_CHECKPOINT
    from gesture_core.generate import MIN_STYLE_FRAMES

    assert backend.default_checkpoint() == DEFAULT_CHECKPOINT
    assert backend.STYLE_MIN_FRAMES == MIN_STYLE_FRAMES


def test_the_panel_reads_labels_and_guidance_from_the_checkpoint_json(tmp_path):
    """What the panel shows comes from the JSON (no torch), follows a rewritten JSON, and falls back quietly."""
    import json
    import os

    from test_checkpoint import make_tiny

    from blender_addon import backend
    from gesture_core.skeleton import zeggs_labels

    ckpt, *_ = make_tiny(tmp_path / "m.safetensors")
    sidecar = ckpt.with_suffix(".json")
    assert backend.checkpoint_labels(ckpt) == zeggs_labels()[:3]
    assert backend.checkpoint_recommendation(ckpt, "guidance") == 1.0
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "labels": ["Calm"], "sampling": {"guidance": 2.0}}))
    st = sidecar.stat()
    os.utime(sidecar, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later save, even on a coarse clock
    assert backend.checkpoint_labels(ckpt) == ["Calm"]
    assert backend.checkpoint_recommendation(ckpt, "guidance") == 2.0
    sidecar.write_text("{broken")
    os.utime(sidecar, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    assert backend.checkpoint_labels(ckpt) == [] and backend.checkpoint_recommendation(ckpt, "guidance") == 1.0
    assert backend.checkpoint_labels(tmp_path / "absent.safetensors") == []


def test_job_files_round_trip(tmp_path):
    """What the subprocess backend writes is what it reads: motions, ranges, labels, numbers, sampling options."""
    from test_generate import gesture_motion

    from blender_addon import backend
    from gesture_core.sampling import SamplingOptions

    options = SamplingOptions(sampler="ddim", steps=7, guidance=2.0, end_t=40, retime=0.2, smooth=1.5, temperature=0.5)
    job = backend.WorkerJob(audio_path="a.wav", style=backend.StyleSource(motion=gesture_motion(70), name="take"),
                      blend=backend.StyleSource(label="calm", name="calm"), seeds=[4, 5], audio_offset=0.25,
                      audio_duration=1.5, options=options, checkpoint="c.safetensors")  # fmt: skip
    back = backend.job_from_file(backend.job_to_files(job, tmp_path))
    assert back.seeds == [4, 5] and back.audio_offset == 0.25 and back.audio_duration == 1.5
    assert back.options == options
    plain = backend.WorkerJob(audio_path="a.wav", style=backend.StyleSource(label="calm"))  # None: the model's, kept as None
    assert backend.job_from_file(backend.job_to_files(plain, tmp_path)).options == SamplingOptions()
    assert back.blend.label == "calm" and back.style.name == "take"
    assert np.array_equal(back.style.motion.rotations, job.style.motion.rotations)
    assert back.style.motion.skeleton.names == job.style.motion.skeleton.names


# setting: (the checkpoint's recommendation, a value it refuses and the message, the panel's text of the model's)
RECOMMENDED = {
    "end_t": (50, 1000, "end_t must be a whole timestep in [0, 999], got 1000 (rec.safetensors has 1000 diffusion steps)",
              "stop t 50"),
    "retime": (0.3, 0.7, "retime must be a number of seconds from 0 (off) to 0.5, got 0.7", "retime 0.3 s"),
    "smooth": (2.0, 11, "smooth must be a number of frames in [0, 10], got 11", "smooth 2"),
}


@pytest.mark.parametrize("key", list(RECOMMENDED))
def test_jobs_end_the_chain_and_retime_as_asked_or_as_the_model_recommends(tmp_path, key):
    """A job's end_t, retime and smooth reach generation as `gesture generate --end-t / --retime / --smooth` do; None
    is the checkpoint's, 0 is off, and a value out of range is refused before any work (from the JSON, no torch)."""
    import dataclasses

    import soundfile as sf
    from test_checkpoint import make_tiny
    from test_generate import gesture_motion, speech_like

    from blender_addon import backend
    from blender_addon.panels import _guidance_text
    from gesture_core.errors import ConfigError
    from gesture_core.generate import StyleSpec, generate
    from gesture_core.sampling import SamplingOptions

    value, bad, message, text = RECOMMENDED[key]
    ckpt, *_ = make_tiny(tmp_path / "rec.safetensors", sampling={key: value})
    plain, *_ = make_tiny(tmp_path / "plain.safetensors")
    sf.write(tmp_path / "s.wav", speech_like(3.0), 16000)
    style = gesture_motion(90)
    job = backend.WorkerJob(audio_path=str(tmp_path / "s.wav"), style=backend.StyleSource(motion=style, name="take"),
                      seeds=[3], options=SamplingOptions(steps=3), checkpoint=str(ckpt))  # fmt: skip
    kw = dict(checkpoint=str(ckpt), seed=3, steps=3)
    recommended = generate(str(tmp_path / "s.wav"), StyleSpec(clip=style), **kw)
    off = generate(str(tmp_path / "s.wav"), StyleSpec(clip=style), **{key: 0}, **kw)
    assert np.abs(off.rotations - recommended.rotations).max() > 1e-4
    np.testing.assert_allclose(backend.run_job(job)[0].rotations, recommended.rotations, atol=1e-6)
    job.options = dataclasses.replace(job.options, **{key: 0})
    np.testing.assert_allclose(backend.run_job(job)[0].rotations, off.rotations, atol=1e-6)

    def check(v):
        SamplingOptions(**{key: v}).validate(backend.model_sampling(ckpt))

    check(None)  # the model's own, which loading checks
    check(value)
    with pytest.raises(ConfigError, match=re.escape(message)):
        check(bad)
    # the panel shows the model's settings beside its guidance, read from the JSON without torch
    def read(path):
        return backend.checkpoint_recommendation(path, key)
    assert read(ckpt) == value and read(plain) == 0 and read(tmp_path / "absent.safetensors") == 0
    shown = _guidance_text(*(backend.checkpoint_recommendation(ckpt, k) for k in ("guidance", "end_t", "retime", "smooth")))
    assert shown == text
    assert _guidance_text(1.5, 0, 0.0) == "style 1.5" and _guidance_text(1.0, 0, 0.0) == "off"


def test_worker_operators_modal_path_applies_once_and_cancels_cleanly(assets, tmp_path):
    """The modal path that Blender's UI runs (invoke, then TIMER events until the worker is done), driven by hand with
    a window-manager stand-in: progress shown and ended, the timer removed, the take applied once (FINISHED, the one
    undo step); Esc stops the worker between diffusion steps, returns CANCELLED and leaves the scene as it was. Both
    worker operators are this one class with their own three steps."""
    body = (
        SETUP
        + """
import time
from blender_addon import regenerate

class WM:
    def __init__(self):
        self.calls, self.windows = [], []
    def progress_begin(self, a, b): self.calls.append("begin")
    def progress_update(self, v): self.calls.append("update")
    def progress_end(self): self.calls.append("end")
    def event_timer_add(self, dt, window=None): self.calls.append("timer"); return "T"
    def event_timer_remove(self, t): self.calls.append("untimer")
    def modal_handler_add(self, op): self.calls.append("handler")

class Ctx:
    def __init__(self, wm): self.window, self.window_manager = "W", wm
    def __getattr__(self, name): return getattr(bpy.context, name)

class Event:
    def __init__(self, kind): self.type = kind

class Driver(operators.WorkerOperator):
    prepare, run_now, complete = (staticmethod(f) for f in (operators.GESTURE_OT_generate.prepare,
                                  operators.GESTURE_OT_generate.run_now, operators.GESTURE_OT_generate.complete))
    def __init__(self): self.reports = []
    def report(self, kind, msg): self.reports.append((sorted(kind), msg))

def drive(first=None):
    wm = WM()
    c, op = Ctx(wm), Driver()
    started = op.invoke(c, None)
    res, events = None, [first] if first else []
    for _ in range(3000):
        r = op.modal(c, Event(events.pop(0) if events else "TIMER"))
        if r != {"PASS_THROUGH"}:
            res = r
            break
        time.sleep(0.01)
    return sorted(started), sorted(res), wm.calls, op.reports, operators.active_runner() is None

ob, style_ob, _ = build(fps=30, strip_at=10, audio="FILE")
before = snapshot()
esc = drive("ESC")
after_esc = snapshot()
done = drive()
after = snapshot()
emit({"esc": esc, "done": done, "esc_unchanged": before == after_esc,
      "new": [n for n in after["actions"] if n not in before["actions"]],
      "same_class": [operators.WorkerOperator in c.__mro__ for c in (operators.GESTURE_OT_generate,
                                                                       regenerate.GESTURE_OT_regenerate_range)]})
"""
    )
    out = run_blender(body, tmp_path, tmp=str(tmp_path), **assets)
    started, res, calls, reports, cleared = out["done"]
    assert started == ["RUNNING_MODAL"] and res == ["FINISHED"] and cleared, reports
    assert calls[:3] == ["begin", "timer", "handler"] and calls[-2:] == ["untimer", "end"] and "update" in calls
    assert len(out["new"]) == 1 and out["new"][0].startswith("speech_style_s0")
    started, res, calls, reports, cleared = out["esc"]
    assert started == ["RUNNING_MODAL"] and res == ["CANCELLED"] and cleared and calls[-2:] == ["untimer", "end"]
    assert out["esc_unchanged"]
    assert out["same_class"] == [True, True]
