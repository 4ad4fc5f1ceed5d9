"""Regenerate Range: part of the armature's current take made anew (the panel's seed and style), every other key kept.

Frames. A take is keyed from its speech's start frame `origin` (the sound strip's first audible frame, or the audio
file's Start Frame), one key per scene frame k sampling the 60 fps motion at k / scene_fps s (keying.resample after
operators.fit_to_scene_frames). It is read back the same way (reading.action_to_motion from origin), so the take's
60 fps frame f lies at scene frame origin + f * scene_fps / 60. A scene range a..b (inclusive) becomes the motion
frames floor((a - origin) r) .. ceil((b - origin) r) (r = 60 / scene_fps): every key in a..b is sampled from
regenerated frames only.

Keys. Only the keys at frames a..b of the take's channels (each bone's rotation_quaternion, the Hips location) are
replaced, by keys on every scene frame of the range; every other key, handles included, stays bit for bit.

Retargeted takes (a bone map, or a generated Rigify rig's FK controls) are read from the source action Generate
kept beside them (take_source), which is mended like a ZeroEGGS take; the rig's own channels are then re-keyed over
the range only, through the same retargeting, by the same key edit.

As with Generate: `prepare_regenerate` reads and checks everything on the main thread (changing nothing),
backend.Runner runs the job (backend.regenerate_job) off it, `apply_regenerated` edits the keys in one main-thread
call; the operator only glues them, and its one FINISHED makes the edit one undo step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np

from gesture_core.errors import ConfigError, GestureError, SkeletonError

from . import backend, compat, keying, operators, panels

MOTION_FPS = 60.0
_EPS = 1e-3  # frames: a key this close to the range's ends counts as inside it


@dataclass
class RegenPrepared:
    """A checked regeneration job plus where its result goes (names, not Blender pointers)."""

    prepared: operators.SceneJob  # the job as Generate would run it, with keep and regenerate set
    action: str
    origin: int  # scene frame of the take's 60 fps frame 0 (its speech's start)
    take_end: int  # the take's last keyed scene frame
    frame_start: int  # the scene range to regenerate, inclusive
    frame_end: int
    range_source: str
    source: str | None = None  # a retargeted take: its source action (take_source), read and mended with it
    retarget: dict | None = None  # ... and how Generate retargeted it

    @property
    def job(self) -> backend.WorkerJob:
        return self.prepared.job


# ----------------------------------------------------------------------------------------- the range


def scene_range(scene) -> tuple[int, int, str]:
    """(first, last, where from): the preview range when it is on, else the two selected markers, else the two
    markers when there are exactly two; ConfigError saying how to set one otherwise."""
    if scene.use_preview_range:
        return int(scene.frame_preview_start), int(scene.frame_preview_end), "the preview range"
    markers = list(scene.timeline_markers)
    chosen = [m for m in markers if m.select]
    pair = chosen if len(chosen) == 2 else markers if len(markers) == 2 else None
    if pair is None:
        raise ConfigError("no range to regenerate: turn on the timeline's preview range (clock button beside the "
                          f"frame range) or select two timeline markers (the scene has {len(markers)}, "
                          f"{len(chosen)} selected)")  # fmt: skip
    a, b = sorted(int(m.frame) for m in pair)
    return a, b, f"markers {pair[0].name!r} and {pair[1].name!r}"


def motion_frames(a: int, b: int, origin: int, scene_fps: float, n_frames: int) -> tuple[int, int]:
    """The take's 60 fps frames [start, end) behind scene frames a..b (see the module docstring); ConfigError, in
    scene frames, when gesture_core.regenerate.check_range refuses them."""
    from gesture_core.regenerate import check_range

    r = MOTION_FPS / scene_fps
    start = int(math.floor((a - origin) * r + 1e-9))
    end = min(n_frames, int(math.ceil((b - origin) * r - 1e-9)) + 1)
    try:
        return check_range(start, end, n_frames)
    except ConfigError:
        raise ConfigError(f"the range to regenerate, frames {a}-{b}, covers {max(0, end - start)} of the take's "
                          "60 fps frames: it needs at least 2") from None  # fmt: skip


# ------------------------------------------------------------------------------------------ the take


def take_channels(conv) -> list[tuple[str, int, str]]:
    """(data_path, index, group) of every channel a take keys: as keying.pose_channels writes them."""
    rot = [(keying.ROT_PATH.format(n), i, n) for n in conv.names for i in range(4)]
    return rot + [(keying.LOC_PATH.format(keying.ROOT), i, keying.ROOT) for i in range(3)]


def _take_action(ob):
    """(action, slot) of the armature's current take, or ConfigError saying there is none."""
    action, slot = compat.current_action(ob)
    if action is None:
        raise ConfigError(f"armature {ob.name!r} has no take to regenerate: generate one first, or make the take "
                          "its active action")  # fmt: skip
    return action, slot


