"""Retargeting without Blender: bone-map detection, bone-map files, and the rotation transfer measured by FK."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from blender import retarget_rigs as rigs

from gesture_core import bone_map as bm
from gesture_core import retarget as rt
from gesture_core.bvh import read_bvh
from gesture_core.errors import SkeletonError
from gesture_core.skeleton import zeggs

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def take():
    m = read_bvh(REPO / "examples" / "style_oration.bvh")
    return m.slice(0, min(m.n_frames, 1200)).at_frames(np.arange(0, min(m.n_frames, 1200), 8))


def _rest(layout) -> rt.TargetRest:
    names = [n for n, *_ in layout]
    parents = [names.index(p) if p else -1 for _, p, *_ in layout]
    mats = np.array([rigs.bone_matrix(h, t, r) for _, _, h, t, r in layout])
    return rt.TargetRest(names, parents, mats, np.array([t for *_, t, _ in layout]), np.ones(len(names), bool))


def _target_points(rest, names_of, heads):
    ix = {n: i for i, n in enumerate(rest.names)}
    return {k: heads[:, ix[v]] for k, v in names_of.items()}


MIXAMO_POINTS = {"spine": "Spine", "neck": "Neck"} | {
    side + k: f"{side}{v}"
    for side, _ in rigs.SIDES
    for k, v in (
        ("arm", "Arm"),
        ("forearm", "ForeArm"),
        ("hand", "Hand"),
        ("index", "HandIndex1"),
        ("middle", "HandMiddle1"),
        ("pinky", "HandPinky1"),
    )  # fmt: skip
}


@pytest.mark.parametrize("prefix", ["mixamorig:", "mixamorig1:", ""])
def test_mixamo_detection(prefix):
    rest = _rest(rigs.mixamo_layout(prefix))
    bmap = bm.check_detected(bm.detect_bone_map(rest.names, rest.parents), "Armature")
    want = {prefix + n: n for n in ("Hips", "Spine", "Neck", "Head", "LeftArm", "RightForeArm",
                                     "LeftHand", "RightUpLeg", "LeftLeg", "LeftFoot", "RightToeBase",
                                     "LeftHandIndex1", "RightHandPinky3")}  # fmt: skip
    assert {k: bmap.bones.get(k) for k in want} == want
    assert bmap.bones[prefix + "Spine1"] == "Spine2" and bmap.bones[prefix + "Spine2"] == "Spine3"
    assert prefix + "HeadTop_End" not in bmap.bones


def test_zeggs_names_map_to_themselves():
    sk = zeggs()
    bmap = bm.check_detected(bm.detect_bone_map(sk.names, sk.parents), "ZeroEGGS")
    core = [n for n in sk.names if not n.endswith(("End", "4"))]
    assert all(bmap.bones.get(n) == n for n in core), {n: bmap.bones.get(n) for n in core if bmap.bones.get(n) != n}


@pytest.mark.parametrize(
    "name,side,base",
    [("UpperArm_L", "L", "upperarm"), ("upperarm_l", "L", "upperarm"), ("Arm.L", "L", "arm"),
     ("LeftArm", "L", "arm"), ("mixamorig1:RightForeArm", "R", "forearm"), ("L_Thigh", "L", "thigh"),
     ("f_index.01.R", "R", "findex01"), ("Spine", "", "spine"), ("Leg", "", "leg"), ("hand_right", "R", "hand")],
)  # fmt: skip
def test_name_variants(name, side, base):
    assert bm.parse_name(name) == (side, base)


def test_variant_names_detected():
    names = ["pelvis", "spine_01", "spine_02", "neck_01", "head", "clavicle_l", "UpperArm_L", "lowerarm_l", "Hand_L",
             "clavicle_r", "upperarm_r", "LowerArm_R", "hand_r", "Thigh_L", "calf_l", "foot_l", "thigh_r", "calf_r",
             "foot_r"]  # fmt: skip
    par = {"spine_01": "pelvis", "spine_02": "spine_01", "neck_01": "spine_02", "head": "neck_01",
           "clavicle_l": "spine_02", "UpperArm_L": "clavicle_l", "lowerarm_l": "UpperArm_L", "Hand_L": "lowerarm_l",
           "clavicle_r": "spine_02", "upperarm_r": "clavicle_r", "LowerArm_R": "upperarm_r", "hand_r": "LowerArm_R",
           "Thigh_L": "pelvis", "calf_l": "Thigh_L", "foot_l": "calf_l", "thigh_r": "pelvis", "calf_r": "thigh_r",
           "foot_r": "calf_r"}  # fmt: skip
    bmap = bm.check_detected(bm.detect_bone_map(names, [names.index(par[n]) if n in par else -1 for n in names]), "UE")
    assert bmap.bones["pelvis"] == "Hips" and bmap.bones["UpperArm_L"] == "LeftArm"
    assert bmap.bones["LowerArm_R"] == "RightForeArm" and bmap.bones["calf_l"] == "LeftLeg"
    assert bmap.bones["spine_02"] == "Spine3" and bmap.bones["neck_01"] == "Neck"


def test_rig_without_arms_is_refused_naming_what_is_missing():
    layout = [b for b in rigs.mixamo_layout() if not any(k in b[0] for k in ("Arm", "Hand", "Shoulder"))]
    rest = _rest(layout)
    with pytest.raises(SkeletonError) as e:
        bm.check_detected(bm.detect_bone_map(rest.names, rest.parents), "Legs")
    msg = str(e.value)
    assert "'Legs' cannot be retargeted" in msg
    for part in ("upper arm.L", "forearm.R", "hand.L"):
        assert part in msg
    assert "thigh" not in msg


def test_bone_map_file_round_trip_and_errors(tmp_path):
    rest = _rest(rigs.mixamo_layout())
    bmap = bm.detect_bone_map(rest.names, rest.parents)
    path = tmp_path / "map.json"
    bm.save_bone_map(bmap, path)
    back = bm.load_bone_map(path)
    assert back.bones == bmap.bones
    bm.validate_bone_map(back, rest.names)
    bad = dict(bmap.bones, **{"mixamorig:Tail": "Spine", "Wing.L": "LeftArm"})
    path.write_text(json.dumps({"bones": bad}))
    with pytest.raises(SkeletonError, match="no bone\\(s\\) named 'mixamorig:Tail', 'Wing.L'"):
        bm.validate_bone_map(bm.load_bone_map(path), rest.names, "map.json")
    path.write_text(json.dumps({"bones": dict(bmap.bones, **{"mixamorig:Hips": "Pelvis"})}))
    with pytest.raises(SkeletonError, match="not ZeroEGGS joint\\(s\\): 'Pelvis'"):
        bm.validate_bone_map(bm.load_bone_map(path), rest.names)
    path.write_text('{"bones": {"a": ')
    with pytest.raises(bm.BoneMapError, match="not valid JSON"):
        bm.load_bone_map(path)
    with pytest.raises(bm.BoneMapError, match="not found"):
        bm.load_bone_map(tmp_path / "nope.json")
    only = {k: v for k, v in bmap.bones.items() if "Left" not in v}
    with pytest.raises(SkeletonError, match="LeftArm, LeftForeArm, LeftHand"):
        bm.validate_bone_map(bm.BoneMap(only), rest.names)


def _measure(rest, bmap, motion, points, root_motion=True):
    r = rt.Retargeter(rest, bmap)
    basis, loc = r.pose(motion, root_motion)
    heads = rigs.pose_fk(rest.rest, rest.parents, basis, loc, r.hips)
    _, wp = motion.world()
    src = rigs.arm_measures(rigs.source_points(wp, motion.skeleton.names))
    tgt = rigs.arm_measures(_target_points(rest, points, heads))
    return r, heads, rigs.compare(src, tgt, r.armature_to_gesture)


def _assert_close(err):
    for side, _ in rigs.SIDES:
        assert err[f"{side}_elbow_median"] <= 5.0 and err[f"{side}_elevation_median"] <= 5.0, err
        assert err[f"{side}_palm_max"] <= 30.0, err


@pytest.mark.parametrize("arm_down", [40.0, 0.0, 70.0])
def test_transfer_matches_source_angles_on_an_a_pose_rig(take, arm_down):
    """A-pose, T-pose and arms-down rests with random rolls: the same elbow / elevation / palm as the source."""
    rest = _rest(rigs.mixamo_layout("mixamorig:", arm_down, seed=int(arm_down)))
    bmap = bm.detect_bone_map(rest.names, rest.parents)
    points = {k: "mixamorig:" + v for k, v in MIXAMO_POINTS.items()}
    _, _, err = _measure(rest, bmap, take, points)
    _assert_close(err)
    assert max(err[f"{s}_{k}_max"] for s, _ in rigs.SIDES for k in ("elbow", "elevation")) < 2.0, err


def test_ignoring_the_rest_pose_would_fail(take):
    """The measure can fail: keying the source's local rotations as they are is far off on this rig."""
    rest = _rest(rigs.mixamo_layout())
    bmap = bm.detect_bone_map(rest.names, rest.parents)
    r = rt.Retargeter(rest, bmap)
    basis, loc = r.pose(take)
    naive = np.tile(np.array([1.0, 0, 0, 0]), basis.shape[:2] + (1,))
    for b, j in r.mapped.items():
        naive[:, b] = take.rotations[:, j]
    heads = rigs.pose_fk(rest.rest, rest.parents, naive, loc, r.hips)
    _, wp = take.world()
    src = rigs.arm_measures(rigs.source_points(wp, take.skeleton.names))
    tgt = rigs.arm_measures(_target_points(rest, {k: "mixamorig:" + v for k, v in MIXAMO_POINTS.items()}, heads))
    err = rigs.compare(src, tgt, r.armature_to_gesture)
    assert max(err[f"{s}_elevation_median"] for s, _ in rigs.SIDES) > 10.0


