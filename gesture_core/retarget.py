"""Retargeting ZeroEGGS motion onto any humanoid armature: bone maps and rest-pose-aware rotation transfer.

Why its own module: the maths is plain NumPy, testable without Blender;
the Blender side only reads rest matrices and writes the keys.

Method (quaternions wxyz; the target's rest matrices in its armature space).
1. Bone map: target bone -> ZeroEGGS joint (gesture_core.bone_map: detected, or a JSON file).
2. Anatomical frames: for every mapped bone a frame [primary, secondary, primary x secondary]
   built from joint positions, the same way on both rigs: primary = the bone's direction to
   its mapped continuation (upper arm -> forearm, hand -> middle finger), secondary = the
   character's forward (up for feet and toes, the index-to-pinky line across the palm for
   forearms, hands and fingers), hips = the thighs' left-right line with the trunk's up.
   The source's frames come from the dataset's mean pose, the target's from its rest pose,
   so T-pose, A-pose and any bone roll are all the same to the method.
3. Transfer: with S_j(t) the source joint's world rotation, S_j0 the mean pose's, A_s0 and
   A_r the two frames and R_b the target bone's rest rotation, the target bone's armature
   rotation is B_b(t) = G S_j(t) inv(S_j0) A_s0 inv(A_r) R_b (G: gesture axes -> the
   target's left / up / forward), so each mapped bone's frame follows the source's, twist
   included (a target bone spanning several source joints, as a 3-bone spine on the 4 ZeroEGGS
   ones, is first swung so it aims at its segment's end joint); unmapped bones keep their rest
   pose relative to their parent. Blender's pose
   basis follows from B: basis_b = inv(R_b) R_p inv(B_p) B_b.
4. Root: the hips head moves by ratio * G (p(t) - p_ref), ratio = target leg length / source
   leg length; p_ref holds the source's standing hips height (and, in place, the current
   horizontal position; with root motion the first frame's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rotations as rot
from .bone_map import SPINE_SOURCE, BoneMap, validate_bone_map
from .errors import SkeletonError
from .motion import Motion
from .skeleton import Skeleton, zeggs, zeggs_mean_pose

# ------------------------------------------------------------------------------------------ rig rest


@dataclass
class TargetRest:
    """Rest data of a target armature, in its armature space (Blender: bone.matrix_local, tail_local)."""

    names: list[str]
    parents: np.ndarray  # (B,) index, -1 for no parent
    rest: np.ndarray  # (B, 4, 4) rest matrices (rotation + head)
    tails: np.ndarray  # (B, 3)
    local_location: np.ndarray  # (B,) bool: Blender's use_local_location

    def __post_init__(self):
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.rest = np.asarray(self.rest, dtype=np.float64)
        self.tails = np.asarray(self.tails, dtype=np.float64)
        self.local_location = np.asarray(self.local_location, dtype=bool)

    @property
    def heads(self) -> np.ndarray:
        return self.rest[:, :3, 3]

    def order(self) -> list[int]:
        """Bone indices with every parent before its children."""
        done, out = set(), []
        for j in range(len(self.names)):
            chain = []
            while j >= 0 and j not in done:
                chain.append(j)
                j = int(self.parents[j])
            for c in reversed(chain):
                done.add(c)
                out.append(c)
        return out


def _frame(primary, secondary, fallback):
    """Rotation matrix (..., 3, 3) with columns [p, s_orth, p x s_orth]; `fallback` where s is parallel to p."""
    p = primary / np.linalg.norm(primary, axis=-1, keepdims=True)
    s = secondary - p * np.sum(p * secondary, axis=-1, keepdims=True)
    n = np.linalg.norm(s, axis=-1, keepdims=True)
    f = fallback - p * np.sum(p * fallback, axis=-1, keepdims=True)
    s = np.where(n > 0.2 * np.linalg.norm(secondary, axis=-1, keepdims=True), s, f)
    s = s / np.linalg.norm(s, axis=-1, keepdims=True)
    return np.stack([p, s, np.cross(p, s)], axis=-1)


def _unit(v):
    return v / np.linalg.norm(v)


def _continuations(sk: Skeleton) -> dict[int, int]:
    """Each joint's child along its chain (spine -> neck, hand -> middle finger, foot -> toe)."""
    out = {}
    for j in range(sk.n_joints):
        kids = [c for c in sk.children(j) if np.linalg.norm(sk.offsets[c]) > 1e-6]
        pref = [c for c in kids if sk.names[c] in ("Spine", "Neck") or sk.names[c].endswith(("HandMiddle1",))]
        if pref or len(kids) == 1:
            out[j] = (pref or kids)[0]
        elif kids:
            out[j] = kids[0]
    return out


