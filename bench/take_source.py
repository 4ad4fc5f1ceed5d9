"""Bench: what keeping a retargeted take's source motion adds to Generate, on a 60 s take (Mixamo-named rig).

Run: .venv/bin/python bench/take_source.py. Times retarget_rig.key_retargeted (the take itself) and
take_source.store (its ZeroEGGS-named companion action) at 30 and 60 fps, then reading the source back
(take_source.read, what Regenerate Range does before its job) and the range edit of 2 s on both actions.
CPU time is printed beside wall time (on a shared machine wall time mostly measures waiting for a core).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "blender"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import retarget_rigs  # noqa: E402
from keying import motion  # noqa: E402  (bench/keying.py: 75 joints of smooth motion)

from blender_addon import compat, regenerate, retarget_rig, take_source  # noqa: E402

SECONDS = 60


def mixamo():
    data = bpy.data.armatures.new("Mixamo")
    ob = bpy.data.objects.new("Mixamo", data)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = {}
    for n, parent, head, tail, roll in retarget_rigs.mixamo_layout():
        eb = ebs[n] = data.edit_bones.new(n)
        eb.head, eb.tail, eb.roll = head.tolist(), tail.tolist(), roll
        eb.parent = ebs[parent] if parent else None
    bpy.ops.object.mode_set(mode="OBJECT")
    return ob


def timed(fn, *args):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - t0, time.process_time() - c0


def bench(ob, bmap, m, fps: int) -> None:
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, 1.0
    res, w_take, c_take = timed(retarget_rig.key_retargeted, ob, m, f"take_{fps}", 1, scene, False, bmap)
    src, w_src, c_src = timed(take_source.store, res.action, m, 1, scene, bmap)
    n_keys = sum(len(fc.keyframe_points) for fc in compat.action_fcurves(src))
    print(f"{fps} fps: take {w_take:.2f} s wall / {c_take:.2f} s CPU; source {w_src:.2f} s wall / {c_src:.2f} s "
          f"CPU ({n_keys} keys, {len(compat.action_fcurves(src))} F-curves)")  # fmt: skip
    back, w_read, c_read = timed(take_source.read, src, res.frame_start, res.frame_end, scene)
    err = float(np.abs(back.rotations - m.rotations[: back.n_frames]).max()) if fps == 60 else float("nan")
    print(f"  read back: {w_read:.2f} s wall / {c_read:.2f} s CPU ({back.n_frames} frames, max error {err:.1e})")
    a, b = 100, 100 + 2 * fps - 1
    rp = regenerate.RegenPrepared(None, res.action.name, 1, res.frame_end, a, b, "bench", src.name,
                                  {"bone_map": dict(bmap.bones), "root_motion": True})  # fmt: skip
    rp.prepared = type("P", (), {"armature": ob.name, "scene": scene.name})()
    n, w_edit, c_edit = timed(regenerate.apply_regenerated, bpy.context, rp, back)
    print(f"  2 s range re-keyed on both actions: {w_edit:.2f} s wall / {c_edit:.2f} s CPU ({n} keys)")


def main() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ob = mixamo()
    bmap = retarget_rig.bone_map_for(ob)
    m = motion(SECONDS * 60)
    for fps in (30, 60):
        bench(ob, bmap, m, fps)


if __name__ == "__main__":
    main()
