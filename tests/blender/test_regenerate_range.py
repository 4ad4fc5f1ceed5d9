"""Regenerate Range in headless Blender: only the range's keys on the take's channels change, the joins stay
continuous, one undo step restores the take, and bad input is one report with the scene unchanged."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from .runner import audio_mode, run_blender
from .test_ui_ops import SETUP, assets  # noqa: F401  (the fixture)

pytestmark = pytest.mark.blender

TESTS = Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

HELPERS = """
from blender_addon import regenerate
import types

class Recorder:  # a layout that records what the panel gives it (headless Blender draws no UI)
    def __init__(self, log):
        self.log = log
    def label(self, text="", icon="NONE"):
        self.log.append(text)
    def column(self, **k):
        return self
    def operator(self, idname, **k):
        self.log.append(idname)

def drawn_panel():
    log = []
    regenerate.GESTURE_PT_regenerate.draw(types.SimpleNamespace(layout=Recorder(log)), ctx)
    return log

ARM = armature.OWN_RIG_NAME
ATTRS = ("co", "handle_left", "handle_right", "handle_left_type", "handle_right_type", "interpolation", "type",
         "easing", "back", "amplitude", "period")

def dump_action(action, owner=None):
    out = {}
    for fc in compat.action_fcurves(action, ob=owner):
        kp, d = fc.keyframe_points, {}
        for name in ATTRS:
            pair = name in ("co", "handle_left", "handle_right")
            a = np.empty(len(kp) * (2 if pair else 1), np.float32 if pair or name in ("back", "amplitude", "period") else np.int32)
            kp.foreach_get(name, a)
            d[name] = a.reshape(len(kp), -1)
        out[(fc.data_path, fc.array_index)] = d
    return out

def dump_all():
    ob = bpy.data.objects.get(ARM)
    return {a.name: dump_action(a, ob) for a in bpy.data.actions}

def same(x, y):
    return x.keys() == y.keys() and all(x[k].keys() == y[k].keys() and all(x[k][n].tobytes() == y[k][n].tobytes()
                                        for n in ATTRS) for k in x)

def same_all(x, y):
    return x.keys() == y.keys() and all(same(x[a], y[a]) for a in x)

def outside(d, a, b):
    # each curve's keys outside frames a..b, every attribute
    out = {}
    for k, v in d.items():
        x = v["co"][:, 0]
        m = (x < a - 1e-3) | (x > b + 1e-3)
        out[k] = {n: v[n][m] for n in ATTRS}
    return out

def hand_steps(keys, conv, origin, last, fps):
    # per scene frame: the larger of the two hands' world moves (cm) from the previous frame
    n = last - origin + 1
    basis = np.empty((n, 75, 4)); loc = np.empty((n, 3))
    for j, name in enumerate(conv.names):
        for i in range(4):
            co = keys[(keying.ROT_PATH.format(name), i)]
            basis[:, j, i] = np.interp(np.arange(origin, last + 1), co[:, 0], co[:, 1])
    for i in range(3):
        co = keys[(keying.LOC_PATH.format("Hips"), i)]
        loc[:, i] = np.interp(np.arange(origin, last + 1), co[:, 0], co[:, 1])
    _, wp = conv.pose_to_motion(basis, loc, fps).world()
    hands = [conv.names.index("LeftHand"), conv.names.index("RightHand")]
    return np.linalg.norm(np.diff(wp[:, hands], axis=0), axis=-1).max(axis=1)

class Reports(list):
    def __call__(self, kind, text):
        self.append([sorted(kind), text])