def _take_source(ob, action):
    """(source action, retarget settings) of a take on a retargeted rig, (None, None) for one on the ZeroEGGS rig;
    ConfigError (nothing changed) for a retargeted take without a stored source."""
    from . import take_source
    from .armature import is_zeggs_armature

    if take_source.SOURCE_PROP not in action and is_zeggs_armature(ob):
        return None, None
    return take_source.source_of(action, ob.name)


def _take_span(fcurves, conv, action_name: str, ob_name: str) -> tuple[float, float]:
    """First and last keyed frame over the take's channels; ConfigError when the action keys none of them."""
    from .reading import action_frame_range

    want = {(p, i) for p, i, _ in take_channels(conv)}
    lo, hi = action_frame_range(None, [fc for fc in fcurves if (fc.data_path, fc.array_index) in want])
    if not math.isfinite(lo):
        raise ConfigError(f"action {action_name!r} on {ob_name!r} is not a take: it keys no bone rotation of the "
                          "ZeroEGGS rig")  # fmt: skip
    return lo, hi


def _retarget_check(ob, settings: dict) -> None:
    """Raise (SkeletonError) before anything changes when the rig can no longer be retargeted as Generate did."""
    from gesture_core.retarget import Retargeter

    from . import retarget_rig, rigify_rig, take_source

    bmap = take_source.bone_map(settings)
    if bmap is None:
        if not rigify_rig.is_generated_rigify(ob):
            raise SkeletonError(f"armature {ob.name!r} is no longer a generated Rigify rig, as when its take was made")
        rigify_rig.bone_map(ob)
    else:
        Retargeter(retarget_rig.target_rest(ob), bmap)


# --------------------------------------------------------------------------------------------- prepare


def prepare_regenerate(context, *, frame_range=None, **kw) -> RegenPrepared:
    """Read and check everything (changing nothing): the armature's take, the range (scene frames a..b inclusive;
    None: `scene_range`), and the job as prepare_job builds it from the same keywords (audio, style, sampling)."""
    from . import take_source
    from .armature import rig_conversion
    from .reading import action_to_motion

    scene = context.scene
    ob = operators.resolve_armature(context, kw.get("armature"))
    action, slot = _take_action(ob)
    source, settings = _take_source(ob, action)
    if source is None:
        conv, fcurves = rig_conversion(ob), compat.action_fcurves(action, slot, ob)
    else:
        _retarget_check(ob, settings)
        conv, fcurves = take_source.conversion(), compat.action_fcurves(source)
    lo, hi = _take_span(fcurves, conv, (source or action).name, ob.name)
    a, b, where = (int(frame_range[0]), int(frame_range[1]), "the given range") if frame_range else scene_range(scene)
    prepared = operators.prepare_job(context, **{**kw, "armature": ob.name, "takes": 1, "push_to_nla": False})
    try:
        origin = prepared.frame_start
        last = int(round(hi))
        if prepared.n_frames is not None:  # a sound strip: the take ends with it
            last = min(last, origin + prepared.n_frames - 1)
        if lo > origin + _EPS:
            raise ConfigError(f"take {action.name!r} starts at frame {lo:g}, after its speech (frame {origin}): "
                              "regenerate a take made from this speech")  # fmt: skip
        if not origin <= a <= b <= last:
            raise ConfigError(f"the range to regenerate, frames {a}-{b} ({where}), lies outside take "
                              f"{action.name!r} (frames {origin}-{last})")  # fmt: skip
        if source is None:
            take = action_to_motion(ob, action, origin, last, scene, slot)
        else:
            take = take_source.read(source, origin, last, scene)
        prepared.job.regenerate = motion_frames(a, b, origin, compat.scene_fps(scene), take.n_frames)
        prepared.job.keep = take
    except GestureError:
        prepared.job.cleanup()
        raise
    return RegenPrepared(prepared, action.name, origin, last, a, b, where, source and source.name, settings)


