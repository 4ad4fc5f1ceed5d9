"""Rotation maths shared by NumPy and torch code: one set of names, dispatching on the input type.

Quaternions are (w, x, y, z), Hamilton product, rotating v as q v q*. The last axis is the component
axis; any leading batch dims broadcast. NumPy float64 stays float64; torch keeps dtype and device and
stays differentiable (no in-place writes). torch is only touched when a tensor comes in, so BVH and
other NumPy-only callers never pay for importing it.
"""

from __future__ import annotations

import math
import sys

import numpy as np

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
_AXIS = {"X": 0, "Y": 1, "Z": 2}
_SMALL = 1e-8  # below this |sin(angle/2)| or angle, use series expansions instead of dividing


def _torch():
    return sys.modules.get("torch")


def _is_torch(x) -> bool:
    t = _torch()
    return t is not None and isinstance(x, t.Tensor)


class _NumpyOps:
    """The handful of array operations the formulas need, NumPy flavour."""

    @staticmethod
    def prep(x):
        x = np.asarray(x)
        return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)

    stack = staticmethod(lambda xs, axis=-1: np.stack(np.broadcast_arrays(*xs), axis=axis))
    cat = staticmethod(lambda xs, axis=-1: np.concatenate(xs, axis=axis))
    broadcast = staticmethod(np.broadcast_arrays)
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    atan2 = staticmethod(np.arctan2)
    where = staticmethod(np.where)
    abs = staticmethod(np.abs)
    sign = staticmethod(np.sign)

    @staticmethod
    def clamp(x, lo=None, hi=None):
        return np.clip(x, lo, hi)

    @staticmethod
    def sum(x, axis=-1, keepdims=False):
        return np.sum(x, axis=axis, keepdims=keepdims)

    @staticmethod
    def cross(a, b):
        return np.cross(a, b)

    @staticmethod
    def cumprod(x, axis):
        return np.cumprod(x, axis=axis)

    @staticmethod
    def argmax(x, axis=-1):
        return np.argmax(x, axis=axis)

    @staticmethod
    def take(x, idx):
        """x (..., K, C), idx (...) -> x[..., idx, :]"""
        return np.take_along_axis(x, idx[..., None, None], axis=-2)[..., 0, :]

    @staticmethod
    def full_like(x, value):
        return np.full_like(x, value)


class _TorchOps:
    """The same operations for torch tensors (differentiable, dtype/device preserving)."""

    def __init__(self, torch):
        self.t = torch

    def prep(self, x):
        return x if x.is_floating_point() else x.to(self.t.get_default_dtype())

    def stack(self, xs, axis=-1):
        return self.t.stack(self.t.broadcast_tensors(*xs), dim=axis)

    def broadcast(self, *xs):
        return self.t.broadcast_tensors(*xs)

    def cat(self, xs, axis=-1):
        return self.t.cat(xs, dim=axis)

    def sqrt(self, x):
        return self.t.sqrt(x)

    def sin(self, x):
        return self.t.sin(x)

    def cos(self, x):
        return self.t.cos(x)

    def atan2(self, y, x):
        return self.t.atan2(y, x)

    def where(self, c, a, b):
        return self.t.where(c, a, b)

    def abs(self, x):
        return self.t.abs(x)

    def sign(self, x):
        return self.t.sign(x)

    def clamp(self, x, lo=None, hi=None):
        return self.t.clamp(x, min=lo, max=hi)

    def sum(self, x, axis=-1, keepdims=False):
        return self.t.sum(x, dim=axis, keepdim=keepdims)

    def cross(self, a, b):
        a, b = self.t.broadcast_tensors(a, b)
        return self.t.linalg.cross(a, b, dim=-1)

    def cumprod(self, x, axis):
        return self.t.cumprod(x, dim=axis)

    def argmax(self, x, axis=-1):
        return self.t.argmax(x, dim=axis)

    def take(self, x, idx):
        index = idx[..., None, None].expand(*idx.shape, 1, x.shape[-1])
        return self.t.gather(x, -2, index)[..., 0, :]

    def full_like(self, x, value):
        return self.t.full_like(x, value)


_NP = _NumpyOps()


def _ops(*xs):
    """Pick the backend from the inputs (any tensor -> torch) and convert every input to it."""
    tensor = next((x for x in xs if _is_torch(x)), None)
    if tensor is None:
        return (_NP,) + tuple(_NP.prep(x) for x in xs)
    torch = _torch()
    ops = _TorchOps(torch)
    ref = ops.prep(tensor)
    out = []
    for x in xs:
        if _is_torch(x):
            out.append(ops.prep(x))
        else:
            out.append(torch.as_tensor(np.asarray(x), dtype=ref.dtype, device=ref.device))
    return (ops,) + tuple(out)