"""


@pytest.mark.parametrize("fps", [30, 24])
def test_regenerate_range_replaces_only_the_range(assets, tmp_path, fps):  # noqa: F811
    """Generate a take at 30 (24) fps, key a hand pose by hand (outside the range) and two other channels (inside it),
    regenerate frames 30-49 through the operator: every key outside 30-49 is bit for bit as before, as are the
    other channels inside it; the take's keys inside are new, one per frame; the joins move the hands no more than
    the take's own 90th-percentile frame; one undo brings every key back."""
    body = SETUP + HELPERS + """
ob, style_ob, strip = build(fps=PARAMS["fps"], strip_at=10, audio=PARAMS["audio"])
res, err = run_op()
assert res == ["FINISHED"], err
act = ob.animation_data.action
take_name = act.name
origin = strip.frame_final_start if strip is not None else 10
# by hand: a LeftHand pose at frame 20 (a take channel, outside the range), Head scale and a custom property inside it
pb = ob.pose.bones["LeftHand"]
pb.rotation_quaternion = (0.8, 0.2, 0.4, 0.4)
ob.keyframe_insert('pose.bones["LeftHand"].rotation_quaternion', frame=20)
ob.pose.bones["Head"].scale = (1.2, 1.0, 1.0)
ob.keyframe_insert('pose.bones["Head"].scale', frame=35)
ob["mood"] = 1.0
ob.keyframe_insert('["mood"]', frame=40)
conv = armature.rig_conversion(ob)
last = int(max(fc.range()[1] for fc in compat.action_fcurves(act, ob=ob) if fc.data_path.endswith("rotation_quaternion")))
before = dump_all()
steps0 = hand_steps(keys_of(act, ob), conv, origin, last, float(PARAMS["fps"]))
scene.use_preview_range, scene.frame_preview_start, scene.frame_preview_end = True, 30, 49
rp = regenerate.prepare_regenerate(ctx, **properties.keywords(scene.gesture_settings))
mapping = [list(rp.job.regenerate), rp.origin, rp.take_end, rp.job.keep.n_frames, rp.range_source]
rp.job.cleanup()
scene.gesture_settings.seed = 5
bpy.ops.ed.undo_push(message="before regenerating")
try:
    # undo=True: pushes the operator's undo step as a click does (scripted calls skip it by default)
    res, err = sorted(bpy.ops.gesture.regenerate_range("EXEC_DEFAULT", True)), None
except RuntimeError as e:
    res, err = ["CANCELLED"], str(e)
ob = bpy.data.objects[ARM]
act = bpy.data.actions[take_name]
after = dump_all()
take_after = after[take_name]
other = [k for k in before[take_name] if not (k[0].endswith("rotation_quaternion") or k[0].endswith(".location"))]
inside_frames = sorted({tuple(v["co"][(v["co"][:, 0] >= 30) & (v["co"][:, 0] <= 49), 0]) for k, v in take_after.items()
                        if k not in other})
changed = max(float(np.abs(take_after[k]["co"][20:40, 1] - before[take_name][k]["co"][20:40, 1]).max())
              for k in before[take_name] if k not in other)
rot_keys = [k for k in before[take_name] if k[0].endswith("rotation_quaternion") and k not in other]
def quats(d, name, i):
    q = np.array([d[(keying.ROT_PATH.format(name), c)]["co"][i, 1] for c in range(4)], np.float64)
    return q / np.linalg.norm(q)
def moved(i):  # the largest turn (1 - |cos| of the half angle) of a bone's key at scene frame origin + i
    return max(1.0 - abs(float(quats(take_after, n, i) @ quats(before[take_name], n, i))) for n in conv.names)
borders = [moved(30 - origin), moved(49 - origin), max(moved(i) for i in range(35 - origin, 45 - origin))]
steps1 = hand_steps(keys_of(act, ob), conv, origin, last, float(PARAMS["fps"]))
joins = [float(steps1[30 - origin - 1]), float(steps1[49 - origin])]  # 29 -> 30 and 49 -> 50
quat_dots = [float(min(np.sum(np.stack([take_after[(keying.ROT_PATH.format(n), i)]["co"][:, 1] for i in range(4)], -1)[[19, 20, 39, 40]]
                       * np.stack([take_after[(keying.ROT_PATH.format(n), i)]["co"][:, 1] for i in range(4)], -1)[[20, 21, 40, 41]], -1)))
             for n in conv.names]
result = {"res": res, "err": err, "mapping": mapping,
          "outside_same": same(outside(before[take_name], 30, 49), outside(take_after, 30, 49)),
          "others_same": all(same({k: before[take_name][k]}, {k: take_after[k]}) for k in other) and len(other) == 4,
          "other_actions_same": all(same(before[n], after[n]) for n in before if n != take_name),
          "inside_frames": [[float(x) for x in f] for f in inside_frames], "changed": changed,
          "hand_key_kept": float(take_after[('pose.bones["LeftHand"].rotation_quaternion', 0)]["co"][20 - origin, 1]),
          "joins": joins, "borders": borders, "p90": float(np.percentile(steps0, 90)), "median": float(np.median(steps0)),
          "min_quat_dot": min(quat_dots), "n_actions": [len(before), len(after)], "active": ob.animation_data.action.name}
bpy.ops.ed.undo()
result["undo_restores"] = same(dump_all()[take_name], before[take_name]) and len(bpy.data.actions) == len(before)
emit(result)
"""
    out = run_blender(body, tmp_path, audio=audio_mode(), fps=fps, **assets)
    print({k: out[k] for k in ("joins", "p90", "median", "borders", "mapping")})
    assert out["res"] == ["FINISHED"], out["err"]
    origin = out["mapping"][1]
    # scene frames 30..49: the take's 60 fps frames floor((30 - origin) r) .. ceil((49 - origin) r), r = 60 / fps
    r = 60 / fps
    assert out["mapping"][0] == [int(np.floor((30 - origin) * r)), int(np.ceil((49 - origin) * r)) + 1]
    assert out["mapping"][3] == round((out["mapping"][2] - origin + 1) * r) and out["mapping"][4] == "the preview range"
    assert out["outside_same"] and out["others_same"] and out["other_actions_same"]
    assert out["inside_frames"] == [list(map(float, range(30, 50)))]
    assert out["changed"] > 1e-3
    assert out["hand_key_kept"] == pytest.approx(0.8, abs=1e-6)
    assert max(out["joins"]) <= out["p90"], out
    # the range's first and last keys are blended almost wholly from the take (so the mapping is not off by a frame)
    assert max(out["borders"][:2]) < 0.2 * out["borders"][2], out["borders"]
    assert out["min_quat_dot"] > 0  # no sign flip across the joins
    assert out["n_actions"][0] == out["n_actions"][1] and out["active"].startswith("speech_style_s0")
    assert out["undo_restores"]