# ----------------------------------------------------------------------------------------------- apply


_NEW_KEY = {"interpolation": "LINEAR", "handle_left_type": "AUTO_CLAMPED", "handle_right_type": "AUTO_CLAMPED",
            "type": "KEYFRAME", "easing": "AUTO"}  # fmt: skip
_FLOATS = ("back", "amplitude", "period")
_FLAGS = ("select_control_point", "select_left_handle", "select_right_handle")
_PAIRS = ("co", "handle_left", "handle_right")


def _enum_value(name: str, item: str) -> int:
    return bpy.types.Keyframe.bl_rna.properties[name].enum_items[item].value


def _read_keys(kps) -> dict:
    """Every stored attribute of an F-curve's keys, as arrays in key order."""
    n = len(kps)
    out = {}
    for name in _PAIRS:
        arr = np.empty(2 * n, np.float32)
        kps.foreach_get(name, arr)
        out[name] = arr.reshape(n, 2)
    for name, dtype in [(k, np.int32) for k in _NEW_KEY] + [(k, np.float32) for k in _FLOATS] + [(k, bool) for k in _FLAGS]:
        arr = np.empty(n, dtype)
        kps.foreach_get(name, arr)
        out[name] = arr
    return out


def _new_keys(frames: np.ndarray, values: np.ndarray) -> dict:
    """Attributes of the keys a take is made of (linear, auto-clamped handles that update() computes)."""
    m = len(frames)
    co = np.stack([frames, values], axis=1).astype(np.float32)
    out = {"co": co, "handle_left": co.copy(), "handle_right": co.copy()}
    out.update({k: np.full(m, _enum_value(k, v), np.int32) for k, v in _NEW_KEY.items()})
    out.update({k: np.zeros(m, np.float32) for k in _FLOATS})
    out.update({k: np.zeros(m, bool) for k in _FLAGS})
    return out


def replace_keys(fc, frames: np.ndarray, values: np.ndarray) -> None:
    """Replace the keys of `fc` at frames[0]..frames[-1] by one key per frame; the other keys keep every attribute,
    handles too (update() would recompute the auto handles next to the range: they are put back)."""
    kps = fc.keyframe_points
    old = _read_keys(kps)
    x = old["co"][:, 0]
    keep = (x < frames[0] - _EPS) | (x > frames[-1] + _EPS)
    new = _new_keys(frames, values)
    merged = {k: np.concatenate([old[k][keep], new[k]]) for k in old}
    order = np.argsort(merged["co"][:, 0], kind="stable")
    merged = {k: v[order] for k, v in merged.items()}
    kept = ~np.r_[np.zeros(int(keep.sum()), bool), np.ones(len(frames), bool)][order]
    total = len(order)
    while len(kps) > total:
        kps.remove(kps[len(kps) - 1], fast=True)
    if len(kps) < total:
        kps.add(total - len(kps))
    for k, v in merged.items():
        kps.foreach_set(k, v.ravel())
    fc.update()
    for k in ("handle_left", "handle_right"):
        now = np.empty(2 * total, np.float32)
        kps.foreach_get(k, now)
        now = now.reshape(total, 2)
        now[kept] = merged[k][kept]
        kps.foreach_set(k, now.ravel())


def _kept_quat(fcs: list, frame: float):
    """A bone's quaternion as its kept keys give it at `frame` (None when a channel is missing)."""
    return None if any(fc is None for fc in fcs) else np.array([fc.evaluate(frame) for fc in fcs])


def _align_quats(q: np.ndarray, fcs: list, before: float | None, after: float | None) -> np.ndarray:
    """One bone's new quaternions in the hemisphere of the kept key before the range (else after it), so the joins
    interpolate the short way; where the key after the range then lies in the other hemisphere, the keys past the
    range's largest step are flipped, so the one long way round falls where the motion turns most anyway."""
    q = np.array(q, dtype=np.float64)  # continuous: to_pose / the retargeter unroll it
    a = _kept_quat(fcs, before) if before is not None else None
    b = _kept_quat(fcs, after) if after is not None else None
    ref, at = (a, 0) if a is not None else (b, -1)
    if ref is not None and float(ref @ q[at]) < 0:
        q *= -1.0
    if a is not None and b is not None and float(b @ q[-1]) < 0 and len(q) > 1:
        k = int(np.argmin(np.abs(np.sum(q[1:] * q[:-1], axis=-1)))) + 1
        q[k:] *= -1.0
    return q


