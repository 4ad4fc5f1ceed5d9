"""The 75-joint ZeroEGGS armature in Blender: find and check it, build our own, convert poses.

Conversion maths (NumPy, vectorised over frames; quaternions wxyz, Hamilton product).

gesture_core stores, per joint j, a local rotation L_j relative to the parent's *joint frame*
(BVH convention), and its space is cm, Y up, facing +Z. In the armature, each bone has a rest
orientation R_j (rotation part of `bone.matrix_local`, armature space) and head h_j; its pose
orientation is P_j = P_p * inv(R_p) * R_j * basis_j, with basis_j = `rotation_quaternion`.

1. Space: gesture space maps to armature space by x_arm = s * G x (G a signed axis
   permutation, s a power of ten), detected from the rest pose (Hips->Head is up,
   RightUpLeg->LeftUpLeg is the character's left = gesture +X). The FBX import (object scale
   0.01, rotation X +90 deg) has G = I, s = 1 (armature space *is* gesture space).
2. Joint frames: J_j, the joint's frame in armature space at rest, is either the bone's own
   frame (J_j = R_j: "joint_frames", the LaForge FBX rig, whose bone frames are the dataset's
   joint frames and whose T-pose rest is a non-zero pose), or the world-aligned frame
   (J_j = G: "zero_pose", rigs whose rest *is* the all-zero pose, such as Blender's BVH import
   and our own rig). Detected by which reading of the rest heads matches the ZeroEGGS offsets.
3. With C_j = inv(R_j) J_j (joint frame seen from the bone) and D_j = inv(J_p) J_j (the rest
   pose's own local rotation; for the root D = inv(G) J_root), a posed joint frame is
   G W_j, the posed bone frame is G W_j inv(C_j), and substituting into Blender's chain gives
       basis_j = C_j * inv(D_j) * L_j * inv(C_j)      and back:  L_j = D_j * inv(C_j) * basis_j * C_j.
   For "joint_frames" this is inv(D_j) L_j (D_j = rest rotation relative to the parent bone);
   for "zero_pose" it is inv(R_j) G L_j inv(G) R_j (the local rotation seen in the bone frame).
4. Root: the Hips head must land on s * G p (p = motion root position); the head of a root
   bone is h + R_root loc (use_local_location) or h + loc, so loc follows directly.
5. The rig's own skeleton (for FK checks / reading) has offsets inv(J_p)(h_j - h_p) / s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gesture_core import rotations as rot
from gesture_core.errors import SkeletonError
from gesture_core.motion import Motion
from gesture_core.skeleton import Skeleton, zeggs

REST_MODELS = ("joint_frames", "zero_pose")
REST_MODEL_PROP = "zeggs_rest_model"  # armature-data custom property that overrides detection
OWN_RIG_NAME = "ZeroEGGS"


# ---------------------------------------------------------------------------------------------
# finding and checking


def missing_bones(ob) -> list[str]:
    """ZeroEGGS joint names that the armature object lacks (empty list: all 75 are there)."""
    if ob is None or ob.type != "ARMATURE":
        return list(zeggs().names)
    have = {b.name for b in ob.data.bones}
    return [n for n in zeggs().names if n not in have]


def hierarchy_problems(ob) -> list[str]:
    """Bones whose parent differs from the ZeroEGGS hierarchy, as readable lines."""
    sk = zeggs()
    bones = ob.data.bones
    out = []
    for j, name in enumerate(sk.names):
        b = bones.get(name)
        if b is None:
            continue
        want = sk.names[sk.parents[j]] if sk.parents[j] >= 0 else None
        have = b.parent.name if b.parent is not None else None
        if have != want:
            out.append(f"{name} (parent {have!r}, expected {want!r})")
    return out


def is_zeggs_armature(ob) -> bool:
    return ob is not None and ob.type == "ARMATURE" and not missing_bones(ob) and not hierarchy_problems(ob)


def check_armature(ob) -> None:
    """Raise SkeletonError naming what is wrong when `ob` is not a usable ZeroEGGS armature."""
    if ob is None:
        raise SkeletonError("no armature: select the 75-bone ZeroEGGS armature (or add one: Add > ZeroEGGS Armature)")
    if ob.type != "ARMATURE":
        raise SkeletonError(f"object {ob.name!r} is not an armature (it is of type {ob.type})")
    miss = missing_bones(ob)
    if miss:
        shown = ", ".join(miss[:8]) + (f" and {len(miss) - 8} more" if len(miss) > 8 else "")
        raise SkeletonError(f"armature {ob.name!r} is not the ZeroEGGS rig: {len(miss)} of 75 bones missing ({shown})")
    bad = hierarchy_problems(ob)
    if bad:
        raise SkeletonError(
            f"armature {ob.name!r} has the ZeroEGGS bone names but a different hierarchy: " + "; ".join(bad[:5])
        )


def find_armature(context=None, objects=None):
    """The ZeroEGGS armature to use: the active object if it is one, else the only one in the scene.

    Returns None when there is none; raises SkeletonError when several candidates make the
    choice ambiguous and none is active.
    """
    import bpy

    context = context or bpy.context
    active = getattr(context, "active_object", None)
    if is_zeggs_armature(active):
        return active
    pool = objects if objects is not None else context.scene.objects
    cands = [o for o in pool if is_zeggs_armature(o)]
    if len(cands) == 1:
        return cands[0]
    if len(cands) > 1:
        names = ", ".join(sorted(o.name for o in cands))
        raise SkeletonError(f"several ZeroEGGS armatures in the scene ({names}): make one of them active")
    return None


# ---------------------------------------------------------------------------------------------
# conversion


def _left_matrix(p: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrix of q -> p * q."""
    w, x, y, z = np.moveaxis(p, -1, 0)
    return np.stack(
        [
            np.stack([w, -x, -y, -z], -1),
            np.stack([x, w, -z, y], -1),
            np.stack([y, z, w, -x], -1),
            np.stack([z, -y, x, w], -1),
        ],
        -2,
    )