def _unbind(x):
    return tuple(x[..., i] for i in range(x.shape[-1]))


# --- quaternion basics ---------------------------------------------------------------------------


def quat_mul(a, b):
    """Hamilton product a * b (apply b first, then a)."""
    ops, a, b = _ops(a, b)
    aw, ax, ay, az = _unbind(a)
    bw, bx, by, bz = _unbind(b)
    return ops.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q):
    ops, q = _ops(q)
    return ops.cat([q[..., :1], -q[..., 1:]])


def quat_inv(q):
    """Inverse, valid for non-unit quaternions too."""
    ops, q = _ops(q)
    return quat_conj(q) / ops.sum(q * q, keepdims=True)


def quat_normalize(q, eps: float = 1e-12):
    ops, q = _ops(q)
    return q / ops.clamp(ops.sqrt(ops.sum(q * q, keepdims=True)), lo=eps)


def quat_rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4): v + 2w(u x v) + 2u x (u x v)."""
    ops, q, v = _ops(q, v)
    w, u = q[..., :1], q[..., 1:]
    uv = ops.cross(u, v)
    return v + 2.0 * (w * uv + ops.cross(u, uv))


def quat_identity(shape=(), like=None):
    """Identity quaternions of shape (*shape, 4); NumPy float64 unless `like` gives type/dtype/device."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    if _is_torch(like):
        torch = _torch()
        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        q = torch.zeros(shape + (4,), dtype=dtype, device=like.device)
        q[..., 0] = 1.0
        return q
    dtype = np.float64
    if like is not None and np.issubdtype(np.asarray(like).dtype, np.floating):
        dtype = np.asarray(like).dtype
    q = np.zeros(shape + (4,), dtype=dtype)
    q[..., 0] = 1.0
    return q


def quat_canonical(q):
    """The same rotation with w >= 0 (q and -q are the same rotation)."""
    ops, q = _ops(q)
    return ops.where(q[..., :1] < 0, -q, q)


def quat_unroll(q, axis: int = 0):
    """Flip signs along `axis` (time) so consecutive quaternions lie in the same hemisphere."""
    ops, q = _ops(q)
    axis = axis % (q.ndim - 1) if axis < 0 else axis
    if axis >= q.ndim - 1:
        raise ValueError("quat_unroll: axis must be a batch axis, not the component axis")
    n = q.shape[axis]
    if n < 2:
        return q
    idx = [slice(None)] * q.ndim
    prev, cur = list(idx), list(idx)
    prev[axis], cur[axis] = slice(0, n - 1), slice(1, n)
    dots = ops.sum(q[tuple(cur)] * q[tuple(prev)])
    flips = ops.where(dots < 0, ops.full_like(dots, -1.0), ops.full_like(dots, 1.0))
    first = [slice(None)] * (q.ndim - 1)
    first[axis] = slice(0, 1)
    ones = ops.full_like(q[..., 0][tuple(first)], 1.0)
    signs = ops.cumprod(ops.cat([ones, flips], axis=axis), axis=axis)
    return q * signs[..., None]


# --- matrices and 6D -----------------------------------------------------------------------------


def quat_to_matrix(q):
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    ops, q = _ops(q)
    w, x, y, z = _unbind(q)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = [
        ops.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)]),
        ops.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)]),
        ops.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)]),
    ]
    return ops.stack(rows, axis=-2)


def matrix_to_quat(R):
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0.

    Shepperd's method, vectorised: of the four candidate formulas, each row divides by one of
    4w^2, 4x^2, 4y^2, 4z^2; using the row whose divisor is largest keeps every case well
    conditioned (including 180-degree rotations where w -> 0).
    """
    ops, R = _ops(R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    sq = ops.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22]
    )  # 4w^2, 4x^2, 4y^2, 4z^2
    cands = ops.stack(
        [
            ops.stack([sq[..., 0], m21 - m12, m02 - m20, m10 - m01]),
            ops.stack([m21 - m12, sq[..., 1], m10 + m01, m02 + m20]),
            ops.stack([m02 - m20, m10 + m01, sq[..., 2], m21 + m12]),
            ops.stack([m10 - m01, m20 + m02, m21 + m12, sq[..., 3]]),
        ],
        axis=-2,
    )  # row i = 4 * q_i * q
    cands = cands / (2.0 * ops.sqrt(ops.clamp(sq, lo=1e-12)))[..., None]
    q = ops.take(cands, ops.argmax(sq, axis=-1))
    return quat_canonical(quat_normalize(q))


def matrix_to_6d(R):
    """(..., 3, 3) -> (..., 6): first column then second column."""
    ops, R = _ops(R)
    return ops.cat([R[..., :, 0], R[..., :, 1]])


def quat_to_6d(q):
    return matrix_to_6d(quat_to_matrix(q))


def _normalize_vec(ops, v, eps=1e-12):
    return v / ops.clamp(ops.sqrt(ops.sum(v * v, keepdims=True)), lo=eps)


def sixd_to_matrix(d6):
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt: x = a/|a|, y = b minus its x part, normalised, z = x cross y."""
    ops, d6 = _ops(d6)
    a, b = d6[..., :3], d6[..., 3:6]
    x = _normalize_vec(ops, a)
    y = _normalize_vec(ops, b - ops.sum(x * b, keepdims=True) * x)
    z = ops.cross(x, y)
    return ops.stack([x, y, z], axis=-1)


