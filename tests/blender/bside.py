"""Helpers imported by the Blender-side test scripts (run inside bpy, never by pytest itself)."""

from __future__ import annotations

import numpy as np

from gesture_core import rotations as rot
from gesture_core.motion import Motion
from gesture_core.skeleton import zeggs_mean_pose


def import_laforge(fbx_path: str):
    """Import the LaForge FBX and return its armature object."""
    import bpy

    bpy.ops.import_scene.fbx(filepath=fbx_path)
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    assert len(arms) == 1, [o.name for o in arms]
    return arms[0]


def wave_motion(skeleton, n_frames: int = 120, fps: float = 60.0, seed: int = 0) -> Motion:
    """Mean pose + sinusoidal rotations (random axes, 5-40 deg, 0.3-2 Hz) on most joints + a moving root."""
    rng = np.random.default_rng(seed)
    J = skeleton.n_joints
    t = np.arange(n_frames) / fps
    axes = rng.normal(size=(J, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    amp = np.radians(rng.uniform(5, 40, size=J)) * (rng.uniform(size=J) < 0.85)
    freq = rng.uniform(0.3, 2.0, size=J)
    phase = rng.uniform(0, 2 * np.pi, size=J)
    ang = amp * np.sin(2 * np.pi * freq * t[:, None] + phase)  # (F, J)
    wiggle = rot.axis_angle_to_quat(axes[None] * ang[..., None])
    rots = rot.quat_mul(zeggs_mean_pose()[None], wiggle)
    root = skeleton.offsets[0] + np.stack([20 * np.sin(1.3 * t), 3 * np.sin(2.1 * t), 15 * t], axis=1)
    return Motion.from_root(skeleton, fps, root, rots)


def pose_heads_world(ob) -> np.ndarray:
    return np.array([ob.matrix_world @ pb.head for pb in _ordered(ob)])


def pose_rots_world(ob) -> np.ndarray:
    """World rotation matrices of the pose bones (object scale removed)."""
    M = np.array(ob.matrix_world)[:3, :3]
    M = M / np.linalg.norm(M, axis=0, keepdims=True)
    return np.array([M @ np.array(pb.matrix)[:3, :3] for pb in _ordered(ob)])


def _ordered(ob):
    from gesture_core.skeleton import ZEGGS_JOINTS

    return [ob.pose.bones[n] for n in ZEGGS_JOINTS]


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of Ra Rb^T per matrix pair, degrees."""
    q = rot.matrix_to_quat(Ra @ np.swapaxes(Rb, -1, -2))  # atan2 form: arccos of the trace loses precision near 0
    return np.degrees(2 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0])))


def check_against_fk(ob, conv, motion, start: int, frames) -> dict:
    """Key nothing: compare the armature's evaluated pose at scene frames start+f with FK of `motion`."""
    import bpy

    wr, wp = rot.forward_kinematics(motion.rotations, motion.positions, motion.skeleton.parents)
    Mw = np.array(ob.matrix_world)
    Mrot = Mw[:3, :3] / np.linalg.norm(Mw[:3, :3], axis=0, keepdims=True)
    G = rot.quat_to_matrix(conv.space_rot)
    pos_err, rot_err = 0.0, 0.0
    R0_b = R0_g = None
    for f in frames:
        bpy.context.scene.frame_set(start + f)
        heads = pose_heads_world(ob)
        arm = conv.gesture_to_armature(wp[f])
        want = (Mw[:3, :3] @ arm.T).T + Mw[:3, 3]
        pos_err = max(pos_err, float(np.abs(np.linalg.norm(heads - want, axis=1)).max()) * 1000.0)  # metres -> mm
        Rb = pose_rots_world(ob)
        Rg = Mrot @ G @ rot.quat_to_matrix(wr[f]) @ G.T
        if R0_b is None:
            R0_b, R0_g = Rb, Rg
        rel_b = Rb @ np.swapaxes(R0_b, -1, -2)
        rel_g = Rg @ np.swapaxes(R0_g, -1, -2)
        rot_err = max(rot_err, float(angle_deg(rel_b, rel_g).max()))
    return {"pos_mm": pos_err, "rot_deg": rot_err}
