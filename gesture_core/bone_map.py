"""Bone maps for retargeting: which bone of a humanoid armature plays which ZeroEGGS joint.

Why its own module: detection (bone names + parent links) and the JSON file format are plain data logic,
used by the panel, batch and the transfer alike, and tested without Blender.

Detected from names (any `prefix:`, a leading 'Root_' / 'Bip01 ' / 'DEF-' segment, sides as `.L`, `_l`,
`Left...`, `L_...`) and parent links (hips = common ancestor of the thighs, chest = common ancestor of the
shoulders, spine and neck = the chains between), or read from a small JSON file
`{"bones": {target bone: ZeroEGGS joint}}`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputFileError, SkeletonError
from .skeleton import zeggs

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