def sixd_to_quat(d6):
    return matrix_to_quat(sixd_to_matrix(d6))


# --- axis-angle ----------------------------------------------------------------------------------


def quat_to_axis_angle(q):
    """(..., 4) -> (..., 3) rotation vectors (axis * angle, angle in [0, pi])."""
    ops, q = _ops(q)
    q = quat_canonical(q)
    w, v = q[..., :1], q[..., 1:]
    s2 = ops.sum(v * v, keepdims=True)
    small = s2 < _SMALL**2
    # square roots only of safe values, so torch gradients stay finite at the identity
    s = ops.sqrt(ops.where(small, ops.full_like(s2, 1.0), s2))
    w_safe = ops.where(small, ops.clamp(w, lo=_SMALL), ops.full_like(w, 1.0))
    # small angles: 2 atan2(s, w) / s -> 2 / w (w ~ 1 here)
    scale = ops.where(small, 2.0 / w_safe, 2.0 * ops.atan2(s, w) / s)
    return v * scale


def axis_angle_to_quat(aa):
    """(..., 3) rotation vectors -> (..., 4) unit quaternions."""
    ops, aa = _ops(aa)
    t2 = ops.sum(aa * aa, keepdims=True)
    small = t2 < _SMALL**2
    theta = ops.sqrt(ops.where(small, ops.full_like(t2, 1.0), t2))
    # series near zero: cos(theta/2) -> 1 - theta^2/8, sin(theta/2)/theta -> 1/2 - theta^2/48
    w = ops.where(small, 1.0 - t2 / 8.0, ops.cos(theta / 2))
    k = ops.where(small, 0.5 - t2 / 48.0, ops.sin(theta / 2) / theta)
    return ops.cat([w, aa * k])


# --- Euler angles --------------------------------------------------------------------------------


def _check_order(order: str) -> str:
    o = str(order).upper()
    if o not in EULER_ORDERS:
        raise ValueError(f"Euler order must be one of {', '.join(EULER_ORDERS)}, got {order!r}")
    return o


def euler_to_quat(angles, order: str = "ZYX", degrees: bool = False):
    """(..., 3) intrinsic angles, angles[..., i] about axis order[i]; R = R_order[0] @ R_order[1] @ R_order[2].

    This is how BVH channels compose: "Zrotation Yrotation Xrotation" is order "ZYX".
    """
    order = _check_order(order)
    ops, angles = _ops(angles)
    if degrees:
        angles = angles * (math.pi / 180.0)
    i, j, k = (_AXIS[a] for a in order)
    p = 1.0 if (j - i) % 3 == 1 else -1.0  # e_i x e_j = p e_k
    # NumPy: components first and contiguous, which is several times faster on big (F, J, 3) batches
    half = np.moveaxis(angles, -1, 0) * 0.5 if ops is _NP else angles / 2
    c, s = ops.cos(half), ops.sin(half)
    c0, c1, c2 = (c[0], c[1], c[2]) if ops is _NP else _unbind(c)
    s0, s1, s2 = (s[0], s[1], s[2]) if ops is _NP else _unbind(s)
    # closed form of q_i(a0) * q_j(a1) * q_k(a2); one pass instead of two general products
    cc, ss, sc, cs = c0 * c1, s0 * s1, s0 * c1, c0 * s1
    comps = [None] * 4
    comps[0] = cc * c2 - p * ss * s2
    comps[1 + i] = sc * c2 + p * cs * s2
    comps[1 + j] = cs * c2 - p * sc * s2
    comps[1 + k] = cc * s2 + p * ss * c2
    if ops is _NP:
        out = np.empty(angles.shape[:-1] + (4,), dtype=comps[0].dtype)
        for n, comp in enumerate(comps):
            out[..., n] = comp
        return out
    return ops.stack(comps)


