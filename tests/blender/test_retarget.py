"""Retargeting in Blender: a ZeroEGGS take keyed onto Rigify's human metarig and onto a Mixamo-named A-pose rig.

Measured on what Blender evaluates (pose bone heads after scene.frame_set) against gesture_core's FK of the
same take: elbow flexion and upper-arm elevation against the spine (median <= 5 deg), palm normal <= 30 deg.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from . import retarget_rigs as rigs
from .runner import REPO, run_blender
from .test_ui_ops import assets  # noqa: F401  (fixture of real_take)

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

def _end_before_teardown():
    # bpy 4.2's module segfaults at interpreter exit once Rigify has been enabled: end the process before the
    # teardown with the code Python would have given (1 after an uncaught exception)
    import atexit
    import os
    import sys

    failed, hook = [], sys.excepthook
    sys.excepthook = lambda *exc: (failed.append(exc), hook(*exc))
    atexit.register(lambda: (sys.stdout.flush(), sys.stderr.flush(), os._exit(1 if failed else 0)))

def metarig():
    if not addon_utils.check("rigify")[1] and bpy.app.version < (4, 3, 0):
        _end_before_teardown()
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


SCENE = """
metarig()
mixamo()
scene.render.fps, scene.render.fps_base = 60, 1.0
bpy.ops.wm.save_as_mainfile(filepath=PARAMS["blend"])
emit({"objects": sorted(o.name for o in bpy.data.objects)})
"""

READ_OUT = """
bpy.ops.wm.open_mainfile(filepath=PARAMS["blend"])
scene = bpy.context.scene
take = read_bvh(PARAMS["bvh"])
out = {}
for kind, name in PARAMS.get("rigs", [["metarig", "metarig"], ["mixamo", "Armature"]]):
    ob = bpy.data.objects[name]
    ad = ob.animation_data
    out[kind] = None if ad is None or ad.action is None else ad.action.name
    if out[kind]:
        frames = np.arange(0, take.n_frames, 4)
        out[kind + "_err"] = measure(ob, kind, take, 1, frames)
