"""Test rigs and measurements for retargeting, shared by the pure tests and the Blender scripts (no bpy here).

A Mixamo-named humanoid in an A-pose with other proportions than ZeroEGGS and non-zero bone rolls,
and the angles the tests compare (elbow flexion, upper-arm elevation against the spine, palm normal),
which do not depend on where the character stands.
"""

from __future__ import annotations

import numpy as np

SIDES = (("Left", 1.0), ("Right", -1.0))


def mixamo_layout(prefix: str = "mixamorig:", arm_down_deg: float = 40.0, seed: int = 1):
    """[(name, parent or None, head, tail, roll)] in Blender axes (Z up, facing -Y), metres, A-pose."""
    rng = np.random.default_rng(seed)
    out = []

    def add(name, parent, head, tail):
        out.append([prefix + name, prefix + parent if parent else None, np.array(head, float), np.array(tail, float),
                    float(rng.uniform(-2.5, 2.5))])  # fmt: skip

    add("Hips", None, (0, 0.01, 0.92), (0, 0.01, 1.02))
    add("Spine", "Hips", (0, 0.01, 1.02), (0, 0.0, 1.14))
    add("Spine1", "Spine", (0, 0.0, 1.14), (0, 0.01, 1.27))
    add("Spine2", "Spine1", (0, 0.01, 1.27), (0, 0.02, 1.42))
    add("Neck", "Spine2", (0, 0.02, 1.42), (0, 0.0, 1.52))
    add("Head", "Neck", (0, 0.0, 1.52), (0, -0.01, 1.70))
    add("HeadTop_End", "Head", (0, -0.01, 1.70), (0, -0.01, 1.78))
    a = np.radians(arm_down_deg)
    for side, s in SIDES:
        down = np.array([s * np.cos(a), 0.0, -np.sin(a)])
        sh = np.array([s * 0.04, 0.02, 1.38])
        arm = np.array([s * 0.17, 0.03, 1.38])
        elbow = arm + 0.31 * down
        wrist = elbow + 0.29 * down
        add(f"{side}Shoulder", "Spine2", sh, arm)
        add(f"{side}Arm", f"{side}Shoulder", arm, elbow)
        add(f"{side}ForeArm", f"{side}Arm", elbow, wrist)
        add(f"{side}Hand", f"{side}ForeArm", wrist, wrist + 0.09 * down)
        for k, (finger, dy) in enumerate((("Thumb", -0.035), ("Index", -0.025), ("Middle", 0.0), ("Ring", 0.02),
                                          ("Pinky", 0.038))):  # fmt: skip
            base = wrist + (0.05 if k else 0.025) * down + np.array([0, dy, 0])
            step = 0.025 * (down + np.array([0, -0.5 if k == 0 else 0.0, 0]))
            parent = f"{side}Hand"
            for n in (1, 2, 3):
                add(f"{side}Hand{finger}{n}", parent, base, base + step)
                parent, base = f"{side}Hand{finger}{n}", base + step
        hip = np.array([s * 0.10, 0.01, 0.92])
        knee = hip + np.array([0, 0.0, -0.40])
        ankle = knee + np.array([0, 0.02, -0.42])
        toe = ankle + np.array([0, -0.12, -0.07])
        add(f"{side}UpLeg", "Hips", hip, knee)
        add(f"{side}Leg", f"{side}UpLeg", knee, ankle)
        add(f"{side}Foot", f"{side}Leg", ankle, toe)
        add(f"{side}ToeBase", f"{side}Foot", toe, toe + np.array([0, -0.06, 0]))
    return out


def bone_matrix(head, tail, roll) -> np.ndarray:
    """A 4x4 rest matrix with Y along head->tail and the given roll about it (Blender's layout)."""
    y = np.asarray(tail, float) - np.asarray(head, float)
    y /= np.linalg.norm(y)
    ref = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(y, ref)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    c, s = np.cos(roll), np.sin(roll)
    x, z = c * x - s * z, s * x + c * z
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, head
    return M


def pose_fk(rest_mats, parents, basis_q, hips_loc, hips: int) -> np.ndarray:
    """Posed heads (F, B, 3) as Blender computes them: M_b = M_p inv(Rest_p) Rest_b Basis_b (hips translated)."""
    from gesture_core import rotations as rot

    F, B = basis_q.shape[:2]
    basis = np.tile(np.eye(4), (F, B, 1, 1))
    basis[..., :3, :3] = rot.quat_to_matrix(basis_q)
    basis[:, hips, :3, 3] = hips_loc
    M = np.empty((F, B, 4, 4))
    for b in range(B):
        p = parents[b]
        local = rest_mats[b] if p < 0 else np.linalg.inv(rest_mats[p]) @ rest_mats[b]
        M[:, b] = (local @ basis[:, b]) if p < 0 else M[:, p] @ local @ basis[:, b]
    return M[..., :3, 3]


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def arm_measures(P: dict) -> dict:
    """Angles per frame from joint positions P[name] (F, 3), names: spine (its lowest joint), neck and per side
    (Left/Right) arm, forearm, hand, index, middle, pinky. Palm normals are returned as unit vectors."""
    out = {}
    spine = P["neck"] - P["spine"]
    for side, _ in SIDES:
        upper = P[side + "forearm"] - P[side + "arm"]
        lower = P[side + "hand"] - P[side + "forearm"]
        out[side + "_elbow"] = _angle(upper, lower)
        out[side + "_elevation"] = _angle(upper, -spine)
        n = np.cross(P[side + "middle"] - P[side + "hand"], P[side + "index"] - P[side + "pinky"])
        out[side + "_palm"] = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return out


def source_points(world_pos, names) -> dict:
    """The measured points of a ZeroEGGS motion (world positions from Motion.world())."""
    ix = {n: i for i, n in enumerate(names)}
    P = {"spine": world_pos[:, ix["Spine"]], "neck": world_pos[:, ix["Neck"]]}
    for side, _ in SIDES:
        for key, joint in (("arm", "Arm"), ("forearm", "ForeArm"), ("hand", "Hand"), ("index", "HandIndex1"),
                           ("middle", "HandMiddle1"), ("pinky", "HandPinky1")):  # fmt: skip
            P[side + key] = world_pos[:, ix[side + joint]]
    return P


def compare(src: dict, tgt: dict, to_gesture) -> dict:
    """Median / max absolute angle errors in degrees; palm error after mapping target axes to gesture axes."""
    res = {}
    for side, _ in SIDES:
        for k in ("elbow", "elevation"):
            e = np.abs(src[f"{side}_{k}"] - tgt[f"{side}_{k}"])
            res[f"{side}_{k}_median"] = float(np.median(e))
            res[f"{side}_{k}_max"] = float(np.max(e))
        palm = _angle(src[f"{side}_palm"], to_gesture(tgt[f"{side}_palm"]))
        res[f"{side}_palm_max"] = float(np.max(palm))
    return res


def rig_axes(heads: dict):
    """Gesture axes (left, up, forward) of a rig at rest from its thigh, hips and head positions -> a mapper."""
    up = heads["head"] - heads["hips"]
    up /= np.linalg.norm(up)
    left = heads["thigh_l"] - heads["thigh_r"]
    left -= up * (left @ up)
    left /= np.linalg.norm(left)
    G = np.stack([left, up, np.cross(left, up)], axis=1)
    return lambda v: np.asarray(v) @ G  # row vectors: G^T v
