"""Write a gesture_core Motion onto a ZeroEGGS armature as a new action, in bulk.

Why bulk: `keyframe_points.add` + `foreach_set('co', ...)` writes a minute of 75-bone motion
in well under a second, where `keyframe_insert` per key takes minutes and grows faster than
linearly. Keys land on whole scene frames; the 60 fps motion is resampled to the scene rate
(slerp for rotations, linear for the root) so the result plays in sync with the audio strip.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gesture_core import rotations as rot
from gesture_core.errors import GestureError
from gesture_core.motion import Motion

from . import compat
from .armature import RigConversion, rig_conversion

ROT_PATH = 'pose.bones["{}"].rotation_quaternion'
LOC_PATH = 'pose.bones["{}"].location'
ROOT = "Hips"


@dataclass
class KeyResult:
    """What `key_motion` made: the new action, its slot, the keyed scene frames (inclusive)."""

    action: object
    slot: object
    frame_start: int
    frame_end: int
    nla_strip: object = None


def take_action_name(audio_path, style: str, seed: int) -> str:
    """Action name for one take: '<audio stem>_<style>_s<seed>' (Blender adds .001 on clashes)."""
    stem = Path(str(audio_path)).stem if audio_path else "speech"
    clean = re.sub(r"[^\w.-]+", "_", f"{stem}_{style}").strip("_")
    return f"{clean[:50]}_s{int(seed)}"


def n_scene_frames(n_frames: int, src_fps: float, dst_fps: float) -> int:
    """Number of scene frames covering a clip of n_frames at src_fps (same rule as the 60 fps count)."""
    return max(1, int(round(n_frames / src_fps * dst_fps)))


def resample(rotations: np.ndarray, root: np.ndarray, src_fps: float, dst_fps: float, n_out: int | None = None):
    """Rotations (F, J, 4) and root positions (F, 3) at src_fps -> samples at k / dst_fps s.

    Slerp between the two neighbouring source frames for rotations, linear for positions;
    times past the last frame hold it.
    """
    F = rotations.shape[0]
    n_out = n_scene_frames(F, src_fps, dst_fps) if n_out is None else n_out
    u = np.minimum(np.arange(n_out, dtype=np.float64) * (src_fps / dst_fps), F - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, F - 1)
    t = u - i0
    if np.allclose(t, 0.0):
        return rotations[i0].copy(), root[i0].copy()
    r = rot.quat_slerp(rotations[i0], rotations[i1], t[:, None])
    p = root[i0] * (1.0 - t)[:, None] + root[i1] * t[:, None]
    return r, p


def _interp_value(name: str) -> int:
    """The integer that foreach_set expects for an interpolation enum item."""
    import bpy

    return bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[name].value


def write_channels(
    channelbag, frames: np.ndarray, channels: list[tuple[str, int, str, np.ndarray]], interpolation: str = "LINEAR"
):
    """Create one F-curve per (data_path, index, group, values) and fill all keys in bulk."""
    n = len(frames)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = frames
    ipo = np.full(n, _interp_value(interpolation), dtype=np.int32)
    takes_group = compat.fcurve_new_takes_group()
    out = []
    for data_path, index, group, values in channels:
        fc = compat.new_fcurve(channelbag, data_path, index, group, _takes_group=takes_group)
        fc.keyframe_points.add(n)
        co[:, 1] = values
        fc.keyframe_points.foreach_set("co", co.ravel())
        fc.keyframe_points.foreach_set("interpolation", ipo)
        fc.update()
        out.append(fc)
    return out


def pose_channels(conv: RigConversion, basis: np.ndarray, root_loc: np.ndarray):
    """(data_path, index, group, values) for every rotation channel of the 75 bones and the Hips location."""
    chans = []
    for j, name in enumerate(conv.names):
        for i in range(4):
            chans.append((ROT_PATH.format(name), i, name, basis[:, j, i]))
    for i in range(3):
        chans.append((LOC_PATH.format(ROOT), i, ROOT, root_loc[:, i]))
    return chans


def _keep_user_action(ob) -> None:
    """Give the armature's current action a fake user so replacing it never lets Blender drop it."""
    action, _ = compat.current_action(ob)
    if action is not None and not action.use_fake_user:
        action.use_fake_user = True


def key_motion(
    ob, motion: Motion, action_name: str, start_frame: int, scene=None, push_to_nla: bool = False
) -> KeyResult:
    """Key `motion` onto armature `ob` as a NEW action starting at scene frame `start_frame`.

    Everything that can fail (armature check, motion skeleton) is checked before the scene is
    touched. The armature's previous action stays in the file (fake user). With push_to_nla the
    new action goes onto a new NLA track at `start_frame` and the active action is cleared,
    as Blender's Push Down does.
    """
    import bpy

    scene = scene or bpy.context.scene
    conv = rig_conversion(ob)
    if motion.skeleton.names != conv.names:
        conv.motion_to_pose(motion)  # raises the specific SkeletonError
    if motion.n_frames == 0:
        raise GestureError("the motion has no frames to key")
    fps = compat.scene_fps(scene)
    r, p = resample(motion.rotations, motion.root_positions, motion.fps, fps)
    basis, loc = conv.to_pose(r, p)
    frames = start_frame + np.arange(basis.shape[0], dtype=np.float64)

    action, slot = compat.new_action(action_name, slot_name=ob.name)
    bag = compat.ensure_channelbag(action, slot)
    write_channels(bag, frames, pose_channels(conv, basis, loc))
    _keep_user_action(ob)
    for name in conv.names:
        ob.pose.bones[name].rotation_mode = "QUATERNION"
    strip = None
    if push_to_nla:
        strip = compat.push_to_nla(ob, action, slot, start_frame, action.name)
        ad = ob.animation_data
        ad.action = None
    else:
        compat.assign_action(ob, action, slot)
    return KeyResult(action, slot, int(frames[0]), int(frames[-1]), strip)
