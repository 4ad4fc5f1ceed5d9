"""Keys: one F-curve per channel, a key on every scene frame, values = the motion resampled to the scene rate."""

from __future__ import annotations

import pytest

from .runner import run_blender

pytestmark = pytest.mark.blender

BODY = """
import bside
from gesture_core import rotations as rot
from gesture_core.skeleton import zeggs
from blender_addon import armature, compat, keying

scene = bpy.context.scene
ob = armature.create_zeggs_armature(bpy.context)
conv = armature.rig_conversion(ob)
old, old_slot = compat.new_action("user_action", slot_name=ob.name)
compat.assign_action(ob, old, old_slot)
motion = bside.wave_motion(zeggs(), n_frames=150, seed=1)  # 2.5 s
basis60, loc60 = conv.to_pose(motion.rotations, motion.root_positions)
out = []
for fps, base in PARAMS["rates"]:
    scene.render.fps, scene.render.fps_base = fps, base
    rate = fps / base
    start = 7
    res = keying.key_motion(ob, motion, keying.take_action_name("/x/speech one.wav", "Happy", 3), start, scene=scene)
    fcs = compat.action_fcurves(res.action, res.slot)
    K = int(round(150 / 60 * rate))
    # expected values: independent per-key slerp of the 60 fps pose channels
    u = np.minimum(np.arange(K) * 60.0 / rate, 149)
    i0 = np.floor(u).astype(int); i1 = np.minimum(i0 + 1, 149); t = u - i0
    q0, q1 = basis60[i0], basis60[i1]
    q1 = np.where(np.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)
    th = np.arccos(np.clip(np.sum(q0 * q1, -1), -1, 1))[..., None]
    s = np.where(th > 1e-6, np.sin(th), 1.0)
    w0 = np.where(th > 1e-6, np.sin((1 - t[:, None, None]) * th) / s, 1 - t[:, None, None])
    w1 = np.where(th > 1e-6, np.sin(t[:, None, None] * th) / s, t[:, None, None])
    want_q = w0 * q0 + w1 * q1
    want_q /= np.linalg.norm(want_q, axis=-1, keepdims=True)
    want_loc = loc60[i0] * (1 - t[:, None]) + loc60[i1] * t[:, None]
    got_q = np.zeros((K, 75, 4)); got_loc = np.zeros((K, 3)); paths = set(); frames_ok = True; groups_ok = True
    for fc in fcs:
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, dtype=np.float32); fc.keyframe_points.foreach_get("co", co); co = co.reshape(-1, 2)
        frames_ok &= n == K and bool(np.array_equal(co[:, 0], start + np.arange(K)))
        bone = fc.data_path.split('"')[1]
        groups_ok &= fc.group is not None and fc.group.name == bone
        paths.add((fc.data_path, fc.array_index))
        if fc.data_path.endswith("rotation_quaternion"):
            got_q[:, conv.names.index(bone), fc.array_index] = co[:, 1]
        else:
            got_loc[:, fc.array_index] = co[:, 1]
    cont = float(np.sum(got_q[1:] * got_q[:-1], -1).min())
    qerr = float(np.abs(np.abs(np.sum(got_q * want_q, -1)) - 1).max())
    interp = {kp.interpolation for fc in fcs[:5] for kp in fc.keyframe_points}
    scene.frame_set(start + K // 2)
    pb = ob.pose.bones["RightForeArm"]
    live = float(abs(abs(np.dot(np.array(pb.rotation_quaternion), got_q[K // 2, conv.names.index("RightForeArm")])) - 1))
    out.append({
        "rate": rate, "K": K, "n_fcurves": len(fcs), "n_paths": len(paths), "frames_ok": bool(frames_ok),
        "groups_ok": bool(groups_ok), "end": res.frame_end, "qerr": qerr, "locerr": float(np.abs(got_loc - want_loc).max()),
        "continuity": cont, "interp": sorted(interp), "live": live, "name": res.action.name,
        "active": ob.animation_data.action.name, "slot_ok": compat.current_action(ob) == (res.action, res.slot)
        and (res.slot is not None) == compat.has_layered_actions(),  # no slots before 4.4
        "modes": sorted({p.rotation_mode for p in ob.pose.bones}),
    })
nla = keying.key_motion(ob, motion, "nla_take", 100, scene=scene, push_to_nla=True)
emit({"runs": out, "old_kept": "user_action" in bpy.data.actions and bpy.data.actions["user_action"].use_fake_user,
      "nla_strip": [nla.nla_strip.frame_start, nla.nla_strip.action.name], "active_after_nla": ob.animation_data.action is None,
      "n_actions": len(bpy.data.actions)})
"""

RATES = [(24, 1.0), (25, 1.0), (30000, 1001.0), (50, 1.0), (60, 1.0)]


def test_keys_on_every_scene_frame(tmp_path):
    r = run_blender(BODY, tmp_path, rates=RATES)
    for run in r["runs"]:
        print(run)
        assert run["n_fcurves"] == 303 and run["n_paths"] == 303
        assert run["K"] == round(2.5 * run["rate"]) and run["end"] == 7 + run["K"] - 1
        assert run["frames_ok"] and run["groups_ok"]
        assert run["qerr"] < 1e-6 and run["locerr"] < 1e-4
        assert run["continuity"] > 0  # no sign flips between consecutive keys
        assert run["interp"] == ["LINEAR"]
        assert run["live"] < 1e-6
        assert run["name"].startswith("speech_one_Happy_s3") and run["active"] == run["name"] and run["slot_ok"]
        assert run["modes"] == ["QUATERNION"]
    assert r["old_kept"]
    assert r["nla_strip"][0] == 100 and r["nla_strip"][1] == "nla_take" and r["active_after_nla"]
    assert r["n_actions"] == 1 + len(RATES) + 1