def test_bad_input_is_one_report_and_changes_nothing(assets, tmp_path):  # noqa: F811
    body = SETUP + HELPERS + """
ob, style_ob, strip = build(fps=30, strip_at=10, audio=PARAMS["audio"])
res, err = run_op()
assert res == ["FINISHED"], err
take = ob.animation_data.action
kw = properties.keywords(scene.gesture_settings)
cases = {}
def case(name, setup, undo, **extra):
    setup()
    before = [dump_all(), snapshot()]
    rep = Reports()
    res = sorted(regenerate.regenerate(ctx, rep, **{**kw, **extra}))
    cases[name] = [res, rep, same_all(before[0], dump_all()) and before[1] == snapshot()]
    undo()
nothing = lambda: None
def preview(a, b):
    def f():
        scene.use_preview_range, scene.frame_preview_start, scene.frame_preview_end = True, a, b
    return f
def off():
    scene.use_preview_range = False
case("no_range", nothing, nothing)
m1 = scene.timeline_markers.new("A", frame=30)
case("one_marker", nothing, nothing)
case("outside_take", preview(50, 90), off)
case("before_take", preview(2, 20), off)
case("too_short", preview(40, 40), off)
def no_take():
    ob.animation_data.action = None
def put_back():
    compat.assign_action(ob, take, compat.action_slot_for(take, ob))
case("no_take", no_take, put_back)
def not_a_take():
    user = bpy.data.actions["UserAction"]
    compat.assign_action(ob, user, compat.action_slot_for(user, ob))
case("not_a_take", lambda: (preview(30, 49)(), not_a_take()), lambda: (off(), put_back()))
def small():
    global small_ob
    data = bpy.data.armatures.new("Small")
    small_ob = bpy.data.objects.new("Small", data)
    scene.collection.objects.link(small_ob)
    ctx.view_layer.objects.active = small_ob
    bpy.ops.object.mode_set(mode="EDIT")
    for n in ("Hips", "Spine"):
        b = data.edit_bones.new(n); b.tail = (0, 1, 0)
    bpy.ops.object.mode_set(mode="OBJECT")
    preview(30, 49)()
def unsmall():
    bpy.data.objects.remove(small_ob); ctx.view_layer.objects.active = ob; off()
case("unusable_armature", small, unsmall)
def humanoid():  # a Mixamo-named rig with a take keyed by hand: no source motion to read back
    global small_ob
    import retarget_rigs
    data = bpy.data.armatures.new("Mixamo")
    small_ob = bpy.data.objects.new("Mixamo", data)
    scene.collection.objects.link(small_ob)
    ctx.view_layer.objects.active = small_ob
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = {}
    for n, parent, head, tail, roll in retarget_rigs.mixamo_layout():
        eb = ebs[n] = data.edit_bones.new(n)
        eb.head, eb.tail, eb.roll = head.tolist(), tail.tolist(), roll
        eb.parent = ebs[parent] if parent else None
    bpy.ops.object.mode_set(mode="OBJECT")
    small_ob.pose.bones["mixamorig:LeftArm"].rotation_mode = "QUATERNION"
    for f in (10, 70):
        small_ob.keyframe_insert('pose.bones["mixamorig:LeftArm"].rotation_quaternion', frame=f)
    preview(30, 49)()
case("retargeted_armature", humanoid, unsmall)
# the operator itself: the same single report, through bpy.ops
before = [dump_all(), snapshot()]
try:
    bpy.ops.gesture.regenerate_range()
    op = None
except RuntimeError as e:
    op = " ".join(str(e).split())
cases["operator"] = [op, same_all(before[0], dump_all()) and before[1] == snapshot()]
# cancelled while running: a warning, nothing changed
preview(30, 49)()
rp = regenerate.prepare_regenerate(ctx, **kw)
runner = backend.Runner(rp.job, backend.choose_backend())
runner.cancel()
runner.run_here()
rp.job.cleanup()
before = [dump_all(), snapshot()]
rep = Reports()
cases["cancelled"] = [sorted(regenerate.finish(ctx, rep, rp, runner)), rep,
                      same_all(before[0], dump_all()) and before[1] == snapshot()]
off()
# the sub-panel, drawn into a layout that records what it is given (headless Blender draws no UI)
drawn = [drawn_panel()]
preview(30, 49)()
drawn.append(drawn_panel())
off()
cases["panel"] = drawn
cases["tooltips"] = [bool(bpy.ops.gesture.regenerate_range.get_rna_type().description.strip())]
# where the range comes from: two selected markers of three, else exactly two markers
m2, m3 = scene.timeline_markers.new("B", frame=44), scene.timeline_markers.new("C", frame=60)
for m in (m1, m2, m3):
    m.select = m is not m2
sources = [regenerate.scene_range(scene)]
scene.timeline_markers.remove(m2)
for m in (m1, m3):
    m.select = False
sources.append(regenerate.scene_range(scene))
scene.use_preview_range, scene.frame_preview_start, scene.frame_preview_end = True, 31, 35
sources.append(regenerate.scene_range(scene))
cases["sources"] = [list(s) for s in sources]
emit(cases)
"""
    out = run_blender(body, tmp_path, audio=audio_mode(), **assets)
    assert out.pop("sources") == [[30, 60, "markers 'A' and 'C'"], [30, 60, "markers 'A' and 'C'"],
                                  [31, 35, "the preview range"]]
    no_range, with_range = out.pop("panel")
    assert "gesture.regenerate_range" in no_range and any("no range to regenerate" in t for t in no_range)
    assert "Frames 30-49 (the preview range)" in with_range and any(t.startswith("Take: speech_style_s0") for t in with_range)
    assert out.pop("tooltips") == [True]
    res, reports, unchanged = out.pop("cancelled")
    assert res == ["CANCELLED"] and reports == [[["WARNING"], "Regeneration cancelled; nothing was changed"]] and unchanged
    op, op_unchanged = out.pop("operator")
    assert op and "no range to regenerate" in op and op_unchanged
    want = {"no_range": "no range to regenerate", "one_marker": "the scene has 1", "outside_take": "lies outside take",
            "before_take": "lies outside take", "too_short": "at least 2", "no_take": "has no take",
            "not_a_take": "is not a take", "unusable_armature": "Small",
            "retargeted_armature": "on 'Mixamo' has no stored ZeroEGGS source motion"}
    assert set(out) == set(want)
    for name, needle in want.items():
        res, reports, unchanged = out[name]
        assert res == ["CANCELLED"] and len(reports) == 1 and reports[0][0] == ["ERROR"], (name, reports)
        assert needle in reports[0][1], (name, reports)
        assert unchanged, name
    assert "generate it anew" in out["retargeted_armature"][1][0][1]


