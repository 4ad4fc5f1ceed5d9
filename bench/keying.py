"""Bench: keying 60 s of 60 fps motion on the 75-bone rig (rotations + root) headless, vs keyframe_insert.

Run: .venv/bin/python bench/keying.py  (or .venv-blender5/bin/python). Target: bulk keying <= 0.5 s of CPU time (wall
is printed too; on a loaded shared machine it mostly measures waiting for a core).
keyframe_insert is timed on a subset (5 bones x 200 frames) and scaled per key; it grows faster
than linearly with the key count, so the scaled figure underestimates its real cost.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from blender_addon import armature, keying  # noqa: E402
from gesture_core import rotations as rot  # noqa: E402
from gesture_core.motion import Motion  # noqa: E402
from gesture_core.skeleton import zeggs, zeggs_mean_pose  # noqa: E402

SECONDS = 60
TARGET_S = 0.5


def motion(n: int) -> Motion:
    sk = zeggs()
    rng = np.random.default_rng(0)
    t = np.arange(n) / 60.0
    axes = rng.normal(size=(sk.n_joints, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang = np.radians(20) * np.sin(2 * np.pi * rng.uniform(0.3, 2, sk.n_joints) * t[:, None])
    rots = rot.quat_mul(zeggs_mean_pose()[None], rot.axis_angle_to_quat(axes[None] * ang[..., None]))
    root = sk.offsets[0] + np.stack([10 * np.sin(t), 0 * t, 5 * t], axis=1)
    return Motion.from_root(sk, 60.0, root, rots)


def bench_bulk(ob, m: Motion, fps: float) -> tuple[float, float, int]:
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = (30000, 1001.0) if abs(fps - 29.97) < 0.01 else (int(fps), 1.0)
    conv = armature.rig_conversion(ob)
    t0 = time.perf_counter()
    r, p = keying.resample(m.rotations, m.root_positions, m.fps, fps)
    conv.to_pose(r, p)
    t_conv = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    res = keying.key_motion(ob, m, f"bench_{fps:g}", 1, scene=scene)
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    return total, cpu, t_conv, (res.frame_end - res.frame_start + 1) * (75 * 4 + 3)


def bench_insert(ob, bones: int = 5, frames: int = 200) -> tuple[float, int]:
    ob.animation_data_clear()
    names = armature.zeggs().names[1 : 1 + bones]
    t0 = time.perf_counter()
    for f in range(frames):
        for n in names:
            pb = ob.pose.bones[n]
            pb.rotation_quaternion = (1.0, 0.01 * f, 0.0, 0.0)
            pb.keyframe_insert("rotation_quaternion", frame=f + 1)
    return time.perf_counter() - t0, bones * frames * 4


def main():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ob = armature.create_zeggs_armature(bpy.context)
    m = motion(SECONDS * 60)
    rows = []
    for fps in (60.0, 24.0, 29.97):
        total, cpu, t_conv, keys = bench_bulk(ob, m, fps)
        rows.append((f"bulk, scene {fps:g} fps", total, cpu, t_conv, keys))
    t_ins, k_ins = bench_insert(ob)
    per_bulk = rows[0][1] / rows[0][4]
    per_ins = t_ins / k_ins
    print(
        f"Blender {bpy.app.version_string}, {SECONDS} s of 60 fps motion, 75 bones (rotation_quaternion) + Hips location"
    )
    print(f"{'case':<34}{'wall s':>8}{'cpu s':>8}{'convert s':>11}{'keys':>10}{'us/key':>8}")
    for name, total, cpu, t_conv, keys in rows:
        print(f"{name:<34}{total:>8.3f}{cpu:>8.3f}{t_conv:>11.3f}{keys:>10d}{1e6 * total / keys:>8.3f}")
    print(f"{'keyframe_insert, 5 bones x 200 fr':<34}{t_ins:>8.3f}{'':>8}{'':>11}{k_ins:>10d}{1e6 * per_ins:>8.3f}")
    print(
        f"keyframe_insert scaled to {rows[0][4]} keys: >= {per_ins * rows[0][4]:.1f} s; ratio per key {per_ins / per_bulk:.0f}x"
    )
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall times inflate under load)")
    ok = rows[0][2] <= TARGET_S  # CPU time: on a shared machine wall time mostly measures the queue
    print(f"target <= {TARGET_S} s (CPU) at 60 fps: {'met' if ok else 'MISSED'} (wall {rows[0][1]:.3f} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
