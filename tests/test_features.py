"""Pose features: layout, exact round trip, root/velocity scheme, facing, mirroring, stats, torch path."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from gesture_core import features as F
from gesture_core.bvh import read_bvh
from gesture_core.errors import SkeletonError
from gesture_core.motion import Motion
from gesture_core.rotations import (
    axis_angle_to_quat,
    matrix_to_6d,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_6d,
    quat_to_matrix,
    sixd_to_matrix,
)
from gesture_core.skeleton import Skeleton, zeggs, zeggs_mean_pose

J = 75
FPS = 60
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _yaw_q(yaw):
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, np.sin(yaw / 2), z], axis=-1)


def _mean_pose():
    return quat_normalize(zeggs_mean_pose())  # the stored pose is rounded to 6 decimals


def _standing(n=20, skel=None):
    skel = skel or zeggs()
    return Motion.from_root(skel, FPS, np.tile(skel.offsets[0], (n, 1)), np.tile(_mean_pose(), (n, 1, 1)))


def _wavy(n=300, seed=0, turn=True):
    """A mean-pose body with every joint swinging, walking and (optionally) turning the whole body."""
    skel = zeggs()
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None, None] / FPS
    swing = 0.3 * np.sin(t * rng.uniform(0.5, 3, (1, J, 3)) + rng.uniform(0, 6, (1, J, 3)))
    rot = quat_mul(np.tile(_mean_pose(), (n, 1, 1)), axis_angle_to_quat(swing))
    tt = t[:, 0, 0]
    if turn:
        rot[:, 0] = quat_mul(_yaw_q(1.5 * np.sin(0.7 * tt) + 0.8 * tt), rot[:, 0])
    root = np.stack([30 * np.sin(tt), 86 + 2 * np.sin(3 * tt), 20 * tt], axis=-1)
    return Motion.from_root(skel, FPS, root, rot)


def _world_pos(m):
    return m.world()[1]


# --- layout ----------------------------------------------------------------------------------------


def test_layout_matches_zeroeggs():
    assert F.feature_size(J) == 1131
    sl = F.feature_slices(J)
    got = {k: (s.start, s.stop) for k, s in sl.items()}
    assert got == {
        "root_vel": (0, 3),
        "root_angvel": (3, 6),
        "pos": (6, 231),
        "rot6d": (231, 681),
        "vel": (681, 906),
        "angvel": (906, 1131),
    }
    assert F.ROOT_JOINT == "Hips" and F.ZEGGS_ROOT_JOINT == "Spine2"


def test_shape_dtype_and_single_frame():
    f = F.motion_to_features(_wavy(50))
    assert f.shape == (50, 1131) and f.dtype == np.float32 and np.isfinite(f).all()
    one = F.motion_to_features(_wavy(1))
    assert one.shape == (1, 1131)
    sl = F.feature_slices(J)
    for k in ("root_vel", "root_angvel", "vel", "angvel"):
        assert np.all(one[:, sl[k]] == 0), k


# --- round trip ------------------------------------------------------------------------------------


def test_round_trip_world_positions_exact():
    m = _wavy(300)
    f = F.motion_to_features(m)
    pos, yaw = F.root_trajectory(m)
    back = F.features_to_motion(f, m.skeleton, fps=FPS, start_position=pos[0], start_yaw=yaw[0])
    assert back.n_frames == 300 and back.fps == FPS
    wr0, wp0 = m.world()
    wr1, wp1 = back.world()
    err = np.abs(wp1 - wp0).max()
    assert err < 1e-3, err
    assert np.abs(quat_to_matrix(wr1) - quat_to_matrix(wr0)).max() < 1e-5
    # the root is on the ground and follows the trajectory it was built from
    assert np.allclose(pos[:, 1], 0) and np.ptp(yaw) > 1.0


def test_swaying_on_planted_hips_leaves_the_hips_root_still():
    """A speaker who sways the spine over hips that stay put: rooted at the Hips every root velocity is exactly
    zero (noise in a generated root velocity integrates into drift of the whole body, planted feet included),
    rooted at ZeroEGGS's Spine2 the root follows the sway (facing the still Hips). Both round-trip exactly."""
    n = 240
    m = _standing(n)
    t = np.arange(n) / FPS
    for name, amp in (("Spine", 0.06), ("Spine1", 0.05), ("Spine2", 0.05)):
        sway = np.stack([0.5 * amp * np.sin(2.1 * t), amp * np.sin(1.3 * t + 1), amp * np.sin(1.7 * t)], -1)
        j = m.skeleton.index(name)
        m.rotations[:, j] = quat_mul(m.rotations[:, j], axis_angle_to_quat(sway))
    sl = F.feature_slices(J)
    hips, chest = F.motion_to_features(m), F.motion_to_features(m, F.ZEGGS_ROOT_JOINT)
    assert np.abs(hips[:, :6]).max() == 0.0
    assert np.abs(chest[:, sl["root_vel"]]).max() > 1.0 and np.abs(chest[:, sl["root_angvel"]]).max() == 0.0
    for root in (F.ROOT_JOINT, F.ZEGGS_ROOT_JOINT):
        pos, yaw = F.root_trajectory(m, root)
        back = F.features_to_motion(
            F.motion_to_features(m, root), m.skeleton, start_position=pos[0], start_yaw=yaw[0], root_joint=root
        )
        assert np.abs(_world_pos(back) - _world_pos(m)).max() < 1e-3, root