RETARGETED = """
from blender_addon import take_source
HAND = {"mixamo": "mixamorig:LeftHand", "metarig": "hand.L", "rigify": "hand_fk.L"}

def source_motion(name, origin, last):
    # the source action read back, resampled to the scene's frames (for measuring against the rig's keys)
    from gesture_core.motion import Motion
    m = take_source.read(bpy.data.actions[name], origin, last, scene)
    r, p = keying.resample(m.rotations, m.root_positions, m.fps, float(scene.render.fps), last - origin + 1)
    return Motion.from_root(m.skeleton, float(scene.render.fps), p, r)

ob0, style_ob, strip = build(fps=30, strip_at=10, audio=PARAMS["audio"])
kind = PARAMS["rig"]
if kind == "mixamo":
    tgt = mixamo()
else:
    tgt = metarig()
    if kind == "rigify":
        bpy.ops.pose.rigify_generate()
        tgt = bpy.data.objects["rig"]
        POINTS["rigify"] = {k: (tuple("ORG-" + x for x in v) if k == "axes" else "ORG-" + v)
                            for k, v in POINTS["metarig"].items()}
ctx.view_layer.objects.active = tgt
ARM = tgt.name
bpy.ops.ed.undo_push(message="before generating")
res, err = sorted(bpy.ops.gesture.generate("EXEC_DEFAULT", True)), None
assert res == ["FINISHED"], res
tgt = bpy.data.objects[ARM]
take_name = tgt.animation_data.action.name
src_name = tgt.animation_data.action[take_source.SOURCE_PROP]
origin = strip.frame_final_start if strip is not None else 10
last = int(max(fc.range()[1] for fc in compat.action_fcurves(bpy.data.actions[src_name])))
pb = tgt.pose.bones[HAND[kind]]
pb.rotation_quaternion = (0.8, 0.2, 0.4, 0.4)  # by hand, outside the range
tgt.keyframe_insert(f'pose.bones["{HAND[kind]}"].rotation_quaternion', frame=20)
before = dump_all()
scene.use_preview_range, scene.frame_preview_start, scene.frame_preview_end = True, 30, 49
scene.gesture_settings.seed = 5
bpy.ops.ed.undo_push(message="before regenerating")
try:
    res, err = sorted(bpy.ops.gesture.regenerate_range("EXEC_DEFAULT", True)), None
except RuntimeError as e:
    res, err = ["CANCELLED"], str(e)
tgt = bpy.data.objects[ARM]
after = dump_all()
def inside_change(name):
    return max(float(np.abs(after[name][k]["co"][:, 1] - before[name][k]["co"][:, 1]).max()) for k in before[name]
               if len(after[name][k]["co"]) == len(before[name][k]["co"]))
def inside_frames(name):
    return sorted({tuple(v["co"][(v["co"][:, 0] >= 30) & (v["co"][:, 0] <= 49), 0]) for v in after[name].values()})
def join_dot(name):  # the smallest dot of a bone's quaternion keys across the joins 29 -> 30 and 49 -> 50
    d = after[name]
    paths = {k[0] for k in d if k[0].endswith("rotation_quaternion") and len(d[k]["co"]) == last - origin + 1}
    q = {pa: np.stack([d[(pa, i)]["co"][:, 1] for i in range(4)], -1) for pa in paths}
    return min(float(np.sum(v[[29 - origin, 49 - origin]] * v[[30 - origin, 50 - origin]], -1).min()) for v in q.values())
frames = np.arange(30 - origin, 50 - origin)
err_now = measure(tgt, kind, source_motion(src_name, origin, last), origin, frames)
src = bpy.data.actions[src_name]
result = {"res": res, "err": err, "source": [src_name, src.use_fake_user, len(before), len(after)],
          "outside_same": same(outside(before[take_name], 30, 49), outside(after[take_name], 30, 49)),
          "source_outside_same": same(outside(before[src_name], 30, 49), outside(after[src_name], 30, 49)),
          "other_actions_same": all(same(before[n], after[n]) for n in before if n not in (take_name, src_name)),
          "changed": [inside_change(take_name), inside_change(src_name)],
          "inside_frames": [[[float(x) for x in f] for f in inside_frames(n)] for n in (take_name, src_name)],
          "hand_key_kept": float(after[take_name][(f'pose.bones["{HAND[kind]}"].rotation_quaternion', 0)]["co"][20 - origin, 1]),
          "elbow": {k: v for k, v in err_now.items() if "elbow" in k}, "active": tgt.animation_data.action.name,
          "join_dots": [join_dot(take_name), join_dot(src_name)]}
bpy.ops.ed.undo()
result["undo_restores"] = same_all(dump_all(), before)
bpy.ops.ed.undo()
bpy.ops.ed.undo()
result["generate_undone"] = [n for n in bpy.data.actions.keys() if n in (take_name, src_name)]
emit(result)
import os
sys.stdout.flush()
os._exit(0)  # Rigify's registered classes can hang bpy 4.5 at exit
"""


