"""Read scene data back into gesture_core terms: a style action -> Motion, a sound strip -> audio file + timing.

Actions are read by evaluating their F-curves at the 60 fps sample times (no frame_set, so the
scene and the depsgraph are never touched), in whatever rotation mode the curves use.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass

import numpy as np

from gesture_core import rotations as rot
from gesture_core.errors import AudioError, ConfigError, SkeletonError
from gesture_core.motion import Motion

from . import compat
from .armature import rig_conversion

_PATH_RE = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')
_AXIS = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}
MOTION_FPS = 60.0


# ---------------------------------------------------------------------------------------------
# actions


def _bone_curves(fcurves) -> dict[str, dict[str, dict[int, object]]]:
    out: dict[str, dict[str, dict[int, object]]] = {}
    for fc in fcurves:
        m = _PATH_RE.match(fc.data_path)
        if m is None:
            continue
        bone = m.group(1).replace('\\"', '"').replace("\\\\", "\\")
        out.setdefault(bone, {}).setdefault(m.group(2), {})[fc.array_index] = fc
    return out


def _euler_to_quat(angles: np.ndarray, mode: str) -> np.ndarray:
    """Blender Euler (x, y, z) angles in `mode` (axes applied in the order written) -> wxyz."""
    q = rot.quat_identity(angles.shape[:-1])
    for axis in mode:
        k = "XYZ".index(axis)
        q = rot.quat_mul(rot.axis_angle_to_quat(angles[..., k : k + 1] * _AXIS[axis]), q)
    return q


def _sample(curves: dict[int, object], size: int, default, times: np.ndarray) -> np.ndarray:
    out = np.empty((len(times), size))
    for i in range(size):
        fc = curves.get(i)
        if fc is None:
            out[:, i] = default[i]
        else:
            ev = fc.evaluate
            out[:, i] = [ev(t) for t in times]
    return out


def _bone_rotation(pb, chans: dict, times: np.ndarray) -> np.ndarray:
    """(T, 4) basis rotation of one bone at `times` from its curves (pose value where unkeyed; pb None: rest)."""
    if pb is None:
        return rot.quat_normalize(_sample(chans.get("rotation_quaternion", {}), 4, (1.0, 0.0, 0.0, 0.0), times))
    if "rotation_quaternion" in chans or (
        pb.rotation_mode == "QUATERNION" and not chans.keys() & {"rotation_euler", "rotation_axis_angle"}
    ):
        return rot.quat_normalize(
            _sample(chans.get("rotation_quaternion", {}), 4, tuple(pb.rotation_quaternion), times)
        )
    if "rotation_euler" in chans or pb.rotation_mode in ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"):
        mode = pb.rotation_mode if len(pb.rotation_mode) == 3 else "XYZ"
        return _euler_to_quat(_sample(chans.get("rotation_euler", {}), 3, tuple(pb.rotation_euler), times), mode)
    aa = _sample(chans.get("rotation_axis_angle", {}), 4, tuple(pb.rotation_axis_angle), times)
    axis = aa[:, 1:] / np.maximum(np.linalg.norm(aa[:, 1:], axis=1, keepdims=True), 1e-12)
    return rot.axis_angle_to_quat(axis * aa[:, :1])


def action_frame_range(action, fcurves=None) -> tuple[float, float]:
    """First and last keyed frame over the given F-curves (all of the action's slot by default)."""
    fcurves = compat.action_fcurves(action) if fcurves is None else fcurves
    lo, hi = np.inf, -np.inf
    for fc in fcurves:
        if len(fc.keyframe_points):
            a, b = fc.range()
            lo, hi = min(lo, a), max(hi, b)
    return float(lo), float(hi)


def action_to_motion(
    ob,
    action,
    frame_start: float | None = None,
    frame_end: float | None = None,
    scene=None,
    slot=None,
    fps: float = MOTION_FPS,
) -> Motion:
    """Motion (60 fps) of `action` as played on the ZeroEGGS armature `ob`, over scene frames [start, end].

    The range defaults to the action's keyed range and must lie inside it. Scene frames are
    converted to time with the scene rate (fps / fps_base); a range of n scene frames gives
    round(n / scene_fps * 60) samples, sample f at scene frame start + f * scene_fps / 60.
    Raises SkeletonError for a wrong armature or an action that animates no ZeroEGGS bone,
    ConfigError for a range outside the action.
    """
    import bpy

    scene = scene or bpy.context.scene
    conv = rig_conversion(ob)
    if action is None:
        raise SkeletonError("no style action given")
    return curves_to_motion(conv, compat.action_fcurves(action, slot, ob), ob.pose.bones, frame_start, frame_end,
                            scene, action.name, fps)  # fmt: skip


def curves_to_motion(conv, fcurves, pose_bones, frame_start, frame_end, scene, name: str, fps: float = MOTION_FPS):
    """action_to_motion on F-curves keyed for the rig `conv` describes; pose_bones (None: the rest pose) give the
    values and rotation modes of unkeyed channels. Shared with take_source, whose actions play on no object."""
    curves = _bone_curves(fcurves)
    used = [n for n in conv.names if n in curves]
    if not fcurves or not used:
        raise SkeletonError(
            f"action {name!r} animates none of the 75 ZeroEGGS bones" + ("" if fcurves else " (it has no F-curves)")
        )
    lo, hi = action_frame_range(None, fcurves)
    a = lo if frame_start is None else float(frame_start)
    b = hi if frame_end is None else float(frame_end)
    if b < a:
        raise ConfigError(f"style range {a:g}-{b:g} of action {name!r} ends before it starts")
    if a < lo - 1e-3 or b > hi + 1e-3:
        raise ConfigError(f"style range {a:g}-{b:g} lies outside the keys of action {name!r} (frames {lo:g}-{hi:g})")
    scene_rate = compat.scene_fps(scene)
    n = max(1, int(round((b - a + 1.0) / scene_rate * fps)))
    times = np.minimum(a + np.arange(n) * (scene_rate / fps), b)

    basis = np.empty((n, len(conv.names), 4))
    for j, bone in enumerate(conv.names):
        pb = pose_bones[bone] if pose_bones is not None else None
        basis[:, j] = _bone_rotation(pb, curves.get(bone, {}), times)
    root = curves.get("Hips", {}).get("location", {})
    rest = tuple(pose_bones["Hips"].location) if pose_bones is not None else (0.0, 0.0, 0.0)
    return conv.pose_to_motion(basis, _sample(root, 3, rest, times), fps)


# ---------------------------------------------------------------------------------------------
# sound strips


@dataclass
class SoundInfo:
    """Where a sound strip's audio is and how it sits on the timeline.

    path: absolute audio file (a temp copy for packed sounds, `is_temp` True).
    frame_start / frame_end: first and one-past-last audible scene frame (the strip as trimmed).
    offset: seconds into the file at frame_start (trim + sound offset).
    duration: audible seconds (frame_end - frame_start at the scene rate).
    """

    path: str
    strip_name: str
    frame_start: int
    frame_end: int
    offset: float
    duration: float
    fps: float
    is_temp: bool = False


def sound_strips(scene) -> list:
    return [s for s in compat.sequencer_strips(scene) if s.type == "SOUND"]


def find_sound_strip(scene, name: str | None = None):
    """The named sound strip, else the active strip if it is a sound, else the only sound strip."""
    strips = sound_strips(scene)
    if name:
        for s in strips:
            if s.name == name:
                return s
        raise AudioError(None, f"scene {scene.name!r} has no sound strip named {name!r}")
    se = scene.sequence_editor
    active = getattr(se, "active_strip", None) if se is not None else None
    if active is not None and active.type == "SOUND":
        return active
    if len(strips) == 1:
        return strips[0]
    if not strips:
        raise AudioError(None, f"scene {scene.name!r} has no sound strip: add the speech in the Video Sequencer")
    raise AudioError(None, f"scene {scene.name!r} has {len(strips)} sound strips: make the speech strip active")


def _packed_to_temp(sound, temp_dir: str | None) -> str:
    base = os.path.basename(sound.filepath.replace("\\", "/")) or f"{sound.name}.wav"
    folder = tempfile.mkdtemp(prefix="speech_gestures_", dir=temp_dir)
    path = os.path.join(folder, base)
    with open(path, "wb") as f:
        f.write(bytes(sound.packed_file.data))
    return path


def sound_strip_info(strip, scene=None, temp_dir: str | None = None) -> SoundInfo:
    """Resolve a sound strip to an absolute audio file and its timing; AudioError on unusable strips."""
    import bpy

    scene = scene or bpy.context.scene
    if strip is None or strip.type != "SOUND":
        raise AudioError(None, f"strip {getattr(strip, 'name', None)!r} is not a sound strip")
    sound = strip.sound
    if sound is None:
        raise AudioError(None, f"sound strip {strip.name!r} has no sound data")
    raw = sound.filepath
    shown = bpy.path.abspath(raw, library=sound.library) if raw else raw
    if strip.mute:
        raise AudioError(shown, f"sound strip {strip.name!r} is muted")
    dur_frames = int(strip.frame_final_duration)
    if dur_frames <= 0 or strip.frame_final_end <= strip.frame_final_start:
        raise AudioError(shown, f"sound strip {strip.name!r} has zero length")
    is_temp = sound.packed_file is not None
    path = _packed_to_temp(sound, temp_dir) if is_temp else shown
    path = os.path.normpath(path) if path else path
    if not path:
        raise AudioError(raw, f"sound strip {strip.name!r} has no file path")
    if not os.path.isfile(path):
        raise AudioError(path, f"audio file of sound strip {strip.name!r} not found")
    fps = compat.scene_fps(scene)
    skip = (strip.frame_final_start - strip.frame_start) / fps
    offset = skip + float(getattr(strip, "sound_offset", 0.0))
    return SoundInfo(
        path=path,
        strip_name=strip.name,
        frame_start=int(strip.frame_final_start),
        frame_end=int(strip.frame_final_end),
        offset=offset,
        duration=dur_frames / fps,
        fps=fps,
        is_temp=is_temp,
    )