def test_reencoding_reproduces_features_from_any_start():
    m = _wavy(200, seed=3)
    f = F.motion_to_features(m)
    back = F.features_to_motion(f, m.skeleton, start_position=[50.0, 0.0, -20.0], start_yaw=2.0)
    assert np.abs(F.motion_to_features(back) - f).max() < 2e-3


def test_features_invariant_to_global_yaw_and_translation():
    m = _wavy(120, seed=5)
    turned = F.rotate_about_vertical(m, 2.5, pivot=[100.0, 0.0, 40.0])
    a, b = F.motion_to_features(m), F.motion_to_features(turned)
    assert np.abs(a - b).max() < 2e-3


def test_backward_difference_scheme():
    skel = zeggs()
    n = 60
    t = np.arange(n) / FPS
    rot = np.tile(_mean_pose(), (n, 1, 1))
    base_yaw = F.root_trajectory(_standing(2))[1][0]
    rot[:, 0] = quat_mul(_yaw_q(-base_yaw + 0.6 * t), rot[:, 0])  # turning at 0.6 rad/s
    # walk 30 cm/s towards world +X, whatever the facing
    root = np.stack([30 * t, np.full(n, 86.0), np.zeros(n)], axis=-1)
    m = Motion.from_root(skel, FPS, root, rot)
    f = F.motion_to_features(m).astype(np.float64)
    sl = F.feature_slices(J)
    pos, yaw = F.root_trajectory(m)
    # interior frames: the smoothing of a constant turn rate is exact away from the clip edges
    assert np.allclose(np.diff(yaw)[15:-15] * FPS, 0.6, atol=1e-6)
    assert np.allclose(f[1:, sl["root_angvel"]][:, 1], np.diff(yaw) * FPS, atol=1e-5)
    assert np.allclose(f[:, [3, 5]], 0)
    speed = np.linalg.norm(f[:, sl["root_vel"]], axis=1)
    assert np.allclose(speed[1:], np.linalg.norm(np.diff(pos, axis=0), axis=1) * FPS, atol=1e-3)
    # frame 0 repeats frame 1
    assert np.array_equal(f[0, :6], f[1, :6])
    assert np.array_equal(f[0, sl["angvel"]], f[1, sl["angvel"]])
    # constant local rotations of non-root joints -> zero local angular velocity
    assert np.abs(f[:, sl["angvel"]].reshape(n, J, 3)[:, 1:]).max() < 1e-6


