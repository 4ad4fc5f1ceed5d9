"""Key retargeted motion onto a generated Rigify rig's FK controls (arms and legs switched to FK).

Why a bake: the controls' parents are constrained MCH and tweak bones, so a basis cannot be computed from
rest matrices alone. The take is first keyed exactly (retarget_rig) onto a temporary armature copying the
rig's ORG bones (the metarig's layout); each control that drives a mapped ORG bone is pinned to it with a
Copy Transforms constraint (through a helper bone holding the control's own rest), every frame is evaluated
once, each control's basis is read back from its evaluated matrix and its parent's, and the constraints and the
temporary armature are removed before the keys are written in bulk.
"""

from __future__ import annotations

import numpy as np

from gesture_core import rotations as rot
from gesture_core.errors import SkeletonError
from gesture_core.motion import Motion

from . import compat
from .keying import LOC_PATH, ROT_PATH, KeyResult, write_channels

PIN = "PIN-"
SWITCHES = ("upper_arm_parent.L", "upper_arm_parent.R", "thigh_parent.L", "thigh_parent.R")


def is_generated_rigify(ob) -> bool:
    """A rig made by Rigify's Generate: ORG- bones plus the limbs' IK/FK switch properties."""
    if ob is None or ob.type != "ARMATURE":
        return False
    pb = ob.pose.bones
    return any(b.name.startswith("ORG-") for b in ob.data.bones) and all(n in pb and "IK_FK" in pb[n] for n in SWITCHES)


def _is_control(name: str) -> bool:
    return not name.startswith(("ORG-", "MCH-", "DEF-", PIN))


def drivers(ob, org_names) -> dict[str, str]:
    """control bone -> the ORG bone it drives, for the given ORG bones (Copy Transforms target, else a control
    parent, else the control named like the ORG bone)."""
    pb = ob.pose.bones
    out = {}
    for o in org_names:
        b = pb[o]
        cands = [c.subtarget for c in b.constraints if c.type == "COPY_TRANSFORMS" and c.target == ob]
        cands += [b.parent.name] if b.parent is not None else []
        cands += [o.removeprefix("ORG-")]
        for c in cands:
            if c and c in pb and _is_control(c) and c not in out:
                out[c] = o
                break
    return out


def org_hierarchy(ob, org_names) -> list[int]:
    """Parent index of each ORG bone in the metarig's hierarchy: the nearest ORG ancestor (a DEF bone standing for
    its ORG twin), else (the generated spine hangs off tweak bones) the ORG bone whose tail is this bone's head."""
    bones = ob.data.bones
    ix = {n: i for i, n in enumerate(org_names)}
    tails = np.array([tuple(bones[n].tail_local) for n in org_names])
    tol = 1e-4 * max(float(np.ptp(tails, axis=0).max()), 1e-9)
    out = []
    for n in org_names:
        p = bones[n].parent
        while p is not None and p.name not in ix:
            twin = "ORG-" + p.name.removeprefix("DEF-")  # palm bones hang off DEF-hand: its ORG twin is the parent
            if p.name.startswith("DEF-") and twin in ix:
                p = bones[twin]
                break
            p = p.parent
        if p is None:
            d = np.linalg.norm(tails - np.array(tuple(bones[n].head_local)), axis=1)
            d[ix[n]] = np.inf
            k = int(np.argmin(d))
            out.append(k if d[k] < tol else -1)
        else:
            out.append(ix[p.name])
    # parents must not form a cycle: drop links that would
    for i in range(len(out)):
        seen, j = set(), i
        while j >= 0 and j not in seen:
            seen.add(j)
            j = out[j]
        if j >= 0:
            out[i] = -1
    return out


def _helper(ob, org_names, org_parents, pins: dict[str, str], context):
    """A temporary armature with the ORG bones' rest (same names) and one PIN- child per pinned control."""
    import bpy
    from mathutils import Matrix

    data = bpy.data.armatures.new("gesture_rigify_helper")
    helper = bpy.data.objects.new("gesture_rigify_helper", data)
    context.scene.collection.objects.link(helper)
    helper.matrix_world = ob.matrix_world
    prev = context.view_layer.objects.active
    context.view_layer.objects.active = helper
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bones = ob.data.bones
        ebs = {}
        for o in org_names:
            src = bones[o]
            eb = data.edit_bones.new(o)
            eb.head, eb.tail = src.head_local, src.tail_local
            eb.matrix = Matrix(src.matrix_local)
            ebs[o] = eb
        for o, p in zip(org_names, org_parents):
            if p >= 0:
                ebs[o].parent = ebs[org_names[p]]
        for c, o in pins.items():
            src = bones[c]
            eb = data.edit_bones.new(PIN + c)
            eb.head, eb.tail = src.head_local, src.tail_local
            eb.matrix = Matrix(src.matrix_local)
            eb.parent = ebs[o]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        context.view_layer.objects.active = prev
    return helper


def bone_map(ob):
    """The bone map of the rig's ORG layer (the metarig's bones) and the ORG parents; SkeletonError if unmappable."""
    from gesture_core import bone_map as bm

    org_names = [b.name for b in ob.data.bones if b.name.startswith("ORG-")]
    org_parents = org_hierarchy(ob, org_names)
    return bm.check_detected(bm.detect_bone_map(org_names, org_parents), ob.name), org_names, org_parents