def _retargeted(assets, tmp_path, rig):  # noqa: F811
    from .test_retarget import RIGS

    out = run_blender(SETUP + HELPERS + RIGS + RETARGETED, tmp_path, timeout=400, audio=audio_mode(), rig=rig,
                      **assets)  # fmt: skip
    print({k: out[k] for k in ("elbow", "changed", "source", "join_dots")})
    assert out["res"] == ["FINISHED"], out["err"]
    name, fake, n_before, n_after = out["source"]
    assert name.startswith(take_source_prefix()) and fake and n_before == n_after
    assert out["outside_same"] and out["source_outside_same"] and out["other_actions_same"]
    assert out["inside_frames"] == [[list(map(float, range(30, 50)))]] * 2
    assert min(out["changed"]) > 1e-3
    assert out["hand_key_kept"] == pytest.approx(0.8, abs=1e-6)
    assert min(out["join_dots"]) > 0, out["join_dots"]  # no sign flip across the joins
    assert out["active"] == out["source"][0].removeprefix("ZeroEGGS source ")
    assert out["elbow"]["Left_elbow_median"] <= 5.0 and out["elbow"]["Right_elbow_median"] <= 5.0, out["elbow"]
    assert out["undo_restores"]
    assert out["generate_undone"] == []
    return out