def test_zeroeggs_mode_conventions():
    """Spine2 selects ZeroEGGS's scheme: Spine2 on the ground facing the Hips' forward, unsmoothed; root velocity
    in the previous frame's root; frame 0 of every velocity v1 - (v3 - v2); short clips repeat v1."""
    n = 60
    t = np.arange(n) / FPS
    rot = np.tile(_mean_pose(), (n, 1, 1))
    rot[:, 0] = quat_mul(_yaw_q(0.6 * t + 0.9 * t**2), rot[:, 0])  # an accelerating turn of the Hips
    m = Motion.from_root(zeggs(), FPS, np.stack([30 * t, 86 + np.sin(t), 0 * t], -1), rot)
    r = F.ZEGGS_ROOT_JOINT
    f = F.motion_to_features(m, r).astype(np.float64)
    sl = F.feature_slices(J)
    pos, yaw = F.root_trajectory(m, r)
    assert np.allclose(pos, _world_pos(m)[:, m.skeleton.index("Spine2")] * [1, 0, 1])
    assert np.allclose(np.diff(yaw) * FPS, 0.6 + 0.9 * (t[1:] + t[:-1]), atol=1e-8)  # up to the clip's ends
    world_vel = np.diff(pos, axis=0) * FPS
    assert np.allclose(f[1:, sl["root_vel"]], quat_rotate(_yaw_q(-yaw[:-1]), world_vel), atol=1e-4)
    assert np.allclose(f[1:, sl["root_angvel"]][:, 1], np.diff(yaw) * FPS, atol=1e-5)
    w0 = world_vel[0] - (world_vel[2] - world_vel[1])  # world velocities of frames 1..3 extrapolated to frame 0
    assert np.allclose(f[0, sl["root_vel"]], quat_rotate(_yaw_q(-yaw[0]), w0), atol=1e-4)
    for k in ("root_angvel", "vel", "angvel"):
        assert np.allclose(f[0, sl[k]], f[1, sl[k]] - (f[3, sl[k]] - f[2, sl[k]]), atol=1e-4), k
    for k in (2, 3):
        g = F.motion_to_features(m.slice(0, k), r)
        assert np.array_equal(g[0, :6], g[1, :6]) and np.array_equal(g[0, sl["angvel"]], g[1, sl["angvel"]])
    assert np.all(F.motion_to_features(m.slice(0, 1), r)[:, sl["vel"]] == 0)


def test_zeroeggs_mode_round_trip():
    """features_to_motion(root_joint=Spine2) integrates each step in the previous frame's root: the round trip is
    as exact as the Hips one, from the true start or any other; the torch path agrees; the Hips rule would drift."""
    m = _wavy(300, seed=3)
    r = F.ZEGGS_ROOT_JOINT
    f = F.motion_to_features(m, r)
    pos, yaw = F.root_trajectory(m, r)
    back = F.features_to_motion(f, m.skeleton, start_position=pos[0], start_yaw=yaw[0], root_joint=r)
    assert np.abs(_world_pos(back) - _world_pos(m)).max() < 1e-3
    assert np.abs(F.motion_to_features(back, r) - f).max() < 2e-3
    moved = F.features_to_motion(f, m.skeleton, start_position=[50.0, 0.0, -20.0], start_yaw=2.0, root_joint=r)
    assert np.abs(F.motion_to_features(moved, r) - f).max() < 2e-3
    hips_rule = F.features_to_motion(f, m.skeleton, start_position=pos[0], start_yaw=yaw[0])
    assert np.abs(_world_pos(hips_rule) - _world_pos(m)).max() > 0.1
    out = F.features_to_world_torch(torch.from_numpy(f)[None].double(), m.skeleton, root_joint=r)
    assert (
        np.abs(out["positions"][0].numpy() - _world_pos(F.features_to_motion(f, m.skeleton, root_joint=r))).max() < 1e-6
    )


