"""Retargeting in Blender: a ZeroEGGS take keyed onto Rigify's human metarig and onto a Mixamo-named A-pose rig.

Measured on what Blender evaluates (pose bone heads after scene.frame_set) against gesture_core's FK of the
same take: elbow flexion and upper-arm elevation against the spine (median <= 5 deg), palm normal <= 30 deg.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .runner import REPO, run_blender

pytestmark = pytest.mark.blender

BVH = str(REPO / "examples" / "style_oration.bvh")

RIGS = """
import addon_utils
from gesture_core.bvh import read_bvh
from gesture_core.errors import GestureError
from blender_addon import retarget_rig
import retarget_rigs as rigs

ctx = bpy.context
scene = ctx.scene

def metarig():
    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    return ctx.active_object

def mixamo(name="Armature", prefix="mixamorig:"):
    data = bpy.data.armatures.new(name)
    ob = bpy.data.objects.new(name, data)
    scene.collection.objects.link(ob)
    ob.rotation_euler = (0.0, 0.0, 0.6)  # standing anywhere, turned: the measures must not care
    ob.location = (1.5, -2.0, 0.0)
    ctx.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = {}
    for n, parent, head, tail, roll in rigs.mixamo_layout(prefix):
        eb = data.edit_bones.new(n)
        eb.head, eb.tail, eb.roll = head.tolist(), tail.tolist(), roll
        if parent:
            eb.parent = ebs[parent]
        ebs[n] = eb
    bpy.ops.object.mode_set(mode="OBJECT")
    return ob

POINTS = {
    "metarig": dict(spine="spine.001", neck="spine.004", axes=("spine", "spine.006", "thigh.L", "thigh.R"),
                    **{f"{s}{k}": f"{v}.{s[0]}" for s in ("Left", "Right") for k, v in
                       (("arm", "upper_arm"), ("forearm", "forearm"), ("hand", "hand"), ("index", "f_index.01"),
                        ("middle", "f_middle.01"), ("pinky", "f_pinky.01"))}),
    "mixamo": dict(spine="mixamorig:Spine", neck="mixamorig:Neck",
                   axes=("mixamorig:Hips", "mixamorig:Head", "mixamorig:LeftUpLeg", "mixamorig:RightUpLeg"),
                   **{f"{s}{k}": f"mixamorig:{s}{v}" for s in ("Left", "Right") for k, v in
                      (("arm", "Arm"), ("forearm", "ForeArm"), ("hand", "Hand"), ("index", "HandIndex1"),
                       ("middle", "HandMiddle1"), ("pinky", "HandPinky1"))}),
}

def measure(ob, kind, motion, start, frames):
    pts = dict(POINTS[kind])
    hips, head, tl, tr = pts.pop("axes")
    bones = ob.data.bones
    to_g = rigs.rig_axes({"hips": np.array(bones[hips].head_local), "head": np.array(bones[head].head_local),
                          "thigh_l": np.array(bones[tl].head_local), "thigh_r": np.array(bones[tr].head_local)})
    got = {k: [] for k in pts}
    for f in frames:
        scene.frame_set(start + int(f))
        for k, b in pts.items():
            got[k].append(np.array(ob.pose.bones[b].head))  # armature space, as evaluated
    tgt = rigs.arm_measures({k: np.array(v) for k, v in got.items()})
    _, wp = motion.world()
    src = rigs.arm_measures(rigs.source_points(wp[frames], motion.skeleton.names))
    return rigs.compare(src, tgt, to_g)
"""

KEY_BOTH = """
take = read_bvh(PARAMS["bvh"])
take = take.slice(0, min(take.n_frames, 900))
scene.render.fps, scene.render.fps_base = int(round(take.fps)), 1.0
frames = np.arange(0, take.n_frames, 15)
out = {}
for kind, ob in (("metarig", metarig()), ("mixamo", mixamo())):
    bmap = retarget_rig.bone_map_for(ob)
    res = retarget_rig.key_retargeted(ob, take, f"take_{kind}", 1, scene)
    assert ob.animation_data.action == res.action
    out[kind] = measure(ob, kind, take, 1, frames)
    out[kind]["n_mapped"] = len(bmap.bones)
    out[kind]["range"] = [res.frame_start, res.frame_end]
    out[kind]["unmapped_at_rest"] = [b.name for b in ob.pose.bones if b.name not in bmap.bones
                                     and any(abs(x) > 1e-6 for x in b.rotation_quaternion[1:])][:5]
out["n_frames"] = take.n_frames
emit(out)
"""


def _check(err: dict) -> None:
    for side in ("Left", "Right"):
        assert err[f"{side}_elbow_median"] <= 5.0, err
        assert err[f"{side}_elevation_median"] <= 5.0, err
        assert err[f"{side}_palm_max"] <= 30.0, err


def test_metarig_and_mixamo_rig_follow_the_take(tmp_path):
    """Rigify's metarig (made by its own operator) and a Mixamo-named A-pose rig with other proportions and rolls."""
    out = run_blender(RIGS + KEY_BOTH, tmp_path, timeout=240, bvh=BVH)
    print(json.dumps(out, indent=1))
    for kind in ("metarig", "mixamo"):
        _check(out[kind])
        assert out[kind]["range"] == [1, out["n_frames"]]
    assert out["metarig"]["n_mapped"] >= 40 and out["mixamo"]["n_mapped"] >= 40  # fingers too


REFUSE = """
def fails(fn):
    try:
        fn()
    except GestureError as e:
        return [type(e).__name__, " ".join(str(e).split())]
    return None

take = read_bvh(PARAMS["bvh"]).slice(0, 60)
ob = mixamo("NoArms")
bpy.ops.object.mode_set(mode="EDIT")
for eb in list(ob.data.edit_bones):
    if any(k in eb.name for k in ("Arm", "Hand", "Shoulder")):
        ob.data.edit_bones.remove(eb)
bpy.ops.object.mode_set(mode="OBJECT")
before = sorted(a.name for a in bpy.data.actions)
r = {"no_arms": fails(lambda: retarget_rig.key_retargeted(ob, take, "x", 1, scene))}
good = mixamo("Good")
bad = dict(retarget_rig.bone_map_for(good).bones, **{"mixamorig:Tail": "Spine"})
with open(PARAMS["map"], "w") as fh:
    json.dump({"bones": bad}, fh)
r["bad_map"] = fails(lambda: retarget_rig.bone_map_for(good, PARAMS["map"]))
r["unchanged"] = sorted(a.name for a in bpy.data.actions) == before and ob.animation_data is None \
    and good.animation_data is None
emit(r)
"""


def test_unmappable_rig_and_bad_bone_map_are_refused(tmp_path):
    r = run_blender(RIGS + REFUSE, tmp_path, timeout=120, bvh=BVH, map=str(tmp_path / "map.json"))
    kind, msg = r["no_arms"]
    assert kind == "SkeletonError" and "'NoArms' cannot be retargeted" in msg
    assert "upper arm.L" in msg and "hand.R" in msg
    kind, msg = r["bad_map"]
    assert kind == "SkeletonError" and "no bone(s) named 'mixamorig:Tail'" in msg and str(Path("map.json")) in msg
    assert r["unchanged"]
