"""Batch --preview-video: an MP4 of the take with the speech in it, rendered with Workbench, the scene left as it was."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from .runner import run_blender, sound_strip_skip_reason
from .test_batch import _batch
from .test_ui_ops import assets  # noqa: F401  (fixture)

pytestmark = pytest.mark.blender


def _boxes(data: bytes, start: int = 0, end: int | None = None):
    """(type, payload start, payload end) of the MP4 boxes in data[start:end]."""
    end = len(data) if end is None else end
    while start + 8 <= end:
        size, kind = struct.unpack(">I4s", data[start : start + 8])
        head = 8
        if size == 1:
            size, head = struct.unpack(">Q", data[start + 8 : start + 16])[0], 16
        elif size == 0:
            size = end - start
        yield kind.decode("latin-1"), start + head, start + size
        start += size


def mp4_tracks(path) -> dict:
    """{handler ('vide' / 'soun'): {"seconds", "samples"}} read from the file's moov box."""
    data = Path(path).read_bytes()
    out = {}
    for kind, a, b in _boxes(data):
        if kind != "moov":
            continue
        for tkind, ta, tb in _boxes(data, a, b):
            if tkind != "trak":
                continue
            info = {}
            for mkind, ma, mb in _boxes(data, ta, tb):
                if mkind != "mdia":
                    continue
                for k, pa, pb in _boxes(data, ma, mb):
                    if k == "hdlr":
                        info["handler"] = data[pa + 8 : pa + 12].decode("latin-1")
                    elif k == "mdhd":
                        v = data[pa]
                        scale, dur = (struct.unpack(">IQ", data[pa + 20 : pa + 32]) if v == 1
                                      else struct.unpack(">II", data[pa + 12 : pa + 20]))
                        info["seconds"] = dur / scale
                    elif k == "minf":
                        for _, sa, sb in _boxes(data, pa, pb):
                            for s, xa, _ in _boxes(data, sa, sb):
                                if s == "stsz":
                                    info["samples"] = struct.unpack(">I", data[xa + 8 : xa + 12])[0]
            out[info.get("handler")] = info
    return out


def test_batch_writes_a_video_with_the_speech_in_it(assets, tmp_path):  # noqa: F811
    """Both tracks, as long as the take (2 s), 15 frames a second; the saved .blend carries nothing of the preview."""
    reason = sound_strip_skip_reason()
    if reason:
        pytest.skip(reason)
    video, out = tmp_path / "take.mp4", tmp_path / "out.blend"
    proc = _batch(["--audio", assets["wav"], "--style", assets["bvh"], "--checkpoint", assets["ckpt"],
                   "--out", str(out), "--preview-video", str(video)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    tracks = mp4_tracks(video)
    assert set(tracks) == {"vide", "soun"}, tracks
    assert tracks["vide"]["samples"] == 30
    assert abs(tracks["vide"]["seconds"] - 2.0) < 0.1 and abs(tracks["soun"]["seconds"] - 2.0) < 0.15, tracks
    said = [ln for ln in proc.stdout.splitlines() if "take.mp4" in ln]
    assert len(said) == 1 and "30 frames at 15 fps" in said[0] and "mannequin" in said[0], proc.stdout[-1500:]
    assert "Fra:" not in proc.stdout and "Saved:" not in proc.stdout, "the renderer's per-frame lines leaked"
    assert not list(tmp_path.glob(".take.tmp*")), "the temporary video was left behind"
    got = run_blender("""
bpy.ops.wm.open_mainfile(filepath=PARAMS["blend"])
emit({"objects": sorted(o.name for o in bpy.data.objects), "scenes": len(bpy.data.scenes),
      "camera": bpy.context.scene.camera is not None})
""", tmp_path, blend=str(out))
    assert got["scenes"] == 1 and not got["camera"]
    assert not [n for n in got["objects"] if n.startswith("speech_gestures_preview")], got["objects"]


FRAMES = """
from blender_addon import armature as arm, keying, preview_video as pv
from gesture_core.bvh import read_bvh
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = 60, 1.0
ob = arm.create_zeggs_armature(bpy.context)
res = keying.key_motion(ob, read_bvh(PARAMS["bvh"]), "take", 1, scene=scene)
r = scene.render
before = (sorted(o.name for o in bpy.data.objects), r.engine, r.resolution_x, r.filepath, scene.camera,
          scene.frame_current, len(bpy.data.meshes), len(bpy.data.scenes), scene.world)
info = pv.render_preview_video(scene, ob, PARAMS["mp4"], res.frame_start, res.frame_end, frames_dir=PARAMS["frames"])
after = (sorted(o.name for o in bpy.data.objects), r.engine, r.resolution_x, r.filepath, scene.camera,
         scene.frame_current, len(bpy.data.meshes), len(bpy.data.scenes), scene.world)
bad = None
try:
    pv.render_preview_video(scene, ob, PARAMS["mp4"][:-4] + ".avi", res.frame_start, res.frame_end)
except Exception as e:
    bad = str(e)
emit({"info": info, "same": before == after, "bad": bad, "range": [res.frame_start, res.frame_end],
      "frames": pv.preview_frames(1, 120, 60.0)})
"""


def test_preview_frames_show_the_moving_character_and_leave_the_scene_as_it_was(assets, tmp_path):  # noqa: F811
    """The stills show a figure in the middle of the frame, different frames show different poses, nothing the call
    added stays; a path that is not .mp4 is refused naming it."""
    from PIL import Image

    if sound_strip_skip_reason():
        pytest.skip(sound_strip_skip_reason())
    frames = tmp_path / "frames"
    got = run_blender(FRAMES, tmp_path, timeout=400, bvh=assets["bvh"], mp4=str(tmp_path / "p.mp4"),
                      frames=str(frames))
    assert got["same"], "the preview left something behind in the scene"
    assert got["bad"] and "p.avi" in got["bad"] and ".mp4" in got["bad"]
    assert got["frames"] == [1 + 4 * k for k in range(30)]
    stills = sorted(frames.glob("*.png"))
    assert len(stills) == got["info"]["frames"] == 37  # 150 frames at 60 fps: 37.5 frames at 15 fps
    imgs = [np.asarray(Image.open(p).convert("L"), np.float64) for p in (stills[0], stills[len(stills) // 2], stills[-1])]
    h, w = imgs[0].shape
    for im in imgs:
        figure = np.abs(im - np.median(im)) > 8  # pixels that are not background
        ys, xs = np.nonzero(figure)
        assert figure.mean() > 0.01, "the character is not in the frame"
        assert ys.min() > 0 and ys.max() < h - 1, "the framing cut the character off"
        assert abs(xs.mean() - w / 2) < 0.2 * w
    assert max(np.abs(imgs[0] - imgs[k]).mean() for k in (1, 2)) > 0.5, "the character did not move"