def test_translation_channels_are_animated_and_differentiated():
    base = zeggs()
    chans = list(base.channels)
    spine = base.index("Spine")
    chans[spine] = ("Xposition", "Yposition", "Zposition") + chans[spine]
    skel = Skeleton(base.names, base.parents, base.offsets, channels=chans)
    n = 30
    m = _standing(n, skel)
    m.positions[:, spine] += np.stack([np.zeros(n), 2.0 * np.arange(n) / FPS, np.zeros(n)], -1)  # 2 cm/s up
    f = F.motion_to_features(m)
    vel = f[:, F.feature_slices(J)["vel"]].reshape(n, J, 3)
    assert np.allclose(vel[:, spine], [0, 2, 0], atol=1e-4)
    pos, yaw = F.root_trajectory(m)
    back = F.features_to_motion(f, skel, start_position=pos[0], start_yaw=yaw[0])
    assert np.allclose(back.positions[:, spine], m.positions[:, spine], atol=1e-4)
    assert np.abs(_world_pos(back) - _world_pos(m)).max() < 1e-3


# --- facing ----------------------------------------------------------------------------------------


def test_normalize_facing_undoes_a_known_yaw():
    m = _wavy(240, seed=1, turn=False)
    f0 = F.sequence_facing(m)
    turned = F.rotate_about_vertical(m, 1.1)
    assert np.isclose(F.sequence_facing(turned), f0 + 1.1, atol=1e-9)
    out = F.normalize_facing(turned)
    assert abs(F.sequence_facing(out)) < 1e-9
    # same result as normalising the unturned motion (both pivot on the same first root position)
    assert np.abs(_world_pos(out) - _world_pos(F.normalize_facing(m))).max() < 1e-6
    # the pivot (first root position on the ground) stays put
    assert np.allclose(out.positions[0, 0, [0, 2]], turned.positions[0, 0, [0, 2]])


def test_facing_median_ignores_a_short_look_away():
    n = 300
    m = _standing(n)
    f0 = F.sequence_facing(m)
    neck = m.skeleton.index("Neck")
    m.rotations[100:160, neck] = quat_mul(_yaw_q(np.pi / 2), m.rotations[100:160, neck])  # 20 % of the clip
    assert abs(F.sequence_facing(m) - f0) < 1e-9
    out = F.normalize_facing(F.rotate_about_vertical(m, -2.0))
    assert abs(F.sequence_facing(out)) < 1e-9


def test_facing_needs_a_head():
    skel = Skeleton(["Hips", "Spine2"], [-1, 0], [[0, 90, 0], [0, 20, 0]])
    m = Motion.from_root(skel, FPS, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 2, 1)))
    with pytest.raises(SkeletonError, match="Head"):
        F.normalize_facing(m)


# --- mirroring -------------------------------------------------------------------------------------


def test_mirror_twice_is_identity_exactly():
    m = _wavy(60, seed=2)
    mm = F.mirror(F.mirror(m))
    assert np.array_equal(mm.positions, m.positions) and np.array_equal(mm.rotations, m.rotations)


def test_mirror_reflects_world_positions_with_permutation():
    m = _wavy(60, seed=4)
    perm = m.skeleton.mirror_map()
    assert not np.array_equal(perm, np.arange(J))
    wr, wp = m.world()
    wr_m, wp_m = F.mirror(m).world()
    refl = np.diag([-1.0, 1.0, 1.0])
    assert np.abs(wp_m - wp[:, perm] * [-1, 1, 1]).max() < 1e-9
    assert np.abs(quat_to_matrix(wr_m) - refl @ quat_to_matrix(wr[:, perm]) @ refl).max() < 1e-9
    # left hand becomes right hand
    lh, rh = m.skeleton.index("LeftHand"), m.skeleton.index("RightHand")
    assert np.allclose(wp_m[:, rh], wp[:, lh] * [-1, 1, 1])


def test_mirror_rejects_unpaired_hierarchy():
    skel = Skeleton(["Hips", "LeftA", "RightA"], [-1, 0, 1], np.ones((3, 3)))
    m = Motion.from_root(skel, FPS, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 3, 1)))
    with pytest.raises(SkeletonError, match="mirror"):
        F.mirror(m)


# --- stats -----------------------------------------------------------------------------------------


