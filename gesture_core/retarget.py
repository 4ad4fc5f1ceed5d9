"""Retargeting ZeroEGGS motion onto any humanoid armature: bone maps and rest-pose-aware rotation transfer.

Why its own module: the maths and the bone-map logic are plain NumPy, testable without Blender;
the Blender side only reads rest matrices and writes the keys.

Method (quaternions wxyz; the target's rest matrices in its armature space).
1. Bone map: target bone -> ZeroEGGS joint, detected from bone names (any `prefix:`, sides as
   `.L`, `_l`, `Left...`, `L_...`) and parent links (hips = common ancestor of the thighs,
   chest = common ancestor of the shoulders, spine and neck = the chains between), or read
   from a small JSON file. A leading 'Root_' / 'Bip01 ' / 'DEF-' segment is looked behind.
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

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import rotations as rot
from .errors import InputFileError, SkeletonError
from .motion import Motion
from .skeleton import Skeleton, zeggs, zeggs_mean_pose

FORMAT = "speech-gestures bone map"
VERSION = 1

SIDES = {"L": "Left", "R": "Right"}
LIMBS = {  # part -> (ZeroEGGS joint without side, names it goes by once side and separators are removed)
    "shoulder": ("Shoulder", {"shoulder", "clavicle", "collar", "collarbone"}),
    "upper_arm": ("Arm", {"upperarm", "arm", "uparm", "humerus"}),
    "forearm": ("ForeArm", {"forearm", "lowerarm", "loarm", "elbow"}),
    "hand": ("Hand", {"hand", "wrist"}),
    "thigh": ("UpLeg", {"thigh", "upleg", "upperleg", "femur"}),
    "shin": ("Leg", {"shin", "leg", "lowerleg", "loleg", "calf", "knee"}),
    "foot": ("Foot", {"foot", "ankle"}),
    "toe": ("ToeBase", {"toe", "toes", "toebase", "ball"}),
}
FINGERS = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "pinky": "Pinky", "little": "Pinky"}
_FINGER_RE = re.compile(r"^(?:hand)?f?(thumb|index|middle|ring|pinky|little)(?:finger)?0*([1-3])$")
REQUIRED_LIMBS = ("upper_arm", "forearm", "hand", "thigh", "shin")
SPINE_SOURCE = ("Spine", "Spine1", "Spine2", "Spine3")
NECK_SOURCE = ("Neck", "Neck1")
EXAMPLES = {
    "upper_arm": "upper_arm.L, LeftArm, UpperArm_L",
    "forearm": "forearm.L, LeftForeArm, lowerarm_l",
    "hand": "hand.L, LeftHand, Hand_L",
    "thigh": "thigh.L, LeftUpLeg, Thigh_L",
    "shin": "shin.L, LeftLeg, calf_l",
}


class BoneMapError(InputFileError):
    """A bone-map JSON file that cannot be read or names bones / joints that do not exist."""


# ----------------------------------------------------------------------------------------- names


def parse_name(name: str) -> tuple[str, str]:
    """(side 'L' | 'R' | '', base) of a bone name: prefix up to ':' dropped, lowercase, no separators."""
    s = name.rsplit(":", 1)[-1].strip()
    side = ""
    m = re.match(r"^(left|right)(.*)$", s, re.I)
    if m and m.group(2):
        side, s = m.group(1)[0].upper(), m.group(2)
    else:
        m = re.match(r"^(.+?)[._\- ](left|right|l|r)$", s, re.I)
        if m:
            side, s = m.group(2)[0].upper(), m.group(1)
        else:
            m = re.match(r"^(l|r)[._\- ](.+)$", s, re.I)
            if m:
                side, s = m.group(1).upper(), m.group(2)
    return side, re.sub(r"[._\-\s]+", "", s).lower()


def _part_of(base: str) -> tuple[str, int] | None:
    """('upper_arm', 0) / ('finger:index', 2) for a side-less base name, else None."""
    for part, (_, names) in LIMBS.items():
        if base in names:
            return part, 0
    m = _FINGER_RE.match(base)
    if m:
        return f"finger:{FINGERS[m.group(1)]}", int(m.group(2))
    return None


def _tails(name: str):
    """The name, then without each leading 'Prefix_' / 'Bip01 ' / 'DEF-' segment in turn (up to three)."""
    yield name
    rest = name.rsplit(":", 1)[-1]
    for _ in range(3):
        parts = re.split(r"[_\s\-]", rest, maxsplit=1)
        if len(parts) < 2 or not parts[1]:
            return
        rest = parts[1]
        yield rest


def _known(name: str):
    """(side, part, number) of a limb or finger bone, also behind a prefix such as 'Root_'; None otherwise."""
    for cand in _tails(name):
        side, base = parse_name(cand)
        got = _part_of(base) if side else None
        if got:
            return (side, *got)
    return None


def _is_head(name: str) -> bool:
    return any(parse_name(c) == ("", "head") for c in _tails(name))


def _stem(name: str) -> str:
    return re.sub(r"[._\-\s]*\d+$", "", name.rsplit(":", 1)[-1]).lower()


# -------------------------------------------------------------------------------------- bone maps


@dataclass
class Row:
    """One line of the map as the panel shows it: body part, ZeroEGGS joint, target bone ('' when not found)."""

    part: str
    source: str
    target: str
    ok: bool
    note: str = ""


@dataclass
class BoneMap:
    """Target bone name -> ZeroEGGS joint name; `rows` tell which parts were found (for display)."""

    bones: dict[str, str]
    rows: list[Row] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "version": VERSION, "source": "ZeroEGGS", "bones": self.bones}, indent=2)

    @property
    def problems(self) -> list[Row]:
        return [r for r in self.rows if not r.ok]


class _Tree:
    def __init__(self, names, parents):
        self.names = list(names)
        self.parents = [int(p) for p in parents]
        self.depth = [self._d(j) for j in range(len(self.names))]

    def _d(self, j):
        d = 0
        while self.parents[j] >= 0:
            j, d = self.parents[j], d + 1
        return d

    def ancestors(self, j):
        out = []
        while self.parents[j] >= 0:
            j = self.parents[j]
            out.append(j)
        return out

    def is_below(self, j, a):
        return a in self.ancestors(j)

    def common(self, a, b):
        up = [a, *self.ancestors(a)]
        for c in [b, *self.ancestors(b)]:
            if c in up:
                return c
        return None

    def path(self, top, bottom):
        """Bones from just below `top` down to `bottom` (inclusive), top to bottom."""
        out = []
        j = bottom
        while j != top and j >= 0:
            out.append(j)
            j = self.parents[j]
        return out[::-1] if j == top else []

    def children(self, j):
        return [c for c, p in enumerate(self.parents) if p == j]


def _spread(targets: list[int], sources: tuple[str, ...], single: int) -> list[tuple[int, str]]:
    """Map a chain of target bones onto a chain of source joints, ends to ends (one bone: sources[single])."""
    n = len(targets)
    if n == 0:
        return []
    idx = np.round(np.linspace(0, len(sources) - 1, n)).astype(int) if n > 1 else [single]
    return [(t, sources[i]) for t, i in zip(targets, idx)]


def detect_bone_map(names, parents) -> BoneMap:
    """Bone map of a humanoid from its bone names and parent indices (-1: no parent); never raises.

    Check `check_detected` (or BoneMap.problems) for what was not found.
    """
    tree = _Tree(names, parents)
    cands: dict[tuple[str, str, int], list[int]] = {}
    for j, n in enumerate(tree.names):
        got = _known(n)
        if got:
            cands.setdefault(got, []).append(j)
    rows: list[Row] = []
    bones: dict[str, str] = {}
    found: dict[tuple[str, str], int] = {}

    def pick(key, below):
        js = cands.get(key, [])
        good = [j for j in js if below is None or tree.is_below(j, below)]
        js = good or js
        return min(js, key=lambda j: tree.depth[j]) if js else None

    for side in ("L", "R"):
        prev = None
        for part in ("shoulder", "upper_arm", "forearm", "hand", "thigh", "shin", "foot", "toe"):
            if part == "thigh":
                prev = None
            j = pick((side, part, 0), prev)
            src = SIDES[side] + LIMBS[part][0]
            label = f"{part.replace('_', ' ')}.{side}"
            if j is None:
                rows.append(Row(label, src, "", part not in REQUIRED_LIMBS, "not found"))
                continue
            if prev is not None and not tree.is_below(j, prev):
                rows.append(Row(label, src, tree.names[j], False, f"not below {tree.names[prev]!r}"))
            else:
                rows.append(Row(label, src, tree.names[j], True))
            bones[tree.names[j]] = src
            found[(side, part)] = j
            prev = j
        hand = found.get((side, "hand"))
        for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky"):
            for k in (1, 2, 3):
                j = pick((side, f"finger:{finger}", k), hand)
                if j is not None and (hand is None or tree.is_below(j, hand)):
                    bones[tree.names[j]] = f"{SIDES[side]}Hand{finger}{k}"

    hips = chest = head = None
    if ("L", "thigh") in found and ("R", "thigh") in found:
        hips = tree.common(found["L", "thigh"], found["R", "thigh"])
    arm_tops = [found.get((s, "shoulder"), found.get((s, "upper_arm"))) for s in ("L", "R")]
    if None not in arm_tops:
        chest = tree.common(*arm_tops)
        if chest in arm_tops:
            chest = None
    if hips is not None and chest is not None and not tree.is_below(chest, hips):
        hips = tree.common(hips, chest)  # thighs under a pelvis bone beside the spine: the hips are above both
    rows.insert(0, Row("hips", "Hips", tree.names[hips] if hips is not None else "", hips is not None,
                       "" if hips is not None else "no common parent of both thighs"))  # fmt: skip
    if hips is not None:
        bones[tree.names[hips]] = "Hips"
    spine = tree.path(hips, chest) if hips is not None and chest is not None else []
    ok = bool(spine)
    note = "" if ok else ("no common parent of both arms" if chest is None else "chest is not above the hips")
    rows.insert(1, Row("spine", "Spine..Spine3", ", ".join(tree.names[j] for j in spine), ok, note))
    for j, s in _spread(spine, SPINE_SOURCE, -1):
        bones[tree.names[j]] = s
    if ok:
        heads = [j for j, n in enumerate(tree.names) if _is_head(n) and tree.is_below(j, chest)]
        if heads:
            head = min(heads, key=lambda j: tree.depth[j])
        else:  # a chain continuing the spine's name (Rigify: spine.004 .. spine.006): its last bone is the head
            j, stem = chest, _stem(tree.names[chest])
            while True:
                nxt = [c for c in tree.children(j) if _stem(tree.names[c]) == stem]
                if not nxt:
                    break
                j = nxt[0]
            head = j if j != chest else None
    rows.insert(2, Row("head", "Head", tree.names[head] if head is not None else "", True,
                       "" if head is not None else "not found (optional)"))  # fmt: skip
    if head is not None:
        bones[tree.names[head]] = "Head"
        for j, s in _spread(tree.path(chest, head)[:-1], NECK_SOURCE, 0):
            bones[tree.names[j]] = s
    return BoneMap(bones, rows)


def check_detected(bmap: BoneMap, rig_name: str) -> BoneMap:
    """Raise SkeletonError naming every required part that detection did not find."""
    bad = bmap.problems
    if bad:
        parts = []
        for r in bad:
            hint = EXAMPLES.get(r.part.split(".")[0].replace(" ", "_"))
            parts.append(f"{r.part} ({r.note}{'; names like ' + hint if hint and not r.target else ''})")
        raise SkeletonError(f"armature {rig_name!r} cannot be retargeted: missing or misplaced " + "; ".join(parts))
    return bmap


REQUIRED_SOURCES = ("Hips", "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
                    "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg")  # fmt: skip


def validate_bone_map(bmap: BoneMap, bone_names, where: str = "bone map") -> BoneMap:
    """Raise SkeletonError unless every mapped target bone exists, every joint is a ZeroEGGS joint and the
    required joints (hips, both arms and legs) are mapped, hips once."""
    have = set(bone_names)
    joints = set(zeggs().names)
    missing = [b for b in bmap.bones if b not in have]
    if missing:
        raise SkeletonError(f"{where}: the armature has no bone(s) named " + ", ".join(repr(b) for b in missing))
    unknown = sorted({s for s in bmap.bones.values() if s not in joints})
    if unknown:
        raise SkeletonError(f"{where}: not ZeroEGGS joint(s): " + ", ".join(repr(s) for s in unknown))
    mapped = list(bmap.bones.values())
    lack = [s for s in REQUIRED_SOURCES if s not in mapped]
    if lack:
        raise SkeletonError(f"{where}: no bone mapped to the required joint(s) " + ", ".join(lack))
    if mapped.count("Hips") > 1:
        raise SkeletonError(f"{where}: several bones mapped to Hips (the root moves one bone)")
    return bmap


def load_bone_map(path) -> BoneMap:
    """Read a bone-map JSON file ({"bones": {target bone: ZeroEGGS joint}}); BoneMapError names the problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BoneMapError(path, "bone map file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BoneMapError(path, f"cannot read bone map ({e})") from None
    except json.JSONDecodeError as e:
        raise BoneMapError(path, f"not valid JSON ({e.msg})", e.lineno) from None
    if not isinstance(data, dict) or not isinstance(data.get("bones"), dict):
        raise BoneMapError(path, 'expected an object with a "bones" object {target bone: ZeroEGGS joint}')
    if data.get("format", FORMAT) != FORMAT or int(data.get("version", VERSION)) > VERSION:
        raise BoneMapError(path, f"not a {FORMAT!r} of version <= {VERSION}")
    bad = [k for k, v in data["bones"].items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise BoneMapError(path, f"bone map entries must be strings: {bad[:5]}")
    return BoneMap(dict(data["bones"]))


def save_bone_map(bmap: BoneMap, path) -> None:
    Path(path).write_text(bmap.to_json() + "\n", encoding="utf-8")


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