def _align_signs(channels: list, curves: dict, before: float | None, after: float | None) -> list:
    """The channels with each bone's four rotation_quaternion channels aligned by `_align_quats`."""
    out = list(channels)
    quats: dict[str, dict[int, int]] = {}
    for k, (path, index, _, _) in enumerate(channels):
        if path.endswith(".rotation_quaternion"):
            quats.setdefault(path, {})[index] = k
    for path, ix in quats.items():
        if sorted(ix) != [0, 1, 2, 3]:
            continue
        q = np.stack([channels[ix[i]][3] for i in range(4)], axis=-1)
        q = _align_quats(q, [curves.get((path, i)) for i in range(4)], before, after)
        for i in range(4):
            out[ix[i]] = (*channels[ix[i]][:3], q[:, i])
    return out


@dataclass
class _Edit:
    """The range's new keys for one action: its channels, aligned and ready to write."""

    action: object
    slot: object
    curves: dict
    channels: list


def _edit(action, slot, ob, channels: list, rp: RegenPrepared) -> _Edit:
    """Plan (without changing anything) the range's keys of `channels` on (action, slot)."""
    curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(action, slot, ob)}
    before = rp.frame_start - 1 if rp.frame_start > rp.origin else None
    after = rp.frame_end + 1 if rp.frame_end < rp.take_end else None
    return _Edit(action, slot, curves, _align_signs(channels, curves, before, after))


def _write(edit: _Edit, frames: np.ndarray) -> int:
    """Replace the range's keys of every planned channel (a channel the action lost is made again)."""
    bag = None
    for path, index, group, values in edit.channels:
        fc = edit.curves.get((path, index))
        if fc is None:
            bag = bag or compat.ensure_channelbag(edit.action, edit.slot)
            fc = compat.new_fcurve(bag, path, index, group)
        replace_keys(fc, frames, values)
    return len(frames) * len(edit.channels)


def _target_channels(ob, rp: RegenPrepared, motion, r, p, scene) -> list:
    """The range's channels on a retargeted rig, as Generate keyed the take: the whole take retargeted (the root's
    reference is its first frame) and cut to the range, or a generated Rigify rig's FK controls baked at it."""
    from gesture_core.motion import Motion
    from gesture_core.retarget import Retargeter

    from . import retarget_rig, rigify_rig, take_source

    _retarget_check(ob, rp.retarget)
    root_motion = bool(rp.retarget.get("root_motion", True))
    bmap = take_source.bone_map(rp.retarget)
    if bmap is None:
        frames = np.arange(rp.frame_start, rp.frame_end + 1)
        order, _, basis, loc = rigify_rig.bake(ob, motion, rp.origin, scene, root_motion, frames)
        return rigify_rig.fk_channels(order, basis, loc)
    rt = Retargeter(retarget_rig.target_rest(ob), bmap, motion.skeleton)
    basis, loc = rt.pose(Motion.from_root(motion.skeleton, compat.scene_fps(scene), p, r), root_motion)
    k0, k1 = rp.frame_start - rp.origin, rp.frame_end - rp.origin + 1
    return retarget_rig.retarget_channels(rt, basis[k0:k1], loc[k0:k1])


def apply_regenerated(context, rp: RegenPrepared, motion) -> int:
    """Key the regenerated take's frames rp.frame_start..rp.frame_end onto the take (and, for a retargeted take, onto
    its source action too); returns the keys written. Everything that can fail is checked before the first key
    changes."""
    from . import take_source
    from .armature import rig_conversion

    ob = bpy.data.objects.get(rp.prepared.armature)
    if ob is None:
        raise SkeletonError(f"armature {rp.prepared.armature!r} was removed while regenerating")
    action, slot = compat.current_action(ob)
    if action is None or action.name != rp.action:
        raise GestureError(f"the take {rp.action!r} is no longer {ob.name!r}'s active action; nothing was changed")
    source = bpy.data.actions.get(rp.source) if rp.source else None
    if rp.source and source is None:
        raise GestureError(f"the take's source action {rp.source!r} was removed while regenerating; nothing was changed")
    scene = bpy.data.scenes.get(rp.prepared.scene) or context.scene
    conv = take_source.conversion() if source is not None else rig_conversion(ob)
    r, p = keying.resample(motion.rotations, motion.root_positions, motion.fps, compat.scene_fps(scene),
                           rp.take_end - rp.origin + 1)  # fmt: skip
    k0, k1 = rp.frame_start - rp.origin, rp.frame_end - rp.origin + 1
    zeggs = keying.pose_channels(conv, *conv.to_pose(r[k0:k1], p[k0:k1]))
    if source is None:
        edits = [_edit(action, slot, ob, zeggs, rp)]
    else:  # everything planned (the Rigify bake included) before either action changes
        target = _target_channels(ob, rp, motion, r, p, scene)
        edits = [_edit(source, compat.action_slot_for(source), None, zeggs, rp), _edit(action, slot, ob, target, rp)]
    frames = np.arange(rp.frame_start, rp.frame_end + 1, dtype=np.float64)
    return sum(_write(e, frames) for e in edits)