def test_hips_height_scaled_by_leg_length(take):
    rest = _rest(rigs.mixamo_layout())
    bmap = bm.detect_bone_map(rest.names, rest.parents)
    r, heads, _ = _measure(rest, bmap, take, {k: "mixamorig:" + v for k, v in MIXAMO_POINTS.items()})
    leg_t = 0.40 + np.hypot(0.02, 0.42)
    sk = take.skeleton
    leg_s = np.linalg.norm(sk.offsets[sk.index("LeftLeg")]) + np.linalg.norm(sk.offsets[sk.index("LeftFoot")])
    assert r.ratio == pytest.approx(leg_t / leg_s, rel=0.02)
    p = take.root_positions
    h = heads[:, r.hips]
    np.testing.assert_allclose(h[:, 2] - 0.92, r.ratio * (p[:, 1] - r.src_hips_height), atol=1e-9)
    # with root motion the travel is scaled; in place the hips stay over their rest spot
    travel = np.linalg.norm(h[:, :2] - h[:1, :2], axis=1)
    np.testing.assert_allclose(travel, r.ratio * np.linalg.norm((p - p[:1])[:, [0, 2]], axis=1), atol=1e-9)
    _, heads_in_place, _ = _measure(rest, bmap, take, {k: "mixamorig:" + v for k, v in MIXAMO_POINTS.items()}, False)
    np.testing.assert_allclose(heads_in_place[:, r.hips, :2], np.broadcast_to([0, 0.01], (take.n_frames, 2)),
                               atol=1e-9)  # fmt: skip