def take_source_prefix() -> str:
    return "ZeroEGGS source speech_style_s0"


@pytest.mark.parametrize("rig", ["mixamo", "metarig"])
def test_regenerate_range_on_a_retargeted_rig(assets, tmp_path, rig):  # noqa: F811
    """A take retargeted onto a Mixamo-named A-pose rig and onto Rigify's metarig: a range regenerated from its
    stored source motion changes only the range on the rig and on the source, the re-keyed elbows follow the
    regenerated source (median <= 5 deg), one undo brings every key back, and undoing Generate drops both actions."""
    _retargeted(assets, tmp_path, rig)


@pytest.mark.slow
def test_regenerate_range_on_a_generated_rigify_rig(assets, tmp_path):  # noqa: F811
    """The same on a rig made by Rigify's Generate, through its FK controls' bake (only the range is baked)."""
    _retargeted(assets, tmp_path, "rigify")


RELOADED = """
from blender_addon import take_source
ob0, style_ob, strip = build(fps=30, strip_at=10, audio=PARAMS["audio"])
tgt = mixamo()
res, err = run_op()
assert res == ["FINISHED"], err
take_name = tgt.animation_data.action.name
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(PARAMS["tmp"], "take.blend"))
bpy.ops.wm.open_mainfile(filepath=os.path.join(PARAMS["tmp"], "take.blend"))
ctx, scene = bpy.context, bpy.context.scene
tgt = bpy.data.objects["Armature"]
ctx.view_layer.objects.active = tgt
take = bpy.data.actions[take_name]
src = bpy.data.actions.get(str(take.get(take_source.SOURCE_PROP)))
out = {"reloaded": [src is not None and src.use_fake_user, src.users if src else None]}
scene.use_preview_range, scene.frame_preview_start, scene.frame_preview_end = True, 30, 49
kw = properties.keywords(scene.gesture_settings)
rep = Reports()
out["regenerated"] = [sorted(regenerate.regenerate(ctx, rep, **kw)), rep]
out["panel"] = [" ".join(drawn_panel())]
bpy.data.actions.remove(src)
out["panel"].append(" ".join(drawn_panel()))
before = [dump_all(), snapshot()]
rep = Reports()
out["no_source"] = [sorted(regenerate.regenerate(ctx, rep, **kw)), rep, same_all(before[0], dump_all()) and before[1] == snapshot()]
emit(out)
"""


