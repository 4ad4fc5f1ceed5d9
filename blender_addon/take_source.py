"""A retargeted take's source motion, kept beside it so Regenerate Range can read the model's frames back exactly.

A take keyed onto another humanoid (a bone map, or a generated Rigify rig's FK controls) cannot be turned back into
the 75 ZeroEGGS joints. So Generate also keys the motion it retargeted as a companion action on the ZeroEGGS bone
names, linked from the take by SOURCE_PROP. Why an action (not an array store): it is saved, undone and shown
like any other data, and it is read and mended with exactly the code of a ZeroEGGS take (reading, replace_keys).
Why the take's own scene frames (not 60 fps frames): a take is a function of those samples only, so reading the
source back gives the 60 fps motion the ZeroEGGS path would read, and a regenerated range updates both actions
from the same resampled frames. The values are the motion's own numbers (see `conversion`): each joint's local
rotation and the root's position in cm, so the action plays on no rig, and is named to say what it is.
"""

from __future__ import annotations

import functools
import json

import numpy as np

from gesture_core.errors import ConfigError

from . import compat, keying

SOURCE_PROP = "speech_gestures_source"  # on the take action: the name of its source action
RETARGET_PROP = "speech_gestures_retarget"  # on the take action: how Generate retargeted it (JSON)
NAME_PREFIX = "ZeroEGGS source "


@functools.cache
def conversion():
    """A RigConversion whose pose channels are the motion's own numbers: the ZeroEGGS skeleton at rest in gesture
    axes (zero pose, every bone frame the identity), so basis = the joint's local rotation, loc = root - rest root."""
    from gesture_core import rotations as rot
    from gesture_core.skeleton import zeggs

    from .armature import RigConversion

    sk = zeggs()
    _, heads = rot.forward_kinematics(rot.quat_identity(sk.n_joints), sk.offsets, sk.parents)
    return RigConversion.from_rest(heads, rot.quat_identity(sk.n_joints), "zero_pose", True)


def store(take_action, motion, start_frame: int, scene, bone_map=None, root_motion: bool = True):
    """Key `motion` (as Generate keyed it onto the rig, from `start_frame`) as the take's source action, linked from
    the take; bone_map: the map Generate retargeted with (None: a generated Rigify rig's FK controls)."""
    conv = conversion()
    fps = compat.scene_fps(scene)
    r, p = keying.resample(motion.rotations, motion.root_positions, motion.fps, fps)
    basis, loc = conv.to_pose(r, p)
    frames = start_frame + np.arange(basis.shape[0], dtype=np.float64)
    action, slot = compat.new_action(NAME_PREFIX + take_action.name, slot_name="ZeroEGGS")
    keying.write_channels(compat.ensure_channelbag(action, slot), frames, keying.pose_channels(conv, basis, loc))
    action.use_fake_user = True  # played by no object: kept by the file
    take_action[SOURCE_PROP] = action.name
    take_action[RETARGET_PROP] = json.dumps({"bone_map": None if bone_map is None else dict(bone_map.bones),
                                             "root_motion": bool(root_motion)})  # fmt: skip
    return action


def source_of(take_action, rig_name: str):
    """(source action, retarget settings) of a take on a retargeted rig; ConfigError (one line) when it has none."""
    import bpy

    name = take_action.get(SOURCE_PROP)
    source = bpy.data.actions.get(str(name)) if name else None
    if source is None or not take_action.get(RETARGET_PROP):
        raise ConfigError(f"take {take_action.name!r} on {rig_name!r} has no stored ZeroEGGS source motion (it was "
                          "made before Regenerate Range supported retargeted rigs, or keyed by hand): generate it "
                          "anew to regenerate a range of it")  # fmt: skip
    return source, json.loads(str(take_action[RETARGET_PROP]))


def bone_map(settings: dict):
    """The bone map Generate used (None: a generated Rigify rig's FK controls)."""
    from gesture_core import bone_map as bm

    bones = settings.get("bone_map")
    return None if bones is None else bm.BoneMap(dict(bones))


def read(source, frame_start: float, frame_end: float, scene):
    """The 60 fps Motion of a source action over scene frames frame_start..frame_end (as reading.action_to_motion
    reads a take on the ZeroEGGS rig)."""
    from .reading import curves_to_motion

    return curves_to_motion(conversion(), compat.action_fcurves(source), None, frame_start, frame_end, scene,
                            source.name)  # fmt: skip
