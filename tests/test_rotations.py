"""Property tests for gesture_core.rotations: every round trip, NumPy/torch agreement, FK vs a naive reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gesture_core import rotations as R
from gesture_core.skeleton import zeggs

FAST = settings(max_examples=50, deadline=None)
finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def quats(draw, n=8):
    """Random unit quaternions; the first few rows may be exact special ones (identity, 180-degree turns)."""
    raw = draw(arrays(np.float64, (n, 4), elements=finite))
    special = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0]], dtype=np.float64)
    raw = np.where(np.linalg.norm(raw, axis=-1, keepdims=True) < 1e-3, special[:1], raw)
    q = raw / np.linalg.norm(raw, axis=-1, keepdims=True)
    for i in range(draw(st.integers(0, 3))):
        q[i] = special[draw(st.integers(0, 4))]
    return q


def same_rotation(a, b, tol=1e-9):
    """q and -q are the same rotation."""
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    assert np.all(np.abs(d - 1) < tol), np.max(np.abs(d - 1))


def naive_matrix(q):
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def axis_matrix(axis, a):
    c, s = math.cos(a), math.sin(a)
    i = "XYZ".index(axis)
    j, k = [(1, 2), (2, 0), (0, 1)][i]
    m = np.eye(3)
    m[j, j] = m[k, k] = c
    m[j, k], m[k, j] = -s, s
    return m


@FAST
@given(quats())
def test_quat_matrix_round_trip(q):
    m = R.quat_to_matrix(q)
    np.testing.assert_allclose(m, np.stack([naive_matrix(x) for x in q]), atol=1e-12)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    back = R.matrix_to_quat(m)
    assert np.all(back[..., 0] >= 0)
    same_rotation(back, q, 1e-12)


@FAST
@given(quats())
def test_quat_6d_round_trip(q):
    d6 = R.quat_to_6d(q)
    m = R.quat_to_matrix(q)
    np.testing.assert_allclose(d6[..., :3], m[..., :, 0], atol=1e-15)
    np.testing.assert_allclose(d6[..., 3:], m[..., :, 1], atol=1e-15)
    same_rotation(R.sixd_to_quat(d6), q, 1e-12)
    np.testing.assert_allclose(R.sixd_to_matrix(d6), m, atol=1e-12)


@FAST
@given(arrays(np.float64, (6, 6), elements=st.floats(-3, 3)))
def test_sixd_gram_schmidt_gives_rotation(d6):
    a, b = d6[:, :3], d6[:, 3:]
    ok = (np.linalg.norm(a, axis=-1) > 1e-2) & (
        np.linalg.norm(np.cross(a, b), axis=-1) > 1e-2 * np.linalg.norm(a, axis=-1)
    )
    m = R.sixd_to_matrix(d6[ok])
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-10)
    # the first column keeps the direction of a
    an = a[ok] / np.linalg.norm(a[ok], axis=-1, keepdims=True)
    np.testing.assert_allclose(m[..., :, 0], an, atol=1e-10)


def test_6d_identity_layout():
    np.testing.assert_array_equal(R.quat_to_6d(R.quat_identity()), [1, 0, 0, 0, 1, 0])


@FAST
@pytest.mark.parametrize("order", R.EULER_ORDERS)
@given(q=quats())
def test_quat_euler_round_trip(order, q):
    e = R.quat_to_euler(q, order)
    assert np.all(np.abs(e[..., 1]) <= math.pi / 2 + 1e-12)
    same_rotation(R.euler_to_quat(e, order), q, 1e-9)
    ed = R.quat_to_euler(q, order, degrees=True)
    np.testing.assert_allclose(ed, np.degrees(e), atol=1e-9)
    same_rotation(R.euler_to_quat(ed, order, degrees=True), q, 1e-9)


@FAST
@pytest.mark.parametrize("order", R.EULER_ORDERS)
@given(e=arrays(np.float64, (3,), elements=st.floats(-math.pi, math.pi)))
def test_euler_is_intrinsic_channel_order(order, e):
    """ "ZYX" means R = Rz @ Ry @ Rx, as BVH lists Zrotation Yrotation Xrotation."""
    want = axis_matrix(order[0], e[0]) @ axis_matrix(order[1], e[1]) @ axis_matrix(order[2], e[2])
    np.testing.assert_allclose(R.quat_to_matrix(R.euler_to_quat(e, order)), want, atol=1e-12)


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_euler_gimbal_lock_still_round_trips(order):
    for mid in (90.0, -90.0):
        e = np.array([[30.0, mid, -50.0], [0.0, mid, 0.0], [170.0, mid, 20.0]])
        q = R.euler_to_quat(e, order, degrees=True)
        back = R.quat_to_euler(q, order, degrees=True)
        np.testing.assert_allclose(back[:, 1], mid, atol=1e-5)
        same_rotation(R.euler_to_quat(back, order, degrees=True), q, 1e-9)


def test_euler_rejects_unknown_order():
    with pytest.raises(ValueError, match="Euler order"):
        R.euler_to_quat(np.zeros(3), "XYX")


@FAST
@given(quats())
def test_quat_axis_angle_round_trip(q):
    aa = R.quat_to_axis_angle(q)
    assert np.all(np.linalg.norm(aa, axis=-1) <= math.pi + 1e-9)
    same_rotation(R.axis_angle_to_quat(aa), q, 1e-9)


def test_axis_angle_small_angles():
    aa = np.array([[1e-12, 0, 0], [0, 0, 0], [0, 3e-9, 0], [1e-4, -2e-4, 3e-4]])
    q = R.axis_angle_to_quat(aa)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-15)
    np.testing.assert_allclose(R.quat_to_axis_angle(q), aa, atol=1e-15, rtol=1e-9)
    # torch gradients stay finite at exactly zero
    t = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R.quat_to_axis_angle(R.axis_angle_to_quat(t)).sum().backward()
    assert torch.isfinite(t.grad).all()


@FAST
@given(quats(), quats(), arrays(np.float64, (3,), elements=st.floats(-5, 5)))
def test_quat_mul_rotate_inverse(a, b, v):
    ma, mb = R.quat_to_matrix(a), R.quat_to_matrix(b)
    np.testing.assert_allclose(R.quat_to_matrix(R.quat_mul(a, b)), ma @ mb, atol=1e-12)
    np.testing.assert_allclose(R.quat_rotate(a, v), ma @ v, atol=1e-11)
    np.testing.assert_allclose(R.quat_mul(a, R.quat_inv(a)), R.quat_identity(len(a)), atol=1e-12)
    np.testing.assert_allclose(R.quat_inv(a * 2.0), R.quat_conj(a) / 2.0, atol=1e-12)
    np.testing.assert_allclose(R.quat_normalize(a * 3.0), a, atol=1e-14)
    assert np.all(R.quat_canonical(-a)[..., 0] >= 0)
    same_rotation(R.quat_canonical(-a), a, 1e-14)


@FAST
@given(quats(), quats(), st.floats(0, 1))
def test_slerp(a, b, t):
    out = R.quat_slerp(a, b, t)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1, atol=1e-12)
    same_rotation(R.quat_slerp(a, b, 0.0), a, 1e-9)
    same_rotation(R.quat_slerp(a, b, 1.0), b, 1e-9)
    # constant angular speed along the short arc: angle(a, out) = t * angle(a, b)
    d_ab = np.clip(np.abs(np.sum(a * b, -1)), 0, 1)
    d_ao = np.clip(np.abs(np.sum(a * out, -1)), 0, 1)
    far = d_ab < 0.999
    np.testing.assert_allclose(np.arccos(d_ao[far]), t * np.arccos(d_ab[far]), atol=1e-7)
    # short path: -b gives the same rotations (except exactly 180 degrees apart, where both arcs tie)
    tie = np.abs(np.sum(a * b, -1)) < 1e-6
    same_rotation(R.quat_slerp(a, -b, t)[~tie], out[~tie], 1e-9)


def test_slerp_near_equal_and_broadcast_t():
    a = R.euler_to_quat(np.array([0.3, 0.2, 0.1]))
    b = R.euler_to_quat(np.array([0.3, 0.2, 0.1 + 1e-9]))
    out = R.quat_slerp(a, b, np.array([0.0, 0.5, 1.0]))
    assert out.shape == (3, 4) and np.all(np.isfinite(out))
    same_rotation(out, np.broadcast_to(a, (3, 4)), 1e-12)


@FAST
@given(arrays(np.float64, (6, 3), elements=st.floats(-2, 2)), arrays(np.float64, (6, 3), elements=st.floats(-2, 2)))
def test_quat_between(u, v):
    ok = (np.linalg.norm(u, axis=-1) > 1e-3) & (np.linalg.norm(v, axis=-1) > 1e-3)
    u, v = u[ok], v[ok]
    u = np.concatenate([u, [[1, 0, 0], [0, 2, 0]]])
    v = np.concatenate([v, [[-3, 0, 0], [0, -1, 0]]])  # exactly opposite directions
    q = R.quat_between(u, v)
    un = u / np.linalg.norm(u, axis=-1, keepdims=True)
    vn = v / np.linalg.norm(v, axis=-1, keepdims=True)
    np.testing.assert_allclose(R.quat_rotate(q, un), vn, atol=1e-7)


def test_unroll_sign_continuity():
    rng = np.random.default_rng(3)
    e = np.cumsum(rng.normal(scale=0.05, size=(200, 4, 3)), axis=0)
    q = R.euler_to_quat(e)
    flipped = q * rng.choice([-1.0, 1.0], size=(200, 4, 1))
    out = R.quat_unroll(flipped, axis=0)
    same_rotation(out, q, 1e-12)
    assert np.all(np.sum(out[1:] * out[:-1], -1) > 0)
    tout = R.quat_unroll(torch.tensor(flipped), axis=0).numpy()
    np.testing.assert_allclose(tout, out)


def test_identity_types():
    q = R.quat_identity((2, 3))
    assert q.shape == (2, 3, 4) and q.dtype == np.float64
    t = R.quat_identity(5, like=torch.zeros(1, dtype=torch.float32))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.shape == (5, 4)
    assert R.quat_identity(2, like=np.zeros(1, np.float32)).dtype == np.float32


FUNCS_Q = [
    "quat_conj",
    "quat_inv",
    "quat_normalize",
    "quat_to_matrix",
    "quat_to_6d",
    "quat_to_axis_angle",
    "quat_canonical",
]


@FAST
@given(quats())
def test_torch_matches_numpy(q):
    t = torch.tensor(q)
    for name in FUNCS_Q:
        out = getattr(R, name)(t)
        assert isinstance(out, torch.Tensor) and out.dtype == torch.float64, name
        np.testing.assert_allclose(out.numpy(), getattr(R, name)(q), atol=1e-12, err_msg=name)
    for order in R.EULER_ORDERS:
        np.testing.assert_allclose(R.quat_to_euler(t, order).numpy(), R.quat_to_euler(q, order), atol=1e-9)
        e = R.quat_to_euler(q, order)
        np.testing.assert_allclose(
            R.euler_to_quat(torch.tensor(e), order).numpy(), R.euler_to_quat(e, order), atol=1e-12
        )
    m = R.quat_to_matrix(q)
    # w ~ 0 may land on either sign in the two backends: compare as rotations
    same_rotation(R.matrix_to_quat(torch.tensor(m)).numpy(), R.matrix_to_quat(m), 1e-12)
    d6 = R.quat_to_6d(q)
    np.testing.assert_allclose(R.sixd_to_matrix(torch.tensor(d6)).numpy(), R.sixd_to_matrix(d6), atol=1e-12)
    same_rotation(R.sixd_to_quat(torch.tensor(d6)).numpy(), R.sixd_to_quat(d6), 1e-12)
    aa = R.quat_to_axis_angle(q)
    np.testing.assert_allclose(R.axis_angle_to_quat(torch.tensor(aa)).numpy(), R.axis_angle_to_quat(aa), atol=1e-12)
    q2 = q[::-1].copy()
    np.testing.assert_allclose(R.quat_mul(t, torch.tensor(q2)).numpy(), R.quat_mul(q, q2), atol=1e-12)
    np.testing.assert_allclose(R.quat_slerp(t, torch.tensor(q2), 0.3).numpy(), R.quat_slerp(q, q2, 0.3), atol=1e-12)
    v = np.arange(3.0)
    np.testing.assert_allclose(R.quat_rotate(t, torch.tensor(v)).numpy(), R.quat_rotate(q, v), atol=1e-12)
    np.testing.assert_allclose(
        R.quat_between(torch.tensor(v + 1), torch.tensor(q[:, 1:])).numpy(), R.quat_between(v + 1, q[:, 1:]), atol=1e-12
    )


def test_torch_keeps_dtype_and_is_differentiable():
    q = torch.randn(4, 7, 4, dtype=torch.float32)
    q = (q / q.norm(dim=-1, keepdim=True)).requires_grad_(True)
    d6 = R.quat_to_6d(q)
    assert d6.dtype == torch.float32 and d6.shape == (4, 7, 6)
    back = R.sixd_to_quat(d6)
    euler = R.quat_to_euler(back, "YXZ")
    loss = d6.square().sum() + back.sum() + euler.sum() + R.quat_to_axis_angle(q).sum()
    loss.backward()
    assert q.grad is not None and torch.isfinite(q.grad).all()
    # torch.autograd.gradcheck on the matrix -> quaternion path (float64)
    m = R.quat_to_matrix(torch.nn.functional.normalize(torch.randn(5, 4, dtype=torch.float64), dim=-1))
    m = m.detach().requires_grad_(True)
    assert torch.autograd.gradcheck(R.matrix_to_quat, (m,), eps=1e-6, atol=1e-5)


def test_float64_numpy_stays_float64_and_float32_stays_float32():
    q = R.quat_normalize(np.random.default_rng(0).normal(size=(3, 4)))
    assert R.quat_to_matrix(q).dtype == np.float64
    assert R.quat_to_6d(q.astype(np.float32)).dtype == np.float32
    assert R.quat_to_matrix([1, 0, 0, 0]).dtype == np.float64  # ints/lists become float64


def naive_fk(rot, pos, parents):
    """Per-frame, per-joint reference with 4x4 homogeneous matrices."""
    f, j = rot.shape[:2]
    out = np.zeros((f, j, 3))
    for fi in range(f):
        world = []
        for ji in range(j):
            local = np.eye(4)
            local[:3, :3] = naive_matrix(rot[fi, ji])
            local[:3, 3] = pos[fi, ji]
            world.append(local if parents[ji] < 0 else world[parents[ji]] @ local)
            out[fi, ji] = world[-1][:3, 3]
    return out


@FAST
@given(st.integers(0, 2**31 - 1))
def test_forward_kinematics_matches_naive(seed):
    rng = np.random.default_rng(seed)
    skel = zeggs()
    f = 3
    rot = R.quat_normalize(rng.normal(size=(f, skel.n_joints, 4)))
    pos = np.broadcast_to(skel.offsets, (f, skel.n_joints, 3)).copy()
    pos[:, 0] = rng.normal(scale=50, size=(f, 3))
    wr, wp = R.forward_kinematics(rot, pos, skel.parents)
    np.testing.assert_allclose(wp, naive_fk(rot, pos, skel.parents), atol=1e-9)
    # world rotation of a child = parent world * local
    for j in range(1, skel.n_joints):
        p = skel.parents[j]
        same_rotation(wr[:, j], R.quat_mul(wr[:, p], rot[:, j]), 1e-12)
    twr, twp = R.forward_kinematics(torch.tensor(rot), torch.tensor(pos), skel.parents)
    np.testing.assert_allclose(twp.numpy(), wp, atol=1e-9)
    np.testing.assert_allclose(twr.numpy(), wr, atol=1e-12)


def test_forward_kinematics_batch_dims_and_grad():
    skel = zeggs()
    rot = torch.nn.functional.normalize(torch.randn(2, 5, skel.n_joints, 4), dim=-1).requires_grad_(True)
    pos = torch.tensor(np.broadcast_to(skel.offsets, (2, 5, skel.n_joints, 3)).copy(), dtype=torch.float32)
    wr, wp = R.forward_kinematics(rot, pos, skel.parents)
    assert wp.shape == (2, 5, skel.n_joints, 3) and wr.shape == (2, 5, skel.n_joints, 4)
    wp.sum().backward()
    assert torch.isfinite(rot.grad).all()
    with pytest.raises(ValueError, match="parent"):
        R.forward_kinematics(np.tile(R.quat_identity(), (2, 1)), np.zeros((2, 3)), [-1, 1])
