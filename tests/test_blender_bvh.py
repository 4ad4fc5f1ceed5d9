"""Proof that our BVH conventions are Blender's: Blender's own importer must put every joint where our FK does.

Blender runs in a subprocess (this interpreter's bpy, 4.5 or 5.0) so the pytest process never imports bpy.
The importer's default axis conversion (axis_forward='-Z', axis_up='Y', scale 1) maps a Y-up file point
(x, y, z) to Blender (x, -z, y), i.e. a +90 degree rotation about X: BLENDER_FROM_FILE below.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from gesture_core import rotations as R
from gesture_core.bvh import read_bvh, write_bvh
from gesture_core.motion import Motion
from gesture_core.skeleton import zeggs, zeggs_mean_pose

pytestmark = pytest.mark.blender

BLENDER_FROM_FILE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Rx(+90 degrees)

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import bpy

    bvh_path, frames, out_path = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=bvh_path, update_scene_fps=True)
    ob = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    scene = bpy.context.scene
    out = {"fps": scene.render.fps / scene.render.fps_base, "frame_start": scene.frame_start, "heads": {}}
    for f in frames:
        scene.frame_set(scene.frame_start + f)
        mw = ob.matrix_world
        out["heads"][str(f)] = {pb.name: list(mw @ pb.head) for pb in ob.pose.bones}
    with open(out_path, "w") as fh:
        json.dump(out, fh)
    """
)


def _blender_heads(bvh_path, frames, tmp_path):
    if importlib.util.find_spec("bpy") is None:
        pytest.skip(
            f"bpy is not importable in {sys.executable}; install bpy (pip install bpy==4.5.15) to run Blender checks"
        )
    script = tmp_path / "blender_import.py"
    script.write_text(SCRIPT)
    out = tmp_path / "heads.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"))
    proc = subprocess.run(
        [sys.executable, str(script), str(bvh_path), json.dumps(frames), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0 and out.exists(), (
        f"Blender import failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    )
    return json.loads(out.read_text())


def test_blender_import_matches_our_forward_kinematics(tmp_path):
    rng = np.random.default_rng(7)
    skel = zeggs()
    n = 40
    # a natural stance plus random smooth wobbles up to ~35 degrees per joint, and a moving, turning root
    t = np.linspace(0, 1, n)[:, None, None]
    wobble = np.sin(
        2 * np.pi * (t * rng.uniform(0.5, 2, (1, skel.n_joints, 3)) + rng.uniform(0, 1, (1, skel.n_joints, 3)))
    )
    euler = 35.0 * wobble
    euler[:, 0, 1] += np.linspace(0, 120, n)  # root turns about the vertical (Y) as it walks
    rot = R.quat_mul(zeggs_mean_pose()[None], R.euler_to_quat(euler, "ZYX", degrees=True))
    root = np.stack([np.linspace(-30, 40, n), 95 + 5 * np.sin(np.linspace(0, 6, n)), np.linspace(10, -25, n)], -1)
    motion = Motion.from_root(skel, 60.0, root, rot)
    path = tmp_path / "take.bvh"
    write_bvh(motion, path)

    frames = [0, 7, 19, 33, n - 1]
    got = _blender_heads(path, frames, tmp_path)
    assert got["fps"] == pytest.approx(60.0)

    back = read_bvh(path)
    ours = back.world()[1]  # what we wrote, as read back (the 1e-6 rounding of the file)
    # control: the opposite (extrinsic) composition of the same angles must be visibly wrong in Blender's eyes
    wrong = R.forward_kinematics(R.quat_conj(back.rotations), back.positions, skel.parents)[1]
    worst = 0.0
    for f in frames:
        heads = got["heads"][str(f)]
        assert set(heads) == set(skel.names)
        theirs = np.array([heads[name] for name in skel.names])
        want = ours[f] @ BLENDER_FROM_FILE.T
        err = np.abs(theirs - want).max()
        worst = max(worst, err)
        assert err < 1e-3, f"frame {f}: max joint position error {err:.2e} cm"
        assert np.abs(theirs - wrong[f] @ BLENDER_FROM_FILE.T).max() > 1.0
    print(f"max |Blender head - gesture_core FK| over {len(frames)} frames x {skel.n_joints} joints: {worst:.2e} cm")