def test_stats_compute_normalize_roundtrip(rng, tmp_path):
    arrays = [rng.normal(3.0, 2.0, (n, 7)) for n in (5, 40, 1, 13)]
    for a in arrays:
        a[:, 4] = 1.5  # a constant dimension gets the eps floor
    st = F.FeatureStats.compute(arrays, eps=1e-3)
    allx = np.concatenate(arrays)
    assert np.allclose(st.mean, allx.mean(0), atol=1e-5)
    std = allx.std(0)
    std[4] = 1e-3
    assert np.allclose(st.std, std, rtol=1e-5)
    assert st.mean.dtype == np.float32 and st.dim == 7

    x = allx.astype(np.float32)
    z = st.normalize(x)
    assert isinstance(z, np.ndarray) and z.dtype == np.float32
    assert np.allclose(st.denormalize(z), x, atol=1e-5)
    zt = st.normalize(torch.from_numpy(x))
    assert isinstance(zt, torch.Tensor) and zt.dtype == torch.float32
    assert np.allclose(zt.numpy(), z, atol=1e-6)
    assert torch.allclose(st.denormalize(zt), torch.from_numpy(x), atol=1e-5)

    from safetensors.numpy import load_file, save_file

    save_file(st.to_arrays(), str(tmp_path / "stats.safetensors"))
    st2 = F.FeatureStats.from_arrays(load_file(str(tmp_path / "stats.safetensors")))
    assert np.array_equal(st2.mean, st.mean) and np.array_equal(st2.std, st.std)


def test_stats_errors():
    with pytest.raises(ValueError, match="dims"):
        F.FeatureStats.compute([np.zeros((3, 4)), np.zeros((3, 5))])
    with pytest.raises(ValueError, match="no frames"):
        F.FeatureStats.compute([])
    st = F.FeatureStats(np.zeros(4), np.ones(4))
    with pytest.raises(ValueError, match="5 values.*4"):
        st.normalize(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="std"):
        F.FeatureStats.from_arrays({"mean": np.zeros(4)})


# --- torch path ------------------------------------------------------------------------------------


def test_torch_world_matches_numpy_fk():
    m = _wavy(90, seed=6)
    f = F.motion_to_features(m)
    skel = m.skeleton
    ref = F.features_to_motion(f, skel)  # zero start, yaw 0: the torch path's frame
    wr, wp = ref.world()
    feats = torch.from_numpy(np.stack([f, f[::-1].copy()])).double()
    out = F.features_to_world_torch(feats, skel)
    assert out["positions"].shape == (2, 90, J, 3) and out["facing"].shape == (2, 90, 3)
    assert np.abs(out["positions"][0].numpy() - wp).max() < 1e-6
    assert np.abs(out["rot6d"][0].numpy() - quat_to_6d(wr)).max() < 1e-6
    root_yaw = np.cumsum(np.r_[0.0, f[1:, 4].astype(np.float64) / FPS])
    assert np.allclose(out["facing"][0].numpy(), np.stack([np.sin(root_yaw), 0 * root_yaw, np.cos(root_yaw)], -1))
    # float32 agrees too
    out32 = F.features_to_world_torch(torch.from_numpy(f)[None], skel)
    assert np.abs(out32["positions"][0].numpy() - wp).max() < 1e-2


def test_torch_world_is_differentiable():
    f = torch.from_numpy(F.motion_to_features(_wavy(20, seed=7))).double()[None].requires_grad_(True)
    out = F.features_to_world_torch(f, zeggs())
    (out["positions"].sum() + out["facing"][..., 0].sum()).backward()
    g = f.grad[0]
    sl = F.feature_slices(J)
    assert torch.isfinite(g).all()
    for k in ("root_vel", "root_angvel", "pos", "rot6d"):
        assert g[:, sl[k]].abs().sum() > 0, k


# --- errors ----------------------------------------------------------------------------------------