def quat_to_euler(q, order: str = "ZYX", degrees: bool = False):
    """(..., 4) -> (..., 3) intrinsic angles in `order` (see euler_to_quat); middle angle in [-90, 90] degrees.

    At gimbal lock (middle angle +-90) the last angle is set to 0 and the first carries the rotation.
    """
    order = _check_order(order)
    ops, q = _ops(q)
    R = quat_to_matrix(quat_normalize(q))
    i, j, k = (_AXIS[c] for c in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for cyclic orders (XYZ, YZX, ZXY)
    cb = ops.sqrt(R[..., i, i] ** 2 + R[..., i, j] ** 2)
    b = ops.atan2(s * R[..., i, k], cb)
    lock = cb < 1e-9
    a = ops.where(lock, ops.atan2(s * R[..., k, j], R[..., j, j]), ops.atan2(-s * R[..., j, k], R[..., k, k]))
    c = ops.where(lock, b * 0, ops.atan2(-s * R[..., i, j], R[..., i, i]))
    out = ops.stack([a, b, c])
    return out * (180.0 / math.pi) if degrees else out


# --- interpolation and construction --------------------------------------------------------------


def quat_slerp(a, b, t):
    """Spherical interpolation from a (t=0) to b (t=1) along the shorter arc.

    t is a scalar or broadcasts against the batch dims. Nearly equal quaternions fall back to
    normalised lerp, where sin(theta) would be too small to divide by.
    """
    ops, a, b, t = _ops(a, b, t)
    t = t[..., None]
    d = ops.sum(a * b, keepdims=True)
    b = ops.where(d < 0, -b, b)
    d = ops.abs(d)
    near = d > 0.9995
    theta = ops.atan2(ops.sqrt(ops.clamp(1 - d * d, lo=0.0)), d)
    sin_t = ops.where(near, ops.full_like(theta, 1.0), ops.sin(theta))
    wa = ops.where(near, 1 - t, ops.sin((1 - t) * theta) / sin_t)
    wb = ops.where(near, t, ops.sin(t * theta) / sin_t)
    return quat_normalize(wa * a + wb * b)


def quat_between(u, v):
    """The shortest-arc rotation taking direction u to direction v (any lengths); 180 degrees picks a perpendicular axis."""
    ops, u, v = _ops(u, v)
    u, v = ops.broadcast(u, v)
    u = _normalize_vec(ops, u)
    v = _normalize_vec(ops, v)
    w = 1.0 + ops.sum(u * v, keepdims=True)
    xyz = ops.cross(u, v)
    # (w, u x v) is the right answer up to scale unless both vanish (exactly opposite directions)
    opposite = (w * w + ops.sum(xyz * xyz, keepdims=True)) < 1e-20
    # perpendicular axis for the opposite case: cross with the basis axis least aligned with u
    zero = u[..., 0] * 0
    ex, ey = ops.stack([zero + 1, zero, zero]), ops.stack([zero, zero + 1, zero])
    basis = ops.where(ops.abs(u[..., :1]) < 0.9, ex, ey)
    perp = _normalize_vec(ops, ops.cross(u, basis))
    q = ops.where(opposite, ops.cat([w * 0, perp]), ops.cat([w, xyz]))
    return quat_normalize(q)


# --- kinematics ----------------------------------------------------------------------------------


def forward_kinematics(rotations, positions, parents):
    """Local (..., J, 4) rotations and (..., J, 3) translations -> world (rotations, positions).

    parents[j] < j (root -1). Vectorised over every batch dim; the only loop is over joints.
    """
    ops, rotations, positions = _ops(rotations, positions)
    parents = [int(p) for p in np.asarray(parents).reshape(-1)]
    n = rotations.shape[-2]
    if len(parents) != n or positions.shape[-2] != n:
        raise ValueError(
            f"forward_kinematics: {len(parents)} parents, rotations {tuple(rotations.shape)}, positions {tuple(positions.shape)}"
        )
    wr, wp = [], []
    for j, p in enumerate(parents):
        if p < 0:
            wr.append(rotations[..., j, :])
            wp.append(positions[..., j, :])
        else:
            if p >= j:
                raise ValueError(f"forward_kinematics: parent {p} of joint {j} must come before it")
            wr.append(quat_mul(wr[p], rotations[..., j, :]))
            wp.append(wp[p] + quat_rotate(wr[p], positions[..., j, :]))
    return ops.stack(wr, axis=-2), ops.stack(wp, axis=-2)
