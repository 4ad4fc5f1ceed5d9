"""A preview video of a take: the scene's character rendered with Workbench, the speech muxed in, as an MP4.

UI-free (batch and tests call it). The stills are rendered at a low frame rate from Blender's front view (characters
face -Y) with an orthographic camera framing the whole take; a temporary scene's sequencer then muxes them with the
scene's sound strips (H.264 + AAC). A rig with no mesh is drawn as a mannequin of boxes, one per bone segment.
Everything added is removed again and the scene's render settings are restored.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

from gesture_core.errors import ConfigError

from . import compat

PREVIEW_FPS = 15
PREVIEW_SIZE = (320, 400)
_TAG = "speech_gestures_preview"  # prefix of everything this module adds to the file


def check_video_path(path, inputs=()) -> Path:
    """The output path resolved, or ConfigError before any work: not .mp4, no such folder, one of the inputs, or a
    Blender that cannot mux sound (no Audaspace, as the PyPI bpy 4.2 module)."""
    out = Path(path).resolve()
    if out.suffix.lower() != ".mp4":
        raise ConfigError(f"{path}: the preview video must end in .mp4")
    if not out.parent.is_dir():
        raise ConfigError(f"{path}: output directory {str(out.parent)!r} does not exist")
    if out.is_dir():
        raise ConfigError(f"{path}: is a directory")
    for p in inputs:
        if p and Path(p).resolve() == out:
            raise ConfigError(f"{path}: the preview video would replace an input of the job")
    if not compat.sound_strips_supported():
        raise ConfigError(f"{path}: this Blender build has no Audaspace, so it cannot mux the speech into a video "
                          "(Blender itself has it; the PyPI bpy 4.2 module does not)")
    return out


@contextlib.contextmanager
def _quiet_stdout():
    """Blender's renderer prints a few lines per frame from C: send file descriptor 1 to a temporary file while it
    runs, and pass what it said on to stderr if the render fails."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 1)
        try:
            yield
        except BaseException:
            os.dup2(saved, 1)
            sink.seek(0)
            sys.stderr.write(sink.read().decode(errors="replace")[-4000:])
            raise
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def preview_frames(frame_start: int, frame_end: int, scene_fps: float, fps: float = PREVIEW_FPS) -> list[float]:
    """Scene frames (fractional) shown at each preview frame: the take's inclusive range at `fps` frames per second."""
    n = max(1, int(math.floor((frame_end - frame_start + 1) / scene_fps * fps + 1e-6)))
    return [frame_start + k * scene_fps / fps for k in range(n)]


def _has_mesh(ob, scene) -> bool:
    """Whether a mesh in the scene is parented to the armature or deformed by it."""
    for o in scene.objects:
        if o.type != "MESH":
            continue
        if o.parent == ob or any(m.type == "ARMATURE" and m.object == ob for m in o.modifiers):
            return True
    return False


def _mannequin(ob, scene) -> list:
    """Boxes from each bone's head to each child's head, parented to the bone: a body for rigs without a mesh."""
    import bmesh
    import bpy
    from mathutils import Matrix, Vector

    mesh = bpy.data.meshes.new(_TAG + "_box")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(mesh)
    bm.free()
    scale = max((b.length for b in ob.data.bones), default=1.0)
    made = []
    for parent in ob.data.bones:
        for child in parent.children:
            seg = parent.matrix_local.inverted() @ child.head_local  # the child's head in the parent bone's frame
            length = seg.length
            if length < 1e-3 * scale:
                continue
            width = min(0.3 * length, 0.1 * scale) if child.children else 0.2 * length
            rot = Vector(seg).to_track_quat("Y", "Z").to_matrix().to_4x4()
            o = bpy.data.objects.new(f"{_TAG}_{child.name}", mesh)
            scene.collection.objects.link(o)
            o.parent, o.parent_type, o.parent_bone = ob, "BONE", parent.name
            # a bone parent's space starts at the bone's tail: step back to its head, then along the segment
            o.matrix_basis = (Matrix.Translation((0.0, -parent.length, 0.0)) @ Matrix.Translation(seg / 2) @ rot
                              @ Matrix.Diagonal((width, length, width, 1.0)))
            made.append(o)
    return made