def bake(ob, motion: Motion, start_frame: int, scene, root_motion: bool = True, frames=None):
    """(controls, frames, basis (F, C, 4), location (F, C, 3)) of the FK controls following `motion` keyed from
    `start_frame`, at the given scene frames (default: every frame of the take); the scene is left as it was."""
    import bpy

    from . import retarget_rig

    context = bpy.context
    bmap, org_names, org_parents = bone_map(ob)
    pins = drivers(ob, list(bmap.bones))
    if not pins:
        raise SkeletonError(f"rig {ob.name!r}: no Rigify controls drive the mapped ORG bones")

    frame_before = scene.frame_current
    helper = _helper(ob, org_names, org_parents, pins, context)
    made = []
    try:
        res = retarget_rig.key_retargeted(helper, motion, "gesture_rigify_helper", start_frame, scene, False,
                                          bmap, root_motion)  # fmt: skip
        made.append(res.action)
        switches = {n: ob.pose.bones[n]["IK_FK"] for n in SWITCHES}
        for n in SWITCHES:
            ob.pose.bones[n]["IK_FK"] = 1.0
        saved = {c: (tuple(ob.pose.bones[c].rotation_quaternion), tuple(ob.pose.bones[c].location),
                     ob.pose.bones[c].rotation_mode) for c in pins}  # fmt: skip
        cons = []
        for c in pins:
            pb = ob.pose.bones[c]
            pb.rotation_mode = "QUATERNION"
            pb.rotation_quaternion, pb.location = (1, 0, 0, 0), (0, 0, 0)
            k = pb.constraints.new("COPY_TRANSFORMS")
            k.target, k.subtarget, k.name = helper, PIN + c, "gesture_pin"
            cons.append((pb, k))
        if frames is None:
            frames = np.arange(res.frame_start, res.frame_end + 1)
        order = [c for c in (b.name for b in ob.data.bones) if c in pins]  # parents before children
        rest_m = {c: np.array(ob.data.bones[c].matrix_local) for c in order}
        par_rest = {c: np.array(ob.data.bones[c].parent.matrix_local) if ob.data.bones[c].parent else None
                    for c in order}  # fmt: skip
        basis = np.empty((len(frames), len(order), 4))
        loc = np.empty((len(frames), len(order), 3))
        try:
            for i, f in enumerate(frames):
                scene.frame_set(int(f))
                for j, c in enumerate(order):
                    pb = ob.pose.bones[c]
                    M = np.array(pb.matrix)
                    if pb.parent is not None:
                        local = np.linalg.inv(np.linalg.inv(par_rest[c]) @ rest_m[c]) @ np.linalg.inv(
                            np.array(pb.parent.matrix)) @ M  # fmt: skip
                    else:
                        local = np.linalg.inv(rest_m[c]) @ M
                    R = local[:3, :3] / np.linalg.norm(local[:3, :3], axis=0, keepdims=True)
                    basis[i, j] = rot.matrix_to_quat(R)
                    loc[i, j] = local[:3, 3]
        finally:
            for pb, k in cons:
                pb.constraints.remove(k)
            for c, (q, lo, mode) in saved.items():
                pb = ob.pose.bones[c]
                pb.rotation_quaternion, pb.location, pb.rotation_mode = q, lo, mode
            for n, v in switches.items():
                ob.pose.bones[n]["IK_FK"] = v
    finally:
        for a in made:
            bpy.data.actions.remove(a)
        data = helper.data
        bpy.data.objects.remove(helper)
        bpy.data.armatures.remove(data)
        scene.frame_set(frame_before)
    return order, np.asarray(frames), rot.quat_unroll(basis, axis=0), loc


def fk_channels(order, basis, loc) -> list:
    """(data_path, index, group, values) of the baked controls, plus the limbs' IK/FK switches held at FK."""
    chans = []
    for j, c in enumerate(order):
        for i in range(4):
            chans.append((ROT_PATH.format(c), i, c, basis[:, j, i]))
        for i in range(3):
            chans.append((LOC_PATH.format(c), i, c, loc[:, j, i]))
    for n in SWITCHES:
        chans.append((f'pose.bones["{n}"]["IK_FK"]', 0, n, np.ones(len(basis))))
    return chans


def key_rigify(ob, motion: Motion, action_name: str, start_frame: int, scene=None, push_to_nla: bool = False,
               root_motion: bool = True) -> KeyResult:  # fmt: skip
    """Key ZeroEGGS `motion` onto the FK controls of generated Rigify rig `ob` as a new action."""
    import bpy

    scene = scene or bpy.context.scene
    order, frames, basis, loc = bake(ob, motion, start_frame, scene, root_motion)
    chans = fk_channels(order, basis, loc)
    action, slot = compat.new_action(action_name, slot_name=ob.name)
    write_channels(compat.ensure_channelbag(action, slot), frames.astype(np.float64), chans)
    current, _ = compat.current_action(ob)
    if current is not None and not current.use_fake_user:
        current.use_fake_user = True
    for c in order:
        ob.pose.bones[c].rotation_mode = "QUATERNION"
    strip = None
    if push_to_nla:
        strip = compat.push_to_nla(ob, action, slot, start_frame, action.name)
        ob.animation_data.action = None
    else:
        compat.assign_action(ob, action, slot)
    return KeyResult(action, slot, int(frames[0]), int(frames[-1]), strip)
