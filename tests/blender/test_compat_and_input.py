"""compat on every Blender version (actions, slots, F-curves, strips) and the specific errors for bad input.

Actions and bad-input checks run everywhere; the sound strip checks need a bpy built with Audaspace
(the PyPI bpy 4.2 module is not: they skip there, saying so).
"""

from __future__ import annotations

import pytest

from .runner import require_sound_strips, run_blender, sound_strip_probe

pytestmark = pytest.mark.blender

HEAD = """
import os, struct, wave
from gesture_core.errors import AudioError, ConfigError, SkeletonError
from gesture_core.skeleton import zeggs
from blender_addon import armature, compat, keying, reading
import bside

scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = 25, 1.0
r = {"version": list(bpy.app.version), "group_param": compat.fcurve_new_takes_group(),
     "layered": compat.has_layered_actions(), "sound_supported": compat.sound_strips_supported()}

def err(fn):
    try:
        fn()
    except (AudioError, SkeletonError, ConfigError) as e:
        return [type(e).__name__, str(e)]
    return None
"""

ACTIONS = (
    HEAD
    + """
# actions, slots (4.4+; none on 4.2/4.3), F-curve iteration
empty_data = bpy.data.objects.new("Empty", None); scene.collection.objects.link(empty_data)
act, slot = compat.new_action("compat_act", slot_name="Empty")
bag = compat.ensure_channelbag(act, slot)
fc = compat.new_fcurve(bag, "location", 2, "Object Transforms")
fc.keyframe_points.add(2); fc.keyframe_points.foreach_set("co", [1.0, 0.0, 11.0, 5.0]); fc.update()
compat.assign_action(empty_data, act, slot)
scene.frame_set(6)
r["animated_z"] = empty_data.location[2]
r["iter"] = [(f.data_path, f.array_index, f.group.name) for f in compat.action_fcurves(act, ob=empty_data)]
r["slot_is_none"] = slot is None
r["current"] = compat.current_action(empty_data) == (act, slot)
r["anim_data_has_slot"] = hasattr(empty_data.animation_data, "action_slot")
r["slot_assigned"] = empty_data.animation_data.action_slot == slot if r["anim_data_has_slot"] else None
r["slots"] = [s.name_display for s in act.slots] if r["layered"] else None  # no "Legacy Slot" beside ours
r["no_strip"] = err(lambda: reading.find_sound_strip(scene))

# bad armatures / actions
own = armature.create_zeggs_armature(bpy.context)
r["no_armature"] = err(lambda: armature.check_armature(None))
r["not_armature"] = err(lambda: armature.check_armature(empty_data))
data = bpy.data.armatures.new("Other"); other = bpy.data.objects.new("Other", data); scene.collection.objects.link(other)
bpy.context.view_layer.objects.active = other
bpy.ops.object.mode_set(mode="EDIT")
for n in ("Hips", "Spine"):
    b = data.edit_bones.new(n); b.tail = (0, 0, 1)
bpy.ops.object.mode_set(mode="OBJECT")
r["missing_bones"] = err(lambda: armature.check_armature(other))
r["n_missing"] = len(armature.missing_bones(other))
before = len(bpy.data.actions)
motion = bside.wave_motion(zeggs(), n_frames=30)
r["key_wrong"] = err(lambda: keying.key_motion(other, motion, "x", 1, scene=scene))
r["actions_unchanged"] = len(bpy.data.actions) == before and other.animation_data is None
r["empty_style"] = err(lambda: reading.action_to_motion(own, bpy.data.actions.new("empty"), scene=scene))
r["foreign_style"] = err(lambda: reading.action_to_motion(own, act, scene=scene))
res = keying.key_motion(own, motion, "style", 1, scene=scene)
r["range_outside"] = err(lambda: reading.action_to_motion(own, res.action, 1, 400, scene=scene))
r["found"] = armature.find_armature(bpy.context) == own
emit(r)
"""
)