def test_y_up_centimetre_rig_under_a_root_bone(take):
    """FBX-like armature space (Y up, cm, facing +Z... here -Z) with a 'root' bone above the hips: same angles."""
    conv = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]) * 100.0  # Blender (x, y, z) m -> (x, z, -y) cm
    layout = [[n, p, conv @ h, conv @ t, r] for n, p, h, t, r in rigs.mixamo_layout("Root_")]
    layout[0][1] = "Root_root"
    layout.insert(0, ["Root_root", None, np.zeros(3), np.array([0.0, 20.0, 0.0]), 0.3])
    rest = _rest(layout)
    bmap = bm.check_detected(bm.detect_bone_map(rest.names, rest.parents), "FBX")
    assert "Root_root" not in bmap.bones and bmap.bones["Root_Hips"] == "Hips"
    r, heads, err = _measure(rest, bmap, take, {k: "Root_" + v for k, v in MIXAMO_POINTS.items()})
    _assert_close(err)
    assert r.ratio == pytest.approx(100 * (0.40 + np.hypot(0.02, 0.42)) / 78.7, rel=0.02)
    assert 0 in r.keyed  # the root above the hips is keyed at rest, so the hips move from a known frame


@pytest.mark.parametrize(
    "name,want",
    [("Bip01 L UpperArm", ("L", "upper_arm", 0)), ("DEF-upper_arm.L", ("L", "upper_arm", 0)),
     ("Character1_RightForeArm", ("R", "forearm", 0)), ("mixamorig1:LeftHandMiddle2", ("L", "finger:Middle", 2)),
     ("thumb.03.R", ("R", "finger:Thumb", 3)), ("Root_root", None), ("heel.02.L", None), ("lid.T.L", None)],
)  # fmt: skip
def test_prefixed_names(name, want):
    assert bm._known(name) == want


def test_thighs_under_a_pelvis_bone_beside_the_spine():
    """Hips -> Pelvis -> thighs and Hips -> Spine: the hips are the bone above both, the pelvis stays unmapped."""
    layout = [list(b) for b in rigs.mixamo_layout("")]
    layout.insert(1, ["Pelvis", "Hips", layout[0][2], layout[0][2] + np.array([0, 0, -0.05]), 0.0])
    for b in layout:
        if b[0] in ("LeftUpLeg", "RightUpLeg"):
            b[1] = "Pelvis"
    rest = _rest(layout)
    bmap = bm.check_detected(bm.detect_bone_map(rest.names, rest.parents), "Pelvis")
    assert bmap.bones["Hips"] == "Hips" and "Pelvis" not in bmap.bones and bmap.bones["Spine"] == "Spine"