def test_wrong_width_or_skeleton_is_named():
    f = F.motion_to_features(_wavy(5))
    with pytest.raises(ValueError, match=r"1130 values.*1131"):
        F.features_to_motion(f[:, :-1], zeggs())
    small = Skeleton(["Hips", "Spine2"], [-1, 0], [[0, 90, 0], [0, 20, 0]])
    with pytest.raises(ValueError, match=r"1131 values.*2-joint.*36"):
        F.features_to_motion(f, small)
    with pytest.raises(ValueError, match=r"1131 values.*36"):
        F.features_to_world_torch(torch.from_numpy(f)[None], small)
    with pytest.raises(ValueError, match="frames"):
        F.features_to_motion(f[0], zeggs())
    no_root = Skeleton(["Hips", "Spine"], [-1, 0], [[0, 90, 0], [0, 20, 0]])
    m = Motion.from_root(no_root, FPS, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 2, 1)))
    with pytest.raises(SkeletonError, match="Spine2"):
        F.motion_to_features(m, F.ZEGGS_ROOT_JOINT)


# --- consistency with the real dataset's statistics ------------------------------------------------


def test_mean_pose_features_match_zeroeggs_stats(zeggs_dir):
    stats = np.load(zeggs_dir / "stats.npz")
    mean = stats["anim_input_mean"][:1131].astype(np.float64)
    assert np.allclose(stats["anim_output_mean"], mean, atol=1e-5)
    f = F.motion_to_features(_standing(30), F.ZEGGS_ROOT_JOINT)[15].astype(np.float64)
    sl = F.feature_slices(J)
    pos, mpos = f[sl["pos"]].reshape(J, 3), mean[sl["pos"]].reshape(J, 3)
    assert np.abs(pos[1:] - mpos[1:]).max() < 1e-2
    # Hips relative to the ground-projected Spine2 root: the dataset mean is (0.005, 86.37, 5.57)
    assert np.abs(pos[0] - mpos[0]).max() < 0.2
    rot = f[sl["rot6d"]].reshape(J, 6)
    mrot = matrix_to_6d(sixd_to_matrix(mean[sl["rot6d"]].reshape(J, 6)))
    assert np.abs(rot[1:] - mrot[1:]).max() < 1e-4
    assert np.abs(rot[0] - mrot[0]).max() < 1e-2  # Hips: relative to the root's facing
    # standing still: every velocity is zero; dataset means are near zero too
    for k in ("root_vel", "root_angvel", "vel", "angvel"):
        assert np.abs(f[sl[k]]).max() < 1e-6
        assert np.abs(mean[sl[k]]).max() < 1.1  # root forward drift ~1 cm/s is the largest
    # joints that never translate have zero local-velocity std in the dataset, as in our scheme
    std_vel = stats["anim_output_std"][sl["vel"]].reshape(J, 3)
    assert np.all(std_vel[1:] < 1e-6) and np.all(std_vel[0] > 1.0)


@pytest.mark.parametrize("clip", ["style_happy", "style_oration", "style_sad"])
def test_zeroeggs_mode_reproduces_zeroeggs_preprocessing(zeggs_dir, clip):
    """Spine2 features equal ZeroEGGS's own preprocess_animation output (reference_features/README.md), per group
    within 1e-4 of its scale in ZeroEGGS's stats.npz (largest per-dimension std: what normalisation divides by). Not
    the clips' own spread: they are near-still and ZeroEGGS's float32 rotations leave ~2e-4 cm/s noise in velocities."""
    npz = zeggs_dir / "reference_features" / "zeggs_preprocess_examples.npz"
    if not npz.is_file():
        pytest.skip(f"{npz} is absent")
    ref = np.load(npz)
    path = EXAMPLES / f"{clip}.bvh"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == str(ref[f"{clip}_sha256"]), (
        f"{path} is not the file the reference read"
    )
    want = ref[clip].astype(np.float64)
    got = F.motion_to_features(read_bvh(path), F.ZEGGS_ROOT_JOINT).astype(np.float64)
    assert got.shape == want.shape
    std = np.load(zeggs_dir / "stats.npz")["anim_output_std"].astype(np.float64)
    res = {k: (np.abs(got[:, s] - want[:, s]).max(), std[s].max()) for k, s in F.feature_slices(J).items()}
    msg = "; ".join(f"{k} {d:.2g} ({d / sc:.1e} x {sc:.3g})" for k, (d, sc) in res.items())
    assert all(d < 1e-4 * sc for d, sc in res.values()), msg