# -------------------------------------------------------------------------------------------- all three


def regenerate(context, report, **kw) -> set:
    """Regenerate Range in this thread: prepare_regenerate, run, finish (see operators.run_here)."""
    return operators.run_here(context, report, prepare_regenerate, finish, **kw)


def finish(context, report, rp: RegenPrepared, runner: backend.Runner) -> set:
    """Turn a finished runner into the key edit (done) or one report (failed / cancelled)."""
    if runner.state == "cancelled":
        report({"WARNING"}, "Regeneration cancelled; nothing was changed")
        return {"CANCELLED"}
    if runner.state != "done":
        report({"ERROR"}, runner.error or f"regeneration ended in state {runner.state!r}")
        return {"CANCELLED"}
    try:
        apply_regenerated(context, rp, runner.result[0])
    except GestureError as e:
        report({"ERROR"}, operators._line(e))
        return {"CANCELLED"}
    report({"INFO"}, f"Regenerated frames {rp.frame_start}-{rp.frame_end} of {rp.action!r} on "
                     f"{rp.prepared.armature!r} (seed {rp.job.seeds[0]}, style {rp.prepared.style_name})")
    return {"FINISHED"}


# ----------------------------------------------------------------------------------------------- the UI


class GESTURE_OT_regenerate_range(operators.WorkerOperator, bpy.types.Operator):
    """Regenerate only a frame range of the armature's current take (the preview range, else two timeline
    markers) with the panel's seed and style; every key outside the range stays as it is"""

    bl_idname = "gesture.regenerate_range"
    bl_label = "Regenerate Range"
    prepare, run_now, complete = staticmethod(prepare_regenerate), staticmethod(regenerate), staticmethod(finish)


class GESTURE_PT_regenerate(panels.SidebarPanel, bpy.types.Panel):
    """Which frames of which take Regenerate Range would replace, and its button."""

    bl_parent_id = "GESTURE_PT_main"
    bl_label = "Regenerate Range"
    bl_idname = "GESTURE_PT_regenerate"

    def draw(self, context):
        layout = self.layout
        s = getattr(context.scene, "gesture_settings", None)
        if s is None:
            return
        try:
            a, b, source = scene_range(context.scene)
            layout.label(text=f"Frames {a}-{b} ({source})", icon="PREVIEW_RANGE")
        except ConfigError as e:
            panels._wrapped(layout, str(e), "INFO")
        try:
            ob = operators.resolve_armature(context, s.armature.name if s.armature else None)
            action, _ = compat.current_action(ob)
        except GestureError:
            action = None
        layout.label(text=f"Take: {action.name}" if action else "Take: (none)", icon="ACTION")
        if action is not None:
            _draw_source(layout, ob, action)
        layout.label(text="With the Seed and Style above", icon="INFO")
        layout.operator(GESTURE_OT_regenerate_range.bl_idname, icon="FILE_REFRESH")


def _draw_source(layout, ob, action) -> None:
    """For a retargeted take: the source action it is read from, or why it cannot be regenerated."""
    from . import panels

    try:
        source, _ = _take_source(ob, action)
    except GestureError as e:
        panels._wrapped(layout, str(e), "ERROR")
        return
    if source is not None:
        layout.label(text=f"Read from: {source.name}", icon="ARMATURE_DATA")


classes = (GESTURE_OT_regenerate_range, GESTURE_PT_regenerate)
