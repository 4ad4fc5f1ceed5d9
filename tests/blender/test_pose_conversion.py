"""Keyed poses on the LaForge FBX rig and on our own rig equal gesture_core FK, and read back exactly."""

from __future__ import annotations

import pytest

from .runner import run_blender

pytestmark = pytest.mark.blender

BODY = """
import bside
from gesture_core import rotations as rot
from blender_addon import armature, keying, reading

scene = bpy.context.scene
if PARAMS["rig"] == "fbx":
    ob = bside.import_laforge(PARAMS["fbx"])
else:
    ob = armature.create_zeggs_armature(bpy.context)
scene.render.fps, scene.render.fps_base = 60, 1.0  # after the import, which sets the file's rate
conv = armature.rig_conversion(ob)
sk = conv.skeleton()
motion = bside.wave_motion(sk, n_frames=120)
res = keying.key_motion(ob, motion, "take_test", start_frame=11, scene=scene)
out = {"model": conv.model, "scale": conv.space_scale, "G": rot.quat_to_matrix(conv.space_rot).round(6).tolist(),
       "n_fcurves": len(list(__import__("blender_addon.compat", fromlist=["x"]).action_fcurves(res.action, res.slot))),
       "frames": [res.frame_start, res.frame_end]}
out.update(bside.check_against_fk(ob, conv, motion, 11, [0, 17, 45, 80, 119]))
back = reading.action_to_motion(ob, res.action, scene=scene)
dots = np.abs(np.sum(rot.quat_normalize(back.rotations) * motion.rotations, axis=-1))
out["back_frames"] = back.n_frames
out["back_rot_deg"] = float(np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max())
out["back_root_mm"] = float(np.abs(back.root_positions - motion.root_positions).max() * 10)
out["back_offsets_cm"] = float(np.abs(back.skeleton.offsets[1:] - sk.offsets[1:]).max())
emit(out)
"""


@pytest.mark.parametrize("rig", ["fbx", "own"])
def test_keyed_pose_matches_fk(rig, tmp_path, zeggs_dir):
    r = run_blender(BODY, tmp_path, rig=rig, fbx=str(zeggs_dir / "LaForgeFemale.fbx"))
    print(r)
    assert r["model"] == ("joint_frames" if rig == "fbx" else "zero_pose")
    assert r["scale"] == 1.0 and r["G"] == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]  # -0.0 == 0
    assert r["n_fcurves"] == 75 * 4 + 3
    assert r["frames"] == [11, 130]
    assert r["pos_mm"] < 0.5
    assert r["rot_deg"] < 0.5
    assert r["back_frames"] == 120
    assert r["back_rot_deg"] < 0.05
    assert r["back_root_mm"] < 0.01
    assert r["back_offsets_cm"] < 1e-4