STRIPS = (
    HEAD
    + """
wav = os.path.abspath("speech.wav")
with wave.open(wav, "wb") as w:
    w.setnchannels(1); w.setsampwidth(2); w.setframerate(16000)
    w.writeframes(struct.pack("<32000h", *([0] * 32000)))  # 2 s
strip = compat.new_sound_strip(scene, "speech", wav, 1, 10)
r["n_strips"] = len(compat.sequencer_strips(scene))
info = reading.sound_strip_info(reading.find_sound_strip(scene), scene)
r["info"] = [info.path == wav, info.frame_start, info.frame_end, info.offset, info.duration]
strip.frame_offset_start = 5
info = reading.sound_strip_info(strip, scene)
r["trimmed"] = [info.frame_start, info.frame_end, info.offset, info.duration]
bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath("scene.blend"))
strip.sound.filepath = bpy.path.relpath(wav)
r["rel"] = [strip.sound.filepath.startswith("//"), reading.sound_strip_info(strip, scene).path == wav]
strip.sound.pack()
os.rename(wav, wav + ".moved")
info = reading.sound_strip_info(strip, scene, temp_dir=os.path.abspath("."))
r["packed"] = [info.is_temp, open(info.path, "rb").read() == open(wav + ".moved", "rb").read()]

strip2 = compat.new_sound_strip(scene, "gone", wav + ".moved", 2, 1)
os.rename(wav + ".moved", wav + ".gone")
r["missing"] = err(lambda: reading.sound_strip_info(strip2, scene))
strip2.mute = True
r["muted"] = err(lambda: reading.sound_strip_info(strip2, scene))
r["ambiguous"] = err(lambda: reading.find_sound_strip(scene)) if scene.sequence_editor.active_strip is None else "active"
emit(r)
"""
)


def test_compat_actions_and_errors(tmp_path):
    r = run_blender(ACTIONS, tmp_path)
    print(r)
    layered = tuple(r["version"][:2]) >= (4, 4)  # slotted actions arrived in Blender 4.4
    assert r["layered"] == layered and r["group_param"] == (r["version"][0] >= 5)
    assert r["sound_supported"] == (sound_strip_probe()["error"] is None)  # compat's answer is the truth
    assert abs(r["animated_z"] - 2.5) < 1e-6 and r["current"]
    assert r["iter"] == [["location", 2, "Object Transforms"]]
    assert r["slot_is_none"] == (not layered) and r["anim_data_has_slot"] == layered
    if layered:
        assert r["slot_assigned"] and r["slots"] == ["Empty"]
    assert r["no_strip"][0] == "AudioError" and "has no sound strip" in r["no_strip"][1]
    assert r["no_armature"][0] == "SkeletonError" and r["not_armature"][0] == "SkeletonError"
    assert r["missing_bones"][0] == "SkeletonError" and "73 of 75 bones missing" in r["missing_bones"][1]
    assert r["n_missing"] == 73
    assert r["key_wrong"][0] == "SkeletonError" and r["actions_unchanged"]
    assert r["empty_style"][0] == "SkeletonError" and "no F-curves" in r["empty_style"][1]
    assert r["foreign_style"][0] == "SkeletonError" and "none of the 75" in r["foreign_style"][1]
    assert r["range_outside"][0] == "ConfigError" and "outside" in r["range_outside"][1]
    assert r["found"]


def test_compat_sound_strips(tmp_path):
    require_sound_strips()
    r = run_blender(STRIPS, tmp_path)
    print(r)
    assert r["sound_supported"]
    assert r["n_strips"] == 1
    assert r["info"] == [True, 10, 60, 0.0, 2.0]
    assert r["trimmed"] == [15, 60, 0.2, 1.8]
    assert r["rel"] == [True, True]
    assert r["packed"] == [True, True]
    assert r["missing"][0] == "AudioError" and "not found" in r["missing"][1] and "speech.wav.moved" in r["missing"][1]
    assert r["muted"][0] == "AudioError" and "muted" in r["muted"][1]
