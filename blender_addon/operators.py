"""Generate operator and its three plain steps: prepare (main thread), run (worker), apply (main thread).

- `prepare_job(context, **kw)` reads everything from Blender into a backend.WorkerJob (NumPy + paths) and checks
  every input, raising a GestureError that names the problem; it changes nothing in the file.
- `backend.Runner` runs the job off the main thread (a thread in this Python, or a worker subprocess).
- `apply_result(context, prepared, motions)` keys all takes in one main-thread call; on any failure it
  removes what it made and restores the armature's animation, so the file is as before.

The operator only glues them: invoke starts the runner and a modal timer; modal() (on the main thread)
mirrors progress and applies the result when it arrives, then returns FINISHED, which makes the whole edit
one undo step (bl_options UNDO). Cancel, Esc or a failure return CANCELLED without touching the scene.
execute() runs the same three steps synchronously (scripts, headless, module mode without an event loop).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field

import bpy
from bpy.props import BoolProperty

from gesture_core.errors import AudioError, ConfigError, GestureError, SkeletonError
from gesture_core.sampling import SamplingOptions, check_blend_weight

from . import backend

# ------------------------------------------------------------------------------------- prepare


@dataclass
class SceneJob:
    """A checked job plus where its result goes (names, not Blender pointers: the file may change meanwhile)."""

    job: backend.WorkerJob
    armature: str
    scene: str
    frame_start: int
    n_frames: int | None  # scene frames to key (the strip's length), None: the whole generated motion
    audio_name: str
    style_name: str
    push_to_nla: bool = False
    seeds: list[int] = field(default_factory=list)
    bone_map: str | None = None  # JSON file forcing retargeting with this map (None: ZeroEGGS rig or detected map)
    root_motion: bool = True  # retargeting: keep the root's travel (False: in place)


def resolve_armature(context, name: str | None = None, bone_map: str | None = None):
    """The armature to animate: the ZeroEGGS rig, or any humanoid that a bone map fits (detected, or the
    JSON file `bone_map`); SkeletonError names what the candidate lacks."""
    from . import armature as arm

    if name:
        ob = bpy.data.objects.get(name)
        if ob is None:
            raise SkeletonError(f"no object named {name!r} in this file")
        return _usable(ob, bone_map)
    active = getattr(context, "active_object", None)
    if active is not None and active.type == "ARMATURE":
        return _usable(active, bone_map)  # the user picked this one: name what it lacks rather than look elsewhere
    ob = arm.find_armature(context)
    if ob is not None:
        return ob
    others = [o for o in context.scene.objects if o.type == "ARMATURE"]
    if len(others) == 1:
        return _usable(others[0], bone_map)
    arm.check_armature(None)


def _usable(ob, bone_map: str | None = None):
    """`ob` when it is the ZeroEGGS rig (and no bone map is forced) or a humanoid that can be retargeted."""
    from . import armature as arm
    from . import retarget_rig

    if ob.type != "ARMATURE":
        arm.check_armature(ob)
    if bone_map is None and arm.is_zeggs_armature(ob):
        return ob
    from . import rigify_rig

    if bone_map is None and rigify_rig.is_generated_rigify(ob):
        rigify_rig.bone_map(ob)  # its FK controls, through the ORG layer
        return ob
    miss = arm.missing_bones(ob)
    if bone_map is None and not miss:
        arm.check_armature(ob)  # ZeroEGGS names with another hierarchy: say so
    try:
        retarget_rig.bone_map_for(ob, bone_map)
    except SkeletonError as e:
        if bone_map is not None:
            raise
        why = str(e).removeprefix(f"armature {ob.name!r} ")
        raise SkeletonError(f"armature {ob.name!r} is not the ZeroEGGS rig ({len(miss)} of 75 bones missing) and {why}"
                            ) from None  # fmt: skip
    return ob


def style_armature_for(action, target):
    """The armature an action was made for: a ZeroEGGS armature playing it (active or in the NLA), else target."""
    from . import armature as arm

    for ob in bpy.data.objects:
        ad = getattr(ob, "animation_data", None)
        if ob is target or ob.type != "ARMATURE" or ad is None:
            continue
        uses = ad.action == action or any(s.action == action for t in ad.nla_tracks for s in t.strips)
        if uses:
            if not arm.is_zeggs_armature(ob):
                arm.check_armature(ob)
            return ob
    return target


def _style_source(context, spec: dict | None, target, frame_range, checkpoint: str, what: str):
    from . import reading

    if not spec or not spec.get("kind"):
        raise ConfigError(f"no {what} given: choose an action or a label")
    kind = spec["kind"]
    if kind == "ACTION":
        name = spec.get("action")
        if not name:
            raise ConfigError(f"no {what} action chosen")
        action = bpy.data.actions.get(name)
        if action is None:
            raise ConfigError(f"{what} action {name!r} not found in this file")
        owner = style_armature_for(action, target)
        a, b = frame_range if frame_range else (None, None)
        motion = reading.action_to_motion(owner, action, a, b, context.scene)
        if motion.n_frames < backend.STYLE_MIN_FRAMES:
            raise ConfigError(
                f"{what} action {name!r}: {motion.n_frames} frames at 60 fps, need at least "
                f"{backend.STYLE_MIN_FRAMES} (one second)"
            )
        return backend.StyleSource(motion=motion, name=action.name)
    if kind == "LABEL":
        label = spec.get("label")
        labels = backend.checkpoint_labels(checkpoint)
        if not label or label not in labels:
            known = ", ".join(labels) if labels else "none (this checkpoint stores no labels)"
            raise ConfigError(f"unknown {what} label {label!r}; known labels: {known}")
        return backend.StyleSource(label=label, name=label)
    if kind == "BVH":
        path = bpy.path.abspath(spec.get("bvh") or "")
        if not path or not os.path.isfile(path):
            raise ConfigError(f"{path or '(empty)'}: {what} BVH does not exist")
        rng = tuple(frame_range) if frame_range else None
        return backend.StyleSource(bvh=path, frame_range=rng, name=os.path.splitext(os.path.basename(path))[0])
    raise ConfigError(f"unknown {what} kind {kind!r}")


def prepare_job(
    context,
    *,
    armature: str | None = None,
    audio_strip: str | None = None,
    audio_file: str | None = None,
    audio_start: int = 1,
    style: dict | None = None,
    style_range=None,
    blend: dict | None = None,
    blend_weight: float = 0.5,
    seed: int = 0,
    takes: int = 1,
    options: SamplingOptions | None = None,
    push_to_nla: bool = False,
    checkpoint: str | None = None,
    device: str | None = None,
    first_pose: str | None = None,
    bone_map: str | None = None,
    root_motion: bool = True,
) -> SceneJob:
    """Read and check all inputs (see the module docstring). style/blend: {"kind": "ACTION"|"LABEL"|"BVH",
    "action"|"label"|"bvh": ...}; style_range: scene frames (start, end) inclusive for an action, BVH frames
    [start, end) for a BVH (as the CLI's --style-range). options: how to sample (None: the defaults); a field of
    None is the checkpoint's recommendation."""
    from . import preferences, reading

    scene = context.scene
    ob = resolve_armature(context, armature, bone_map or None)
    ckpt = str(backend.check_checkpoint(checkpoint or preferences.checkpoint_path(context)))
    if int(takes) < 1:
        raise ConfigError(f"takes must be at least 1, got {takes}")
    options = options or SamplingOptions()
    options.validate(backend.model_sampling(ckpt))  # given values only: the worker resolves the rest with the model
    temp_dir = None
    if audio_file is not None:  # "File" chosen: an empty path is an error, never a silent fall back to a strip
        if not audio_file.strip():
            raise AudioError(None, "no audio file given: choose the speech file, or use a sound strip")
        path = os.path.normpath(bpy.path.abspath(audio_file))
        backend.check_audio_file(path)
        offset, duration, start, n_frames, audio_name = 0.0, None, int(audio_start), None, path
    else:
        strip = reading.find_sound_strip(scene, audio_strip)
        info = reading.sound_strip_info(strip, scene)
        if info.is_temp:
            temp_dir = os.path.dirname(info.path)
        try:
            backend.check_audio_file(info.path)
        except AudioError:
            if temp_dir:
                shutil.rmtree(temp_dir, ignore_errors=True)
            raise
        path, offset, duration = info.path, info.offset, info.duration
        start, n_frames = info.frame_start, info.frame_end - info.frame_start
        audio_name = strip.sound.filepath or strip.name
    try:
        style_src = _style_source(context, style, ob, style_range, ckpt, "style")
        blend_src = _style_source(context, blend, ob, None, ckpt, "blend style") if blend else None
        if blend_src is not None:
            check_blend_weight(blend_weight)
    except GestureError:
        if temp_dir:
            shutil.rmtree(temp_dir, ignore_errors=True)
        raise
    seeds = [int(seed) + k for k in range(int(takes))]
    style_name = style_src.name + (f"+{blend_src.name}" if blend_src is not None else "")
    job = backend.WorkerJob(
        audio_path=path,
        style=style_src,
        seeds=seeds,
        audio_offset=offset,
        audio_duration=duration,
        blend=blend_src,
        blend_weight=float(blend_weight),
        options=options,
        first_pose=bpy.path.abspath(first_pose) if first_pose else None,
        checkpoint=ckpt,
        device=device or preferences.device(context),
        audio_name=audio_name,
        temp_dir=temp_dir,
    )
    return SceneJob(job, ob.name, scene.name, start, n_frames, audio_name, style_name, bool(push_to_nla), seeds,
                    bone_map or None, bool(root_motion))  # fmt: skip


# --------------------------------------------------------------------------------------- apply


def fit_to_scene_frames(motion, n_scene: int, scene_fps: float):
    """The 60 fps motion cut or held so that keying it at scene_fps yields exactly n_scene frames."""
    from gesture_core.motion import Motion

    from .keying import n_scene_frames

    want = max(1, int(round(n_scene * motion.fps / scene_fps)))
    for cand in (want, want - 1, want + 1):
        if cand >= 1 and n_scene_frames(cand, motion.fps, scene_fps) == n_scene:
            want = cand
            break
    if want <= motion.n_frames:
        return motion.slice(0, want)
    pad = want - motion.n_frames
    import numpy as np

    pos = np.concatenate([motion.positions, np.repeat(motion.positions[-1:], pad, axis=0)])
    rots = np.concatenate([motion.rotations, np.repeat(motion.rotations[-1:], pad, axis=0)])
    return Motion(motion.skeleton, motion.fps, pos, rots)


def apply_result(context, prepared: SceneJob, motions) -> list:
    """Key every take as a new action on the armature, all or nothing; returns the keying.KeyResults."""
    from . import compat, retarget_rig, rigify_rig, take_source
    from .armature import is_zeggs_armature, rig_conversion
    from .keying import key_motion, take_action_name

    ob = bpy.data.objects.get(prepared.armature)
    if ob is None:
        raise SkeletonError(f"armature {prepared.armature!r} was removed while generating")
    scene = bpy.data.scenes.get(prepared.scene) or context.scene
    bmap = rigify = None
    if prepared.bone_map is None and is_zeggs_armature(ob):
        rig_conversion(ob)  # raises before anything changes
    elif prepared.bone_map is None and rigify_rig.is_generated_rigify(ob):
        rigify = rigify_rig.bone_map(ob)
    else:  # any other humanoid: retarget (the map is checked before anything changes)
        bmap = retarget_rig.bone_map_for(ob, prepared.bone_map)
    if len(motions) != len(prepared.seeds):
        raise GestureError(f"expected {len(prepared.seeds)} takes, got {len(motions)}")
    fps = compat.scene_fps(scene)
    if prepared.n_frames is not None:
        motions = [fit_to_scene_frames(m, prepared.n_frames, fps) for m in motions]

    ad = ob.animation_data
    action, slot = compat.current_action(ob)
    before = {
        "had_ad": ad is not None,
        "action": action,
        "slot": slot,
        "tracks": len(ad.nla_tracks) if ad is not None else 0,
        "fake": {a.name: a.use_fake_user for a in bpy.data.actions},
        "modes": {pb.name: pb.rotation_mode for pb in ob.pose.bones},
    }
    made, sources = [], []
    try:
        for motion, seed in zip(motions, prepared.seeds):
            name = take_action_name(prepared.audio_name, prepared.style_name, seed)
            if rigify is not None:
                made.append(rigify_rig.key_rigify(ob, motion, name, prepared.frame_start, scene, prepared.push_to_nla,
                                                  prepared.root_motion))  # fmt: skip
            elif bmap is None:
                made.append(key_motion(ob, motion, name, prepared.frame_start, scene, prepared.push_to_nla))
            else:
                made.append(retarget_rig.key_retargeted(ob, motion, name, prepared.frame_start, scene,
                                                        prepared.push_to_nla, bmap, prepared.root_motion))  # fmt: skip
            if rigify is not None or bmap is not None:  # kept so Regenerate Range can read the take back
                sources.append(take_source.store(made[-1].action, motion, prepared.frame_start, scene, bmap,
                                                 prepared.root_motion))  # fmt: skip
    except Exception:
        for a in sources:
            bpy.data.actions.remove(a)
        _roll_back(ob, before, made)
        raise
    return made


def _roll_back(ob, before: dict, made: list) -> None:
    from . import compat

    ad = ob.animation_data
    if ad is not None:
        while len(ad.nla_tracks) > before["tracks"]:
            ad.nla_tracks.remove(ad.nla_tracks[-1])
    for r in made:
        if r.action is not None and r.action.name in bpy.data.actions:
            bpy.data.actions.remove(r.action)
    if ad is not None:
        if before["had_ad"]:
            compat.assign_action(ob, before["action"], before["slot"] if before["action"] is not None else None)
        else:
            ob.animation_data_clear()
    for a in bpy.data.actions:
        if a.name in before["fake"]:
            a.use_fake_user = before["fake"][a.name]
    for pb in ob.pose.bones:
        pb.rotation_mode = before["modes"].get(pb.name, pb.rotation_mode)


# ----------------------------------------------------------------------------------- all three


def run_here(context, report, prepare, complete, **kw) -> set:
    """A worker operator's three steps in this thread (prepare, run, complete); problems go to report({'ERROR'},
    ...). For scripts, tests and headless runs, where there is no event loop."""
    from . import preferences

    try:
        prepared = prepare(context, **kw)
    except GestureError as e:
        report({"ERROR"}, _line(e))
        return {"CANCELLED"}
    try:
        runner = backend.Runner(prepared.job, preferences.backend_choice(context)).run_here()
    except GestureError as e:
        report({"ERROR"}, _line(e))
        return {"CANCELLED"}
    finally:
        prepared.job.cleanup()
    return complete(context, report, prepared, runner)


def generate(context, report, **kw) -> set:
    """Generate in this thread: prepare_job, run, finish (see run_here)."""
    return run_here(context, report, prepare_job, finish, **kw)


def finish(context, report, prepared: SceneJob, runner: backend.Runner) -> set:
    """Turn a finished runner into the scene edit (done) or a report (failed / cancelled)."""
    if runner.state == "cancelled":
        report({"WARNING"}, "Gesture generation cancelled; nothing was changed")
        return {"CANCELLED"}
    if runner.state != "done":
        report({"ERROR"}, runner.error or f"generation ended in state {runner.state!r}")
        return {"CANCELLED"}
    try:
        made = apply_result(context, prepared, runner.result)
    except GestureError as e:
        report({"ERROR"}, _line(e))
        return {"CANCELLED"}
    names = ", ".join(r.action.name for r in made)
    report({"INFO"}, f"Generated {len(made)} take(s) on {prepared.armature!r}: {names}")
    return {"FINISHED"}


def _line(e: BaseException) -> str:
    return " ".join(str(e).split())


# ------------------------------------------------------------------------------------ job state


class _Active:
    """The one generation in flight (module-level: the panel and the cancel button read it)."""

    runner: backend.Runner | None = None
    prepared: SceneJob | None = None


def active_runner() -> backend.Runner | None:
    return _Active.runner


def is_busy() -> bool:
    """True from invoke until modal() has handled the result (so a second job cannot start in between)."""
    return _Active.runner is not None


@bpy.app.handlers.persistent
def _drop_job_on_load(*_args):
    """A new file invalidates the job's target: stop it and forget it (the modal handler dies with the file)."""
    if _Active.runner is not None:
        _Active.runner.cancel()
        if _Active.prepared is not None:
            _Active.prepared.job.cleanup()
    _Active.runner = _Active.prepared = None


# ------------------------------------------------------------------------------------ operators


class WorkerOperator:
    """Base of the operators whose job runs on the worker: checked on the main thread (`prepare`), run off it with
    progress, Esc and Cancel between diffusion steps, applied in one main-thread step (`complete`, whose FINISHED is
    the one undo step); `run_now` does the three at once where there is no event loop (scripts, headless)."""

    bl_options = {"REGISTER", "UNDO"}
    _timer = None
    prepare = run_now = complete = None  # staticmethods: (context, **kw), (context, report, **kw), (context, report, p, runner)

    @classmethod
    def poll(cls, context):
        return not is_busy() and getattr(context.scene, "gesture_settings", None) is not None

    def _keywords(self, context) -> dict:
        from . import properties

        return properties.keywords(context.scene.gesture_settings)

    def execute(self, context):
        return self.run_now(context, self.report, **self._keywords(context))

    def invoke(self, context, event):
        from . import preferences

        if context.window is None:
            return self.execute(context)
        try:
            prepared = self.prepare(context, **self._keywords(context))
        except GestureError as e:
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        try:
            runner = backend.Runner(prepared.job, preferences.backend_choice(context)).start()
        except GestureError as e:
            prepared.job.cleanup()
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        _Active.runner, _Active.prepared = runner, prepared
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        runner, prepared = _Active.runner, _Active.prepared
        if runner is None:
            return self._end(context, {"CANCELLED"})
        if event.type == "ESC" and runner.busy:
            runner.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.window_manager.progress_update(int(100 * runner.fraction))
        _redraw_ui(context)
        if runner.busy:
            return {"PASS_THROUGH"}
        prepared.job.cleanup()
        return self._end(context, self.complete(context, self.report, prepared, runner))

    def _end(self, context, result):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        _Active.runner = _Active.prepared = None
        _redraw_ui(context)
        return result


class GESTURE_OT_generate(WorkerOperator, bpy.types.Operator):
    """Generate co-speech gestures for the ZeroEGGS armature from the speech and the style"""

    bl_idname = "gesture.generate"
    bl_label = "Generate Gestures"
    prepare, run_now, complete = staticmethod(prepare_job), staticmethod(generate), staticmethod(finish)


def _redraw_ui(context):
    for window in getattr(context.window_manager, "windows", []):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


class GESTURE_OT_cancel(bpy.types.Operator):
    """Stop the running gesture generation after the current diffusion step; the scene stays unchanged"""

    bl_idname = "gesture.cancel"
    bl_label = "Cancel Generation"

    @classmethod
    def poll(cls, context):
        r = _Active.runner
        return r is not None and r.busy

    def execute(self, context):
        _Active.runner.cancel()
        return {"FINISHED"}


class GESTURE_OT_add_armature(bpy.types.Operator):
    """Add the 75-bone ZeroEGGS armature (the skeleton the model animates)"""

    bl_idname = "gesture.add_zeggs_armature"
    bl_label = "ZeroEGGS Armature"
    bl_options = {"REGISTER", "UNDO"}

    select: BoolProperty(name="Make Active", default=True)

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"

    def execute(self, context):
        from .armature import create_zeggs_armature

        ob = create_zeggs_armature(context)
        if self.select:
            for o in context.view_layer.objects:
                o.select_set(False)
            ob.select_set(True)
            context.view_layer.objects.active = ob
        return {"FINISHED"}


def _menu_add(self, context):
    self.layout.operator(GESTURE_OT_add_armature.bl_idname, icon="ARMATURE_DATA")


def register_extra():
    bpy.types.VIEW3D_MT_armature_add.append(_menu_add)
    bpy.app.handlers.load_pre.append(_drop_job_on_load)


def unregister_extra():
    bpy.types.VIEW3D_MT_armature_add.remove(_menu_add)
    if _drop_job_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_drop_job_on_load)


classes = (GESTURE_OT_generate, GESTURE_OT_cancel, GESTURE_OT_add_armature)
