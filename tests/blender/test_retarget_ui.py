"""Retargeting from the panel's path: the settings' keywords, prepare / run / finish as the Generate operator does,
the Bone Map sub-panel (failed rows marked) and its Save / Load preset operators."""

from __future__ import annotations

import json

import pytest

from .runner import run_blender
from .test_retarget import RIGS, _check
from .test_ui_ops import assets  # noqa: F401  (fixture)

pytestmark = pytest.mark.blender

PANEL_PATH = """
import blender_addon
from blender_addon import backend, operators, preferences, properties, retarget_ui
blender_addon.register()
import atexit
atexit.register(blender_addon.unregister)
scene.render.fps, scene.render.fps_base = 60, 1.0
rig, mix = metarig(), mixamo()
s = scene.gesture_settings
s.audio_source, s.audio_file = "FILE", PARAMS["wav"]
s.style_source, s.style_label, s.seed = "LABEL", "Happy", 1
reports = []
def report(kind, text):
    reports.append([sorted(kind)[0], text])
out = {}
s.armature = rig
prepared = operators.prepare_job(ctx, **properties.keywords(s))
runner = backend.Runner(prepared.job, preferences.backend_choice(ctx)).run_here()
prepared.job.cleanup()
take = runner.result[0]
out["metarig_done"] = sorted(operators.finish(ctx, report, prepared, runner))
out["metarig_err"] = measure(rig, "metarig", take, 1, np.arange(0, take.n_frames, 4))
s.armature, s.root_motion = mix, False
prepared = operators.prepare_job(ctx, **properties.keywords(s))
out["mixamo_done"] = sorted(operators.finish(ctx, report, prepared, runner))
out["mixamo_err"] = measure(mix, "mixamo", take, 1, np.arange(0, take.n_frames, 4))
hips = mix.pose.bones["mixamorig:Hips"]
travel = []
for f in (1, take.n_frames // 2, take.n_frames):
    scene.frame_set(f)
    travel.append([hips.head[0], hips.head[1]])
out["in_place"] = float(np.ptp(np.array(travel), axis=0).max())
out["reports"] = reports

# the Bone Map sub-panel, drawn into a recorder (headless Blender draws no UI)
import types
class Recorder:
    def __init__(self, log):
        self.log, self.enabled = log, True
    def child(self, *a, **k):
        return self
    box = row = column = child
    def prop(self, obj, name, **k):
        self.log.append(["prop", name])
    def label(self, text="", icon="NONE"):
        self.log.append([icon, text])
    def operator(self, idname, **k):
        self.log.append(["op", idname])
        return types.SimpleNamespace()
def draw():
    log = []
    retarget_ui.GESTURE_PT_bone_map.draw(types.SimpleNamespace(layout=Recorder(log)), ctx)
    return log
out["drawn_mixamo"] = draw()
noarms = mixamo("NoArms")
bpy.ops.object.mode_set(mode="EDIT")
for eb in list(noarms.data.edit_bones):
    if "Arm" in eb.name:
        noarms.data.edit_bones.remove(eb)
bpy.ops.object.mode_set(mode="OBJECT")
s.armature = noarms
out["drawn_noarms"] = draw()

# presets: save the Mixamo rig's map, load an edited copy, refuse a map naming bones that do not exist
s.armature = mix
out["save"] = sorted(bpy.ops.gesture.bone_map_save(filepath=PARAMS["map"]))
with open(PARAMS["map"]) as fh:
    saved = json.load(fh)
edited = {k: v for k, v in saved["bones"].items() if "Thumb" not in v}
with open(PARAMS["edited"], "w") as fh:
    json.dump({"bones": edited}, fh)
out["load"] = sorted(bpy.ops.gesture.bone_map_load(filepath=PARAMS["edited"]))
out["stored_n"] = len(json.loads(mix.data["gesture_bone_map"])["bones"])
with open(PARAMS["bad"], "w") as fh:
    json.dump({"bones": dict(edited, **{"mixamorig:Tail": "Spine"})}, fh)
try:
    bpy.ops.gesture.bone_map_load(filepath=PARAMS["bad"])
    out["bad"] = None
except RuntimeError as e:
    out["bad"] = " ".join(str(e).split())
out["stored_after_bad"] = len(json.loads(mix.data["gesture_bone_map"])["bones"])
out["drawn_stored"] = draw()
out["saved_n"] = len(saved["bones"])

# one row edited: the left arm joint onto another bone, then unmapped (generation then names what is missing)
out["set_ok"] = sorted(bpy.ops.gesture.bone_map_set(joint="Head", bone="mixamorig:HeadTop_End"))
stored = json.loads(mix.data["gesture_bone_map"])["bones"]
out["head_now"] = [b for b, j in stored.items() if j == "Head"]
try:
    bpy.ops.gesture.bone_map_set(joint="LeftArm", bone="mixamorig:Wing")
    out["set_bad"] = None
except RuntimeError as e:
    out["set_bad"] = " ".join(str(e).split())
bpy.ops.gesture.bone_map_set(joint="LeftArm", bone="")
out["drawn_unmapped"] = draw()
try:
    operators.prepare_job(ctx, **properties.keywords(s))
    out["prepare_unmapped"] = None
except GestureError as e:
    out["prepare_unmapped"] = " ".join(str(e).split())
emit(out)
"""


def test_panel_path_retargets_and_presets(assets, tmp_path):  # noqa: F811
    r = run_blender(RIGS + PANEL_PATH, tmp_path, timeout=300, wav=assets["wav"], map=str(tmp_path / "map.json"),
                    edited=str(tmp_path / "edited.json"), bad=str(tmp_path / "bad.json"))  # fmt: skip
    print(json.dumps({k: r[k] for k in ("metarig_err", "mixamo_err")}))
    assert r["metarig_done"] == ["FINISHED"] and r["mixamo_done"] == ["FINISHED"], r["reports"]
    _check(r["metarig_err"])
    _check(r["mixamo_err"])
    assert r["in_place"] < 1e-6  # Root Motion off: the hips stay over their rest spot
    drawn = r["drawn_mixamo"]
    assert ["prop", "root_motion"] in drawn and ["op", "gesture.bone_map_save"] in drawn
    assert ["CHECKMARK", "upper arm.L"] in drawn and ["ERROR", "upper arm.L"] not in drawn
    failed = [text for icon, text in r["drawn_noarms"] if icon == "ERROR"]
    assert "upper arm.L" in failed and "forearm.R" in failed and "thigh.L" not in failed
    assert r["save"] == ["FINISHED"] and r["load"] == ["FINISHED"]
    assert r["stored_n"] == r["saved_n"] - 6 and r["stored_after_bad"] == r["stored_n"]
    assert "no bone(s) named 'mixamorig:Tail'" in r["bad"]
    assert ["INFO", "Map saved on the armature"] in r["drawn_stored"]
    assert r["set_ok"] == ["FINISHED"] and r["head_now"] == ["mixamorig:HeadTop_End"]
    assert "no bone named 'mixamorig:Wing'" in r["set_bad"]
    assert ["ERROR", "LeftArm"] in r["drawn_unmapped"] and ["op", "gesture.bone_map_set"] in r["drawn_unmapped"]
    assert "no bone mapped to the required joint(s) LeftArm" in r["prepare_unmapped"]