class Retargeter:
    """Per-bone constants for one (target rig, bone map) pair; `pose(motion)` gives Blender pose channels."""

    def __init__(self, target: TargetRest, bmap: BoneMap, source: Skeleton | None = None):
        self.target = target
        self.bmap = validate_bone_map(bmap, target.names)
        self.source = source if source is not None else zeggs()
        sk = self.source
        if sk.missing_joints(list(zeggs().names)):
            raise SkeletonError("retargeting needs motion on the 75-joint ZeroEGGS skeleton")
        tix = {n: i for i, n in enumerate(target.names)}
        six = {n: i for i, n in enumerate(sk.names)}
        self.mapped = {tix[b]: six[s] for b, s in self.bmap.bones.items()}  # target bone -> source joint
        by_src = {sk.names[s]: t for t, s in self.mapped.items()}
        H, T = target.heads, target.tails
        Rr = rot.matrix_to_quat(target.rest[:, :3, :3] / np.linalg.norm(target.rest[:, :3, :3], axis=-2, keepdims=True))
        self.rest_rot = rot.quat_normalize(Rr)

        # source reference: the mean pose, in gesture space
        S0, P0 = rot.forward_kinematics(zeggs_mean_pose(), sk.offsets, sk.parents)
        self._S0 = S0

        def src(n):
            return P0[six[n]]

        def tgt(n):
            return H[by_src[n]]

        # "up" on both rigs: hips to the highest mapped joint of the trunk (the head, else the chest ...)
        top = next((n for n in ("Head", "Neck1", "Neck", *SPINE_SOURCE[::-1]) if n in by_src), None)
        if top is not None:
            up_s, up_t = _unit(src(top) - src("Hips")), _unit(tgt(top) - tgt("Hips"))
        else:
            up_s = _unit((src("LeftArm") + src("RightArm")) / 2 - src("Hips"))
            up_t = _unit((tgt("LeftArm") + tgt("RightArm")) / 2 - tgt("Hips"))
        left_s = _unit(src("LeftUpLeg") - src("RightUpLeg"))
        fwd_s = _unit(np.cross(left_s, up_s))
        left_t = tgt("LeftUpLeg") - tgt("RightUpLeg")
        left_t = _unit(left_t - up_t * (left_t @ up_t))
        fwd_t = np.cross(left_t, up_t)
        self.G = rot.matrix_to_quat(np.stack([left_t, up_t, fwd_t], axis=1))  # gesture axes -> armature axes

        cont = _continuations(sk)
        post, ends = {}, {}
        for b, j in self.mapped.items():
            name = sk.names[j]
            # primary directions: the source segment to its continuation and the target's to the bone mapped to it
            chain, c = [], cont.get(j)
            while c is not None:
                chain.append(c)
                c = cont.get(c)
            end_t = end_s = None
            for c in chain:
                t = by_src.get(sk.names[c])
                if t is not None and self._below(t, b):
                    end_t, end_s, ends[b] = H[t], P0[c], c
                    break
            if end_t is None:
                end_t = T[b]
                end_s = P0[chain[0]] if chain else 2 * P0[j] - P0[sk.parents[j]]
                if chain:
                    ends[b] = chain[0]
            ps, pt = end_s - P0[j], end_t - H[b]
            side = "Left" if name.startswith("Left") else "Right" if name.startswith("Right") else ""
            if name == "Hips":
                ps, pt, ss, st, fs, ft = left_s, left_t, up_s, up_t, fwd_s, fwd_t
                ends.pop(b, None)
            elif name.endswith(("Foot", "ToeBase")):
                ss, st, fs, ft = up_s, up_t, fwd_s, fwd_t
            else:
                ss, st, fs, ft = fwd_s, fwd_t, up_s, up_t
                palm = (f"{side}HandIndex1", f"{side}HandPinky1")
                if side and ("Hand" in name or name.endswith("ForeArm")) and all(p in by_src for p in palm):
                    ss, st = src(palm[0]) - src(palm[1]), tgt(palm[0]) - tgt(palm[1])
            A_s0 = rot.matrix_to_quat(_frame(ps, ss, fs))
            A_r = rot.matrix_to_quat(_frame(pt, st, ft))
            q = rot.quat_mul(rot.quat_conj(S0[j]), A_s0)
            q = rot.quat_mul(q, rot.quat_mul(rot.quat_conj(A_r), self.rest_rot[b]))
            post[b] = rot.quat_normalize(q)
        self._post = post
        # segments spanning several source joints (a 3-bone spine on the 4 ZeroEGGS ones): aim at the segment's end
        self._ends = {b: (self.mapped[b], e, rot.quat_rotate(rot.quat_conj(S0[self.mapped[b]]), P0[e] - P0[self.mapped[b]]))
                      for b, e in ends.items() if sk.parents[e] != self.mapped[b]}  # fmt: skip
        self.keyed = sorted({b for m in self.mapped for b in (m, *self._ancestors(m))})
        self.hips = by_src["Hips"]
        legs = [(sk.index(f"{s}Leg"), sk.index(f"{s}Foot")) for s in ("Left", "Right")]
        src_leg = np.mean([np.linalg.norm(sk.offsets[a]) + np.linalg.norm(sk.offsets[f]) for a, f in legs])
        tl = []
        for s in ("Left", "Right"):
            th, sh = by_src[f"{s}UpLeg"], by_src[f"{s}Leg"]
            foot = H[by_src[f"{s}Foot"]] if f"{s}Foot" in by_src else T[sh]
            tl.append(np.linalg.norm(H[sh] - H[th]) + np.linalg.norm(foot - H[sh]))
        self.ratio = float(np.mean(tl) / src_leg)  # target armature units per source cm
        self.src_hips_height = float(rot.forward_kinematics(rot.quat_identity(sk.n_joints), sk.offsets,
                                                            sk.parents)[1][0, 1])  # fmt: skip

    def _ancestors(self, b):
        out, p = [], int(self.target.parents[b])
        while p >= 0:
            out.append(p)
            p = int(self.target.parents[p])
        return out

    def _below(self, t, b):
        return b in self._ancestors(t)

    def armature_rotations(self, motion: Motion) -> np.ndarray:
        """(F, B, 4) armature-space rotations of every target bone for the motion's frames."""
        if motion.skeleton.names != self.source.names:
            raise SkeletonError("motion skeleton differs from the retargeter's source skeleton (ZeroEGGS order)")
        W, P = motion.world()
        F = motion.n_frames
        B = np.empty((F, len(self.target.names), 4))
        par = self.target.parents
        for b in self.target.order():
            if b in self._post:
                S = W[:, self.mapped[b]]
                if b in self._ends:  # swing the joint's frame so its reference segment points at the segment's end
                    j, e, local = self._ends[b]
                    S = rot.quat_mul(rot.quat_between(rot.quat_rotate(S, local), P[:, e] - P[:, j]), S)
                B[:, b] = rot.quat_mul(rot.quat_mul(self.G, S), self._post[b])
            elif par[b] >= 0:
                p = par[b]
                B[:, b] = rot.quat_mul(B[:, p], rot.quat_mul(rot.quat_conj(self.rest_rot[p]), self.rest_rot[b]))
            else:
                B[:, b] = self.rest_rot[b]
        return rot.quat_normalize(B)

    def pose(self, motion: Motion, root_motion: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(basis quaternions (F, B, 4) for all bones, hips location (F, 3)) to key on the target."""
        B = self.armature_rotations(motion)
        Rr, par = self.rest_rot, self.target.parents
        basis = np.empty_like(B)
        for b in range(len(self.target.names)):
            q = B[:, b]
            if par[b] >= 0:
                p = par[b]
                q = rot.quat_mul(rot.quat_mul(Rr[p], rot.quat_conj(B[:, p])), q)
            basis[:, b] = rot.quat_mul(rot.quat_conj(Rr[b]), q)
        basis = rot.quat_unroll(rot.quat_normalize(basis), axis=0)
        p = motion.root_positions
        ref = np.empty_like(p)
        ref[:, 1] = self.src_hips_height
        ref[:, [0, 2]] = p[:1, [0, 2]] if root_motion else p[:, [0, 2]]
        d = self.ratio * rot.quat_rotate(self.G, p - ref)
        h = self.hips
        if self.target.local_location[h]:
            d = rot.quat_rotate(rot.quat_conj(Rr[h]), d)
        elif par[h] >= 0:
            d = rot.quat_rotate(rot.quat_conj(Rr[par[h]]), d)
        return basis, d

    def armature_to_gesture(self, v: np.ndarray) -> np.ndarray:
        """Directions in the target's armature space -> gesture axes (left, up, forward)."""
        return rot.quat_rotate(rot.quat_conj(self.G), np.asarray(v, dtype=np.float64))
