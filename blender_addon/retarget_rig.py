"""Key ZeroEGGS motion onto any humanoid armature in Blender, through gesture_core.retarget.

Why thin: the maths lives in gesture_core.retarget (no bpy); this module only reads the armature's
rest bones, chooses the bone map (detected, or a JSON file) and writes one action with the bulk
keying helpers. Everything that can fail is checked before the file is touched.
"""

from __future__ import annotations

import numpy as np

from gesture_core import bone_map as bm
from gesture_core import retarget as rt
from gesture_core.errors import GestureError, SkeletonError
from gesture_core.motion import Motion

from . import compat
from .keying import LOC_PATH, ROT_PATH, KeyResult, resample, write_channels

BONE_MAP_PROP = "gesture_bone_map"  # armature-data custom property: a bone map JSON saved with the file


def target_rest(ob) -> rt.TargetRest:
    """Rest bones of an armature object as NumPy arrays (armature space)."""
    bones = list(ob.data.bones)
    index = {b.name: i for i, b in enumerate(bones)}
    parents = [index[b.parent.name] if b.parent is not None else -1 for b in bones]
    rest = np.array([np.array(b.matrix_local, dtype=np.float64) for b in bones])
    tails = np.array([tuple(b.tail_local) for b in bones], dtype=np.float64)
    local = np.array([bool(b.use_local_location) for b in bones])
    return rt.TargetRest([b.name for b in bones], parents, rest, tails, local)


def bone_map_for(ob, path: str | None = None) -> bm.BoneMap:
    """The bone map for `ob`: from `path` (a JSON file), else one saved on the armature, else detected.

    Raises SkeletonError (or BoneMapError) naming what is missing or wrong.
    """
    if ob is None or ob.type != "ARMATURE":
        raise SkeletonError(f"object {getattr(ob, 'name', None)!r} is not an armature")
    names = [b.name for b in ob.data.bones]
    if path:
        import bpy

        path = bpy.path.abspath(path)
        return bm.validate_bone_map(bm.load_bone_map(path), names, path)
    stored = stored_map(ob)
    if stored is not None:
        return bm.validate_bone_map(stored, names, f"bone map stored on {ob.name!r}")
    rest = target_rest(ob)
    bmap = bm.check_detected(bm.detect_bone_map(rest.names, rest.parents), ob.name)
    return bm.validate_bone_map(bmap, names, f"bone map detected on {ob.name!r}")


def retarget_channels(r: rt.Retargeter, basis: np.ndarray, loc: np.ndarray) -> list:
    """(data_path, index, group, values) of the bones the retargeter poses, plus the hips location."""
    chans = []
    names = r.target.names
    for b in r.keyed:
        for i in range(4):
            chans.append((ROT_PATH.format(names[b]), i, names[b], basis[:, b, i]))
    for i in range(3):
        chans.append((LOC_PATH.format(names[r.hips]), i, names[r.hips], loc[:, i]))
    return chans


def key_retargeted(
    ob,
    motion: Motion,
    action_name: str,
    start_frame: int,
    scene=None,
    push_to_nla: bool = False,
    bone_map: bm.BoneMap | None = None,
    root_motion: bool = True,
) -> KeyResult:
    """Key ZeroEGGS `motion` onto any humanoid armature `ob` as a NEW action (same contract as keying.key_motion)."""
    import bpy

    scene = scene or bpy.context.scene
    bmap = bone_map if bone_map is not None else bone_map_for(ob)
    r = rt.Retargeter(target_rest(ob), bmap, motion.skeleton)
    if motion.n_frames == 0:
        raise GestureError("the motion has no frames to key")
    fps = compat.scene_fps(scene)
    rots, root = resample(motion.rotations, motion.root_positions, motion.fps, fps)
    basis, loc = r.pose(Motion.from_root(motion.skeleton, fps, root, rots), root_motion)
    frames = start_frame + np.arange(basis.shape[0], dtype=np.float64)

    action, slot = compat.new_action(action_name, slot_name=ob.name)
    bag = compat.ensure_channelbag(action, slot)
    write_channels(bag, frames, retarget_channels(r, basis, loc))
    current, _ = compat.current_action(ob)
    if current is not None and not current.use_fake_user:
        current.use_fake_user = True
    for b in r.keyed:
        ob.pose.bones[r.target.names[b]].rotation_mode = "QUATERNION"
    strip = None
    if push_to_nla:
        strip = compat.push_to_nla(ob, action, slot, start_frame, action.name)
        ob.animation_data.action = None
    else:
        compat.assign_action(ob, action, slot)
    return KeyResult(action, slot, int(frames[0]), int(frames[-1]), strip)


def store_bone_map(ob, bmap: bm.BoneMap) -> None:
    """Save a bone map on the armature data (it then overrides detection for this armature)."""
    ob.data[BONE_MAP_PROP] = bmap.to_json()


def stored_map(ob) -> bm.BoneMap | None:
    """The bone map saved on the armature data, or None."""
    import json

    text = ob.data.get(BONE_MAP_PROP) if ob is not None and ob.type == "ARMATURE" else None
    if not text:
        return None
    return bm.BoneMap(dict(json.loads(str(text))["bones"]))


def map_rows(ob) -> list[bm.Row]:
    """The map of `ob` as rows for display (failed rows have ok=False); never raises.

    A stored map: one row per entry (failed: the bone is not in the armature); else the detected body parts.
    """
    if ob is None or ob.type != "ARMATURE":
        return []
    stored = stored_map(ob)
    if stored is not None:
        have = set(ob.data.bones.keys())
        rows = [bm.Row(src, src, bone, bone in have, "" if bone in have else "no such bone")
                for bone, src in stored.bones.items()]  # fmt: skip
        mapped = set(stored.bones.values())
        return [bm.Row(j, j, "", False, "required, not mapped") for j in bm.REQUIRED_SOURCES if j not in mapped] + rows
    rest = target_rest(ob)
    return bm.detect_bone_map(rest.names, rest.parents).rows