def test_the_source_survives_reloading_and_a_lost_one_is_refused(assets, tmp_path):  # noqa: F811
    """The source action is saved with the file (fake user) and regenerates after reloading; once it is deleted the
    take is refused with one report saying to generate it anew, and nothing changes."""
    from .test_retarget import RIGS

    out = run_blender(SETUP + HELPERS + RIGS + RELOADED, tmp_path, audio=audio_mode(), tmp=str(tmp_path), **assets)
    assert out["reloaded"] == [True, 1]
    with_source, without = out["panel"]
    assert "Read from: ZeroEGGS source speech_style_s0" in with_source, with_source
    assert "no stored ZeroEGGS source" in without and "Read from" not in without, without
    res, reports = out["regenerated"]
    assert res == ["FINISHED"] and reports[0][0] == ["INFO"], reports
    res, reports, unchanged = out["no_source"]
    assert res == ["CANCELLED"] and len(reports) == 1 and reports[0][0] == ["ERROR"], reports
    assert "no stored ZeroEGGS source motion" in reports[0][1] and "generate it anew" in reports[0][1] and unchanged


def test_regenerate_jobs_round_trip_for_the_worker(tmp_path):
    """A regeneration job written for the subprocess worker reads back to the same job and the same motion; the
    frames outside the range are the kept take's, bit for bit."""
    import soundfile as sf
    from test_checkpoint import make_tiny
    from test_generate import gesture_motion, speech_like

    from blender_addon import backend
    from gesture_core.generate import StyleSpec, generate_result
    from gesture_core.sampling import SamplingOptions

    ckpt, *_ = make_tiny(tmp_path / "tiny.safetensors")
    sf.write(tmp_path / "s.wav", speech_like(2.0), 16000)
    style = gesture_motion(90)
    take = generate_result(speech_like(2.0), StyleSpec(clip=style), str(ckpt), seed=0, steps=2).motion
    job = backend.WorkerJob(audio_path=str(tmp_path / "s.wav"), style=backend.StyleSource(motion=style, name="take"),
                      seeds=[3], options=SamplingOptions(steps=2), checkpoint=str(ckpt), keep=take, regenerate=(40, 80))
    back = backend.job_from_file(backend.job_to_files(job, tmp_path))
    assert back.regenerate == (40, 80) and np.array_equal(back.keep.rotations, take.rotations)
    a, b = backend.run_job(job)[0], backend.run_job(back)[0]
    np.testing.assert_array_equal(a.rotations, b.rotations)
    out = np.r_[0:40, 80 : take.n_frames]
    np.testing.assert_array_equal(a.rotations[out], take.rotations[out])
    assert np.abs(a.rotations[50:70] - take.rotations[50:70]).max() > 1e-3


@pytest.mark.slow
def test_the_subprocess_worker_regenerates_as_in_process(tmp_path):
    """The worker process (another interpreter, JSON job + .npz) mends the take exactly as run_job here does."""
    import soundfile as sf
    from test_checkpoint import make_tiny
    from test_generate import gesture_motion, speech_like

    from blender_addon import backend
    from gesture_core.generate import StyleSpec, generate_result
    from gesture_core.sampling import SamplingOptions

    ckpt, *_ = make_tiny(tmp_path / "tiny.safetensors")
    sf.write(tmp_path / "s.wav", speech_like(2.0), 16000)
    style = gesture_motion(90)
    take = generate_result(speech_like(2.0), StyleSpec(clip=style), str(ckpt), seed=0, steps=2).motion
    job = backend.WorkerJob(audio_path=str(tmp_path / "s.wav"), style=backend.StyleSource(motion=style, name="take"),
                      seeds=[3], options=SamplingOptions(steps=2), checkpoint=str(ckpt), keep=take, regenerate=(30, 90))
    seen = []
    sub = backend.run_subprocess(job, sys.executable, lambda d, t: seen.append((d, t)))[0]
    here = backend.run_job(job)[0]
    assert np.abs(sub.rotations - here.rotations).max() < 1e-5 and seen and seen[-1][0] == seen[-1][1]