def _right_matrix(r: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrix of q -> q * r."""
    w, x, y, z = np.moveaxis(r, -1, 0)
    return np.stack(
        [
            np.stack([w, -x, -y, -z], -1),
            np.stack([x, w, z, -y], -1),
            np.stack([y, -z, w, x], -1),
            np.stack([z, y, -x, w], -1),
        ],
        -2,
    )


def _snap_rotation(M: np.ndarray, what: str) -> np.ndarray:
    S = np.round(M)
    if not (np.allclose(np.abs(S).sum(0), 1) and np.allclose(np.abs(S).sum(1), 1)) or np.abs(M - S).max() > 0.35:
        raise SkeletonError(
            f"{what}: the rest pose is not upright along an axis (Hips->Head and the hips line must follow axes)"
        )
    return S


@dataclass
class RigConversion:
    """Rest data of one ZeroEGGS armature and the pose <-> gesture_core conversion for it.

    All arrays are in ZeroEGGS joint order (75). Built by `rig_conversion(ob)` in Blender, or
    from plain arrays with `RigConversion.from_rest` (no bpy needed).
    """

    names: list[str]
    parents: np.ndarray  # (J,)
    rest_head: np.ndarray  # (J, 3) armature space
    rest_rot: np.ndarray  # (J, 4) R_j, armature space
    space_rot: np.ndarray  # (4,) G: gesture -> armature axes
    space_scale: float  # s: armature units per gesture cm
    model: str  # "joint_frames" | "zero_pose"
    root_local_location: bool = True

    @classmethod
    def from_rest(
        cls, rest_head, rest_rot, model: str | None = None, root_local_location: bool = True
    ) -> RigConversion:
        sk = zeggs()
        head = np.asarray(rest_head, dtype=np.float64)
        rr = rot.quat_normalize(np.asarray(rest_rot, dtype=np.float64))
        ix = {n: i for i, n in enumerate(sk.names)}
        up_a = head[ix["Head"]] - head[ix["Hips"]]
        left_a = head[ix["LeftUpLeg"]] - head[ix["RightUpLeg"]]
        _, zpos = rot.forward_kinematics(rot.quat_identity(sk.n_joints), sk.offsets, sk.parents)
        up_g = zpos[ix["Head"]] - zpos[ix["Hips"]]
        if np.linalg.norm(up_a) < 1e-9 or np.linalg.norm(left_a) < 1e-9:
            raise SkeletonError("armature rest pose is degenerate (Hips, Head or the legs coincide)")
        u = up_a / np.linalg.norm(up_a)
        lft = left_a - u * (left_a @ u)
        lft /= np.linalg.norm(lft)
        G = _snap_rotation(np.stack([lft, u, np.cross(lft, u)], axis=1), "armature")
        scale = float(10.0 ** np.round(np.log10(np.linalg.norm(up_a) / np.linalg.norm(up_g))))
        conv = cls(
            sk.names, sk.parents.copy(), head, rr, rot.matrix_to_quat(G), scale, "joint_frames", root_local_location
        )
        if model is None:
            scores = {m: conv._offset_agreement(m) for m in REST_MODELS}
            model = max(scores, key=scores.get)
            if scores[model] < 0.8:
                raise SkeletonError(
                    "armature rest pose matches neither the ZeroEGGS joint frames nor its zero pose "
                    f"(agreement {scores[model]:.2f}); set the armature property {REST_MODEL_PROP!r} to one of {REST_MODELS}"
                )
        if model not in REST_MODELS:
            raise SkeletonError(f"unknown rest model {model!r}; expected one of {REST_MODELS}")
        conv.model = model
        conv._prepare()
        return conv

    # -- derived quantities

    def _joint_frames(self, model: str) -> np.ndarray:
        if model == "joint_frames":
            return self.rest_rot.copy()
        return np.broadcast_to(self.space_rot, self.rest_rot.shape).copy()

    def _offsets(self, model: str) -> np.ndarray:
        J = self._joint_frames(model)
        off = np.empty_like(self.rest_head)
        p = self.parents
        off[0] = rot.quat_rotate(rot.quat_conj(self.space_rot), self.rest_head[0])
        off[1:] = rot.quat_rotate(rot.quat_conj(J[p[1:]]), self.rest_head[1:] - self.rest_head[p[1:]])
        return off / self.space_scale

    def _offset_agreement(self, model: str) -> float:
        """Mean cosine between this rig's offsets (read under `model`) and the ZeroEGGS offsets."""
        ref = zeggs().offsets
        mine = self._offsets(model)
        use = (np.linalg.norm(ref, axis=1) > 0.5) & (np.linalg.norm(mine, axis=1) > 1e-6)
        use[0] = False
        a, b = ref[use], mine[use]
        cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        return float(cos.mean())

    def _prepare(self) -> None:
        J = self._joint_frames(self.model)
        p = self.parents
        C = rot.quat_mul(rot.quat_conj(self.rest_rot), J)
        D = np.empty_like(J)
        D[0] = rot.quat_mul(rot.quat_conj(self.space_rot), J[0])
        D[1:] = rot.quat_mul(rot.quat_conj(J[p[1:]]), J[1:])
        self._pre = rot.quat_normalize(rot.quat_mul(C, rot.quat_conj(D)))  # C inv(D)
        self._post = rot.quat_conj(C)  # inv(C)
        # pre * q * post is linear in q: one (4, 4) matrix per joint, applied in a single einsum
        self._fwd = _left_matrix(self._pre) @ _right_matrix(self._post)
        self._inv = np.swapaxes(self._fwd, -1, -2)  # orthogonal: unit quaternions map to unit quaternions
        self.rest_local = rot.quat_canonical(rot.quat_normalize(D))

    def skeleton(self) -> Skeleton:
        """This rig's own skeleton in gesture_core units (cm): same names/parents, its bone lengths."""
        return Skeleton(self.names, self.parents, self._offsets(self.model))

    def gesture_to_armature(self, points: np.ndarray) -> np.ndarray:
        """Gesture-space positions (..., 3) -> armature space."""
        return self.space_scale * rot.quat_rotate(self.space_rot, np.asarray(points, dtype=np.float64))

    def armature_to_gesture(self, points: np.ndarray) -> np.ndarray:
        return rot.quat_rotate(rot.quat_conj(self.space_rot), np.asarray(points, dtype=np.float64)) / self.space_scale

    # -- the conversion itself

    def to_pose(self, local_rot: np.ndarray, root_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gesture local rotations (F, J, 4) and root positions (F, 3) -> (basis quats (F, J, 4), Hips location (F, 3))."""
        q = np.einsum("jab,fjb->fja", self._fwd, np.asarray(local_rot, dtype=np.float64), optimize=True)
        q = rot.quat_unroll(q, axis=0)
        delta = self.gesture_to_armature(root_pos) - self.rest_head[0]
        if self.root_local_location:
            delta = rot.quat_rotate(rot.quat_conj(self.rest_rot[0]), delta)
        return q, delta

    def from_pose(self, basis: np.ndarray, root_loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of `to_pose`: (basis quats (F, J, 4), Hips location (F, 3)) -> (local rotations, root positions)."""
        basis = rot.quat_normalize(np.asarray(basis, dtype=np.float64))
        q = np.einsum("jab,fjb->fja", self._inv, basis, optimize=True)
        loc = np.asarray(root_loc, dtype=np.float64)
        if self.root_local_location:
            loc = rot.quat_rotate(self.rest_rot[0], loc)
        return rot.quat_unroll(rot.quat_normalize(q), axis=0), self.armature_to_gesture(self.rest_head[0] + loc)

    def motion_to_pose(self, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
        if motion.skeleton.names != self.names:
            miss = [n for n in self.names if n not in set(motion.skeleton.names)] or ["(joint order differs)"]
            raise SkeletonError(f"motion is not on the 75-joint ZeroEGGS skeleton (missing {miss[:5]})")
        return self.to_pose(motion.rotations, motion.root_positions)

    def pose_to_motion(self, basis: np.ndarray, root_loc: np.ndarray, fps: float) -> Motion:
        local, root = self.from_pose(basis, root_loc)
        return Motion.from_root(self.skeleton(), fps, root, local)


def rig_conversion(ob, model: str | None = None) -> RigConversion:
    """RigConversion for a ZeroEGGS armature object (checked first; raises SkeletonError)."""
    check_armature(ob)
    names = zeggs().names
    bones = ob.data.bones
    mats = np.array([np.array(bones[n].matrix_local, dtype=np.float64) for n in names])
    rest_rot = rot.matrix_to_quat(mats[:, :3, :3])
    if model is None:
        prop = ob.data.get(REST_MODEL_PROP)
        model = str(prop) if prop else None
    return RigConversion.from_rest(mats[:, :3, 3], rest_rot, model, bool(bones["Hips"].use_local_location))


# ---------------------------------------------------------------------------------------------
# our own rig


def _own_bone_layout(sk: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Heads at the zero-pose FK positions; tails toward the chain's continuation."""
    _, head = rot.forward_kinematics(rot.quat_identity(sk.n_joints), sk.offsets, sk.parents)
    tail = np.empty_like(head)
    direction = np.zeros_like(head)
    lengths = np.zeros(sk.n_joints)
    for j in range(sk.n_joints):
        kids = sk.children(j)
        side = ("Left" in sk.names[j]) or ("Right" in sk.names[j])
        central = [c for c in kids if not side and "Left" not in sk.names[c] and "Right" not in sk.names[c]]
        real = [c for c in kids if np.linalg.norm(sk.offsets[c]) > 1e-6]
        if central:
            vec = sk.offsets[central[0]]
        elif real:
            vec = np.mean([sk.offsets[c] for c in real], axis=0)
        else:
            vec = np.zeros(3)
        n = np.linalg.norm(vec)
        if n > 1e-6:
            direction[j], lengths[j] = vec / n, n
        else:  # leaf or zero-length child: continue the parent's direction
            p = sk.parents[j]
            direction[j] = direction[p] if p >= 0 else np.array([0.0, 1.0, 0.0])
            lengths[j] = 0.5 * lengths[p] if p >= 0 else 10.0
    lengths = np.maximum(lengths, 1.0)
    tail = head + direction * lengths[:, None]
    return head, tail


def create_zeggs_armature(context=None, name: str = OWN_RIG_NAME):
    """Add our own 75-bone ZeroEGGS armature to the scene and return the object.

    Convention (same as the FBX import, so one code path serves both): bones are in cm with
    Y up, the character facing +Z (gesture_core space == armature space); the object has
    scale 0.01 and rotation X +90 deg, so the character stands in metres, Z up, facing -Y.
    The rest pose is the all-zero pose of the dataset (arms raised along +Y); bone rolls put
    each bone's Z axis towards the character's front (+Z; +Y for bones lying along Z), so a
    bone's local axes are an axis permutation of its joint frame.
    """
    import math

    import bpy

    context = context or bpy.context
    sk = zeggs()
    head, tail = _own_bone_layout(sk)
    data = bpy.data.armatures.new(name)
    data[REST_MODEL_PROP] = "zero_pose"
    ob = bpy.data.objects.new(name, data)
    ob.scale = (0.01, 0.01, 0.01)
    ob.rotation_euler = (math.radians(90.0), 0.0, 0.0)
    (context.collection or context.scene.collection).objects.link(ob)
    prev_active = context.view_layer.objects.active
    prev_mode = prev_active.mode if prev_active is not None else "OBJECT"
    if prev_mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        ebs = []
        for j, n in enumerate(sk.names):
            eb = data.edit_bones.new(n)
            eb.head = head[j].tolist()
            eb.tail = tail[j].tolist()
            d = tail[j] - head[j]
            ref = (0.0, 1.0, 0.0) if abs(d[2]) > 0.9 * np.linalg.norm(d) else (0.0, 0.0, 1.0)
            eb.align_roll(ref)
            if sk.parents[j] >= 0:
                eb.parent = ebs[sk.parents[j]]
            eb.use_connect = False
            ebs.append(eb)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    for pb in ob.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return ob