emit(out)
"""


@pytest.fixture(scope="module")
def real_take(assets, tmp_path_factory):  # noqa: F811
    """The CLI's take of a 2 s job with the bundled model: (common flags, BVH path).

    The bundled model gives a real take; the tiny test model's random joints crumple the spine beyond any measure.
    """
    from gesture_core.cli import main as cli_main

    common = ["--audio", assets["wav"], "--style", BVH, "--seed", "2"]
    cli_bvh = tmp_path_factory.mktemp("take") / "cli.bvh"
    assert cli_main(["generate", *common, "--out", str(cli_bvh), "--quiet"]) == 0
    return common, cli_bvh


def test_batch_retargets_onto_the_named_armature(real_take, tmp_path):
    """`--armature metarig` keys the CLI's take (same job, same seed) onto the metarig; a bad --bone-map is refused
    with one line naming the bone, and no file is written."""
    from .test_batch import _batch

    scene = tmp_path / "rigs.blend"
    run_blender(RIGS + SCENE, tmp_path, blend=str(scene))
    common, cli_bvh = real_take
    out = tmp_path / "out.blend"
    png = tmp_path / "sheet.png"
    proc = _batch([*common, "--scene", str(scene), "--armature", "metarig", "--out", str(out), "--preview", str(png)],
                  tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = run_blender(RIGS + READ_OUT, tmp_path, blend=str(out), bvh=str(cli_bvh))
    assert r["metarig"] == "speech_style_oration_s2" and r["mixamo"] is None
    print(json.dumps(r["metarig_err"]))
    _check(r["metarig_err"])

    # the Mixamo rig through --bone-map (the detected map saved as a file), in place
    from gesture_core import bone_map as bm

    names = [n for n, *_ in rigs.mixamo_layout()]
    parents = [names.index(p) if p else -1 for _, p, *_ in rigs.mixamo_layout()]
    good = tmp_path / "mixamo_map.json"
    bm.save_bone_map(bm.detect_bone_map(names, parents), good)
    out3 = tmp_path / "out3.blend"
    proc = _batch([*common, "--scene", str(scene), "--armature", "Armature", "--bone-map", str(good), "--in-place",
                   "--out", str(out3)], tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = run_blender(RIGS + READ_OUT, tmp_path, blend=str(out3), bvh=str(cli_bvh))
    assert r["mixamo"] == "speech_style_oration_s2" and r["metarig"] is None
    print(json.dumps(r["mixamo_err"]))
    _check(r["mixamo_err"])

    bad = tmp_path / "bad_map.json"
    bad.write_text(json.dumps({"bones": {"mixamorig:Hips": "Hips", "mixamorig:Wing": "LeftArm"}}))
    out2 = tmp_path / "out2.blend"
    proc = _batch([*common, "--scene", str(scene), "--armature", "Armature", "--bone-map", str(bad), "--out",
                   str(out2)], tmp_path)  # fmt: skip
    assert proc.returncode == 2 and not out2.exists()
    line = proc.stderr.strip().splitlines()[-1]
    assert "no bone(s) named 'mixamorig:Wing'" in line and "bad_map.json" in line, proc.stderr


EXPORT_FBX = """
ob = mixamo()
ob.select_set(True)
bpy.ops.export_scene.fbx(filepath=PARAMS["fbx"], use_selection=True, object_types={"ARMATURE"}, add_leaf_bones=False)
emit({"bones": len(ob.data.bones)})
"""


def test_batch_character_fbx_of_another_humanoid(real_take, tmp_path):
    """`--character` takes an FBX of any humanoid (here the Mixamo-named rig through Blender's FBX exporter and
    importer, which change its axes and units) and retargets onto it in a built scene."""
    from .test_batch import _batch

    fbx = tmp_path / "mixamo.fbx"
    run_blender(RIGS + EXPORT_FBX, tmp_path, fbx=str(fbx))
    common, cli_bvh = real_take
    out = tmp_path / "out.blend"
    proc = _batch([*common, "--character", str(fbx), "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "imported mixamo.fbx: armature 'Armature'" in proc.stdout
    r = run_blender(RIGS + READ_OUT, tmp_path, blend=str(out), bvh=str(cli_bvh), rigs=[["mixamo", "Armature"]])
    assert r["mixamo"] == "speech_style_oration_s2"
    print(json.dumps(r["mixamo_err"]))
    _check(r["mixamo_err"])


RIGIFY = """
import os
from blender_addon import compat, rigify_rig
take = read_bvh(PARAMS["bvh"]).slice(0, 240)
scene.render.fps, scene.render.fps_base = 60, 1.0
metarig()
bpy.ops.pose.rigify_generate()
rig = bpy.data.objects["rig"]
before = sorted(o.name for o in bpy.data.objects)
res = rigify_rig.key_rigify(rig, take, "take_rigify", 1, scene)
POINTS["rigify"] = {k: (tuple("ORG-" + x for x in v) if k == "axes" else "ORG-" + v) for k, v in POINTS["metarig"].items()}
err = measure(rig, "rigify", take, 1, np.arange(0, take.n_frames, 10))
paths = sorted({fc.data_path.split('"')[1] for fc in compat.action_fcurves(res.action, res.slot, rig)})
emit({"err": err, "same_objects": sorted(o.name for o in bpy.data.objects) == before, "keyed": paths,
      "actions": sorted(a.name for a in bpy.data.actions), "fk": rig.pose.bones["upper_arm_parent.L"]["IK_FK"]})
import sys
sys.stdout.flush()
os._exit(0)  # Rigify's registered classes can hang bpy 4.5 at exit
"""


def test_generated_rigify_rig_fk_controls(tmp_path):
    """A rig made by Rigify's Generate: its FK controls keyed (arms and legs switched to FK) through a bake."""
    r = run_blender(RIGS + RIGIFY, tmp_path, timeout=300, bvh=BVH)
    print(json.dumps(r["err"]))
    for side in ("Left", "Right"):
        assert r["err"][f"{side}_elbow_median"] <= 5.0 and r["err"][f"{side}_elevation_median"] <= 5.0, r["err"]
        assert r["err"][f"{side}_palm_max"] <= 30.0, r["err"]
    assert r["same_objects"] and r["actions"] == ["take_rigify"]  # the helper armature and its action are gone
    keyed = set(r["keyed"])
    assert {"upper_arm_fk.L", "forearm_fk.R", "hand_fk.L", "thigh_fk.R", "upper_arm_parent.L", "f_index.01.L",
            "thumb.02.R", "head", "tweak_spine.001"} <= keyed
    assert not any(n.startswith(("ORG-", "MCH-", "DEF-")) for n in keyed)
    assert r["fk"] == 1.0