def _frame_camera(ob, scene, frames: list[float], size):
    """An orthographic camera in front of the character (-Y, looking along +Y) that frames every sampled pose."""
    import bpy
    from mathutils import Vector

    pts = []
    for f in frames[:: max(1, len(frames) // 12)] + [frames[-1]]:
        scene.frame_set(int(f), subframe=f - int(f))
        pts += [ob.matrix_world @ pb.head for pb in ob.pose.bones] + [ob.matrix_world @ pb.tail for pb in ob.pose.bones]
    lo = Vector(tuple(min(p[i] for p in pts) for i in range(3)))
    hi = Vector(tuple(max(p[i] for p in pts) for i in range(3)))
    height, width, depth = hi.z - lo.z, hi.x - lo.x, hi.y - lo.y
    data = bpy.data.cameras.new(_TAG + "_camera")
    data.type = "ORTHO"
    data.ortho_scale = 1.2 * max(height, width * size[1] / size[0], 1e-3)  # spans the longer (vertical) side
    cam = bpy.data.objects.new(_TAG + "_camera", data)
    scene.collection.objects.link(cam)
    centre = (lo + hi) / 2
    cam.location = (centre.x, lo.y - 2.0 * max(height, depth), centre.z)
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
    data.clip_start, data.clip_end = 1e-3 * height, 4.0 * max(height, depth) + 2.0 * depth
    return cam


def _sound_strips(scene) -> list[tuple[str, float, float]]:
    """(file, scene frame the sound starts, seconds trimmed off its start) of each unmuted sound strip."""
    import bpy

    out = []
    for s in compat.sequencer_strips(scene):
        if s.type == "SOUND" and s.sound is not None and not s.mute:
            out.append((bpy.path.abspath(s.sound.filepath), float(s.frame_start), float(s.frame_offset_start)))
    return out


def _mux(stills: list[str], sounds, take_start: float, scene_fps: float, fps: float, size, out: Path) -> None:
    """Write stills + sounds to `out` (H.264 + AAC MP4) through a temporary scene's sequencer, then drop it."""
    import bpy

    mux = bpy.data.scenes.new(_TAG + "_mux")
    try:
        r = mux.render
        r.fps, r.fps_base = int(fps), 1.0
        r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
        se = mux.sequence_editor_create()
        coll = se.strips if hasattr(se, "strips") else se.sequences
        first = coll.new_image("frames", stills[0], 1, 1)
        for p in stills[1:]:
            first.elements.append(os.path.basename(p))
        for k, (path, start, trim) in enumerate(sounds):
            # the sound keeps its real-time position relative to the take's first frame
            at = (start - take_start) * fps / scene_fps
            s = coll.new_sound(f"speech{k}", path, 2 + k, 1 + int(math.floor(at)))
            s.frame_offset_start = trim * fps / scene_fps
        mux.frame_start, mux.frame_end = 1, len(stills)
        compat.set_output_format(r.image_settings, "VIDEO", "FFMPEG")
        r.ffmpeg.format, r.ffmpeg.codec, r.ffmpeg.audio_codec = "MPEG4", "H264", "AAC"
        r.ffmpeg.audio_mixrate = 48000
        r.use_sequencer = True
        tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.mp4")
        r.filepath = str(tmp)
        try:
            bpy.ops.render.render(animation=True, scene=mux.name)
            os.replace(tmp, out)
        finally:
            if tmp.exists():
                tmp.unlink()
    finally:
        bpy.data.scenes.remove(mux)


def _render(scene, ob, frames, size, stills_dir: Path, added: list) -> tuple[list[str], float]:
    """Render each preview frame to stills_dir through a framing camera (appended to `added`); (paths, s a frame)."""
    import time

    import bpy

    cam = _frame_camera(ob, scene, frames, size)
    added.append(cam)
    scene.camera = cam
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
    compat.set_output_format(r.image_settings, "IMAGE", "PNG")
    stills, t0 = [], time.perf_counter()
    for k, f in enumerate(frames):
        scene.frame_set(int(f), subframe=f - int(f))
        r.filepath = str(stills_dir / f"{k:05d}.png")
        bpy.ops.render.render(write_still=True, scene=scene.name)
        stills.append(r.filepath)
    return stills, (time.perf_counter() - t0) / len(frames)


def render_preview_video(scene, ob, path, frame_start: int, frame_end: int, fps: float = PREVIEW_FPS,
                         size=PREVIEW_SIZE, frames_dir=None) -> dict:
    """Render the take (scene frames frame_start..frame_end, inclusive) of armature `ob` to the MP4 `path`, with
    the scene's sound strips muxed in. frames_dir: keep the stills there (tests look at them).
    Returns {"frames", "seconds_per_frame", "mannequin"}; the scene is left as it was."""
    import bpy

    out = check_video_path(path)
    scene_fps = compat.scene_fps(scene)
    frames = preview_frames(frame_start, frame_end, scene_fps, fps)
    r = scene.render
    saved = dict(engine=r.engine, x=r.resolution_x, y=r.resolution_y, pct=r.resolution_percentage,
                 filepath=r.filepath, fmt=compat.output_format(r.image_settings), camera=scene.camera,
                 frame=scene.frame_current)
    added = [] if _has_mesh(ob, scene) else _mannequin(ob, scene)
    mannequin = bool(added)
    world = None
    if scene.world is None:  # Workbench shows the world's colour behind the character: black without one
        world = scene.world = bpy.data.worlds.new(_TAG + "_world")
        world.color = (0.55, 0.58, 0.62)
    stills_dir = Path(frames_dir) if frames_dir else Path(tempfile.mkdtemp(prefix=_TAG))
    stills_dir.mkdir(parents=True, exist_ok=True)
    try:
        with _quiet_stdout():
            stills, per_frame = _render(scene, ob, frames, size, stills_dir, added)
            _mux(stills, _sound_strips(scene), frame_start, scene_fps, fps, size, out)
    finally:
        meshes = {o.data for o in added if o.type == "MESH"}
        cams = {o.data for o in added if o.type == "CAMERA"}
        for o in added:
            bpy.data.objects.remove(o)
        for d in meshes:
            bpy.data.meshes.remove(d)
        for d in cams:
            bpy.data.cameras.remove(d)
        r.engine, r.resolution_x, r.resolution_y = saved["engine"], saved["x"], saved["y"]
        r.resolution_percentage, r.filepath = saved["pct"], saved["filepath"]
        compat.set_output_format(r.image_settings, *saved["fmt"])
        scene.camera = saved["camera"]
        if world is not None:
            scene.world = None
            bpy.data.worlds.remove(world)
        scene.frame_set(saved["frame"])
        if not frames_dir:
            shutil.rmtree(stills_dir, ignore_errors=True)
    return {"frames": len(frames), "seconds_per_frame": per_frame, "mannequin": mannequin}
