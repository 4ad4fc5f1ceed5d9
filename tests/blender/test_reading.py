"""Reading back: a gesture_core BVH imported by Blender's BVH importer reads back as gesture_core reads the file."""

from __future__ import annotations

import pytest

from .runner import run_blender

pytestmark = pytest.mark.blender

BODY = """
import bside
from gesture_core import rotations as rot
from gesture_core.bvh import read_bvh, write_bvh
from gesture_core.features import motion_to_features
from gesture_core.skeleton import zeggs
from blender_addon import armature, reading

path = "take.bvh"
write_bvh(bside.wave_motion(zeggs(), n_frames=90, seed=3), path)
ref = read_bvh(path)
bpy.ops.import_anim.bvh(filepath=path, rotate_mode=PARAMS["mode"], update_scene_fps=True)
ob = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"][0]
conv = armature.rig_conversion(ob)
got = reading.action_to_motion(ob, ob.animation_data.action)
sub = reading.action_to_motion(ob, ob.animation_data.action, frame_start=21, frame_end=50)
dots = np.abs(np.sum(got.rotations * ref.rotations, axis=-1))
fa, fb = motion_to_features(ref), motion_to_features(got)
emit({
    "model": conv.model, "scale": conv.space_scale, "G": rot.quat_to_matrix(conv.space_rot).round(6).tolist(),
    "fps": got.fps, "frames": [got.n_frames, ref.n_frames], "sub_frames": sub.n_frames,
    "sub_rot_deg": float(np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(sub.rotations * ref.rotations[20:50], -1)), 0, 1))).max()),
    "rot_deg": float(np.degrees(2 * np.arccos(np.clip(dots, 0, 1))).max()),
    "pos_cm": float(np.abs(got.positions - ref.positions).max()),
    "feat": float(np.abs(fa - fb).max()), "feat_scale": float(np.abs(fa).max()),
})
"""


@pytest.mark.parametrize("mode", ["NATIVE", "QUATERNION"])
def test_bvh_import_reads_back(mode, tmp_path):
    r = run_blender(BODY, tmp_path, mode=mode)
    print(r)
    assert r["model"] == "zero_pose" and r["scale"] == 1.0
    assert r["G"] == [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # Blender's BVH import: Y up -> Z up
    assert r["fps"] == 60.0 and r["frames"] == [90, 90] and r["sub_frames"] == 30
    assert r["rot_deg"] < 0.01 and r["sub_rot_deg"] < 0.01
    assert r["pos_cm"] < 1e-3
    assert r["feat"] < 1e-2  # same style features (velocities amplify float32 noise; values reach ~100)
