"""Pose features in the ZeroEGGS layout, their inverse, facing normalisation, mirroring, statistics.

One frame is ``6 + 15 J`` numbers (J joints), in this order (see ``feature_slices``):

=============  =====  ==========================================================================
root_vel        3     root linear velocity in the root's own frame, cm/s
root_angvel     3     root angular velocity (axis-angle rate) in the root frame, rad/s
pos             3J    joint local positions; Hips relative to the root, in the root frame
rot6d           6J    joint local rotations, 6D (x axis then y axis); Hips relative to the root
vel             3J    velocity of ``pos``, cm/s (each joint in the frame its position lives in)
angvel          3J    angular velocity of the local rotations, in the parent's (root's) frame
=============  =====  ==========================================================================

The *root* is a ground-level character frame: the root joint's world position projected on y = 0, turned
(about +Y only) towards that joint's forward axis (+Z of its world rotation) projected on the ground,
normalised and lightly smoothed over time (Gaussian, sigma ``FACING_SMOOTH_SIGMA`` frames) so that jitter
does not shake the whole body frame. The root joint is ``ROOT_JOINT`` (Hips) unless a caller passes another.

Velocities are **backward differences**: ``v[t] = (x[t] - x[t-1]) * fps`` for t >= 1, and frame 0
repeats frame 1 (a lone frame gets zeros). Angular velocities are the axis-angle of
``q[t] q[t-1]^-1`` (shortest arc) times fps. Backward differences make the root integration in
``features_to_motion`` the exact inverse: ``yaw[t] = yaw[t-1] + w[t] / fps`` and
``P[t] = P[t-1] + R(yaw[t]) v[t] / fps``, so a round trip is exact up to float32 storage.
Frame 0's root velocity is never integrated: ``start_position`` / ``start_yaw`` replace it.

``root_joint=ZEGGS_ROOT_JOINT`` (Spine2) reproduces ZeroEGGS's own ``preprocess_animation`` instead (same
layout): the root is Spine2 on the ground but faces the *Hips'* ground forward, unsmoothed; root velocities are
expressed in the *previous* frame's root (``P[t] = P[t-1] + R(yaw[t-1]) v[t] / fps`` inverts it); frame 0 of
every velocity is ``v[1] - (v[3] - v[2])`` (clips under 4 frames repeat ``v[1]``). ``fps`` is ``Motion.fps``,
which ``read_bvh`` snaps to a whole rate within 1e-4 (ZeroEGGS uses the written Frame Time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import SkeletonError
from .motion import Motion
from .rotations import (
    forward_kinematics,
    matrix_to_6d,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_6d,
    quat_to_axis_angle,
    sixd_to_matrix,
    sixd_to_quat,
)
from .skeleton import Skeleton

ROOT_JOINT = "Hips"
"""The joint whose ground projection and forward direction define the character root (new data and models).

Why not ZeroEGGS's own choice (``ZEGGS_ROOT_JOINT``): its processed features put the root under the chest, so a
standing speaker's torso sway moves the root, and the hips and planted feet stay put only through the exact
cancellation of an integrated root velocity (and yaw rate) with the Hips' local offset and rotation. Generated
velocities never cancel exactly, and the error integrates: the bundled model trained on Spine2-rooted features
(then faced along Spine2, smoothed) moved its hips at 0.41 cm/s and its toes at 0.94 (ground truth 0.00 and 0.11),
foot sliding 0.80 cm/s. With the Hips root, hips that stay put give a root velocity of exactly zero and sway lives
in bounded local rotations: the same training on Hips features gave hips 0.00, toes 0.22, foot sliding 0.16
(ground truth 0.08)."""
ZEGGS_ROOT_JOINT = "Spine2"
"""The root of ZeroEGGS's processed features (``stats.npz``); checkpoints that store no root joint used it.

Passing it as ``root_joint`` also selects ZeroEGGS's conventions (module docstring): that mode exists only to match
its data, and the root joint is what corpora and checkpoints record, so no second setting can disagree with it."""
_ZEGGS_FACING_JOINT = "Hips"  # ZeroEGGS turns its Spine2 root towards the Hips' forward axis
HEAD_JOINT = "Head"
"""The joint whose forward direction defines a sequence's facing (``normalize_facing``)."""
FACING_SMOOTH_SIGMA = 4.0
"""Gaussian sigma (frames, ~67 ms at 60 fps) applied to the root's ground facing direction."""

_EPS_DIR = 1e-6  # a ground projection shorter than this has no usable heading
_FORWARD = np.array([0.0, 0.0, 1.0])
_GROUND = np.array([1.0, 0.0, 1.0])
_MIRROR_POS = np.array([-1.0, 1.0, 1.0])
_MIRROR_QUAT = np.array([1.0, 1.0, -1.0, -1.0])


# --- layout ----------------------------------------------------------------------------------------


def feature_size(n_joints: int) -> int:
    """Values per frame for a skeleton of ``n_joints`` joints: 6 + 15 J (3 + 6 + 3 + 3 per joint; 1131 for ZeroEGGS)."""
    return 6 + 15 * int(n_joints)


def feature_slices(n_joints: int) -> dict[str, slice]:
    """Where each group lives in a feature vector (ZeroEGGS order, gaze excluded)."""
    j = int(n_joints)
    bounds = [("root_vel", 3), ("root_angvel", 3), ("pos", 3 * j), ("rot6d", 6 * j), ("vel", 3 * j), ("angvel", 3 * j)]
    out, start = {}, 0
    for name, size in bounds:
        out[name] = slice(start, start + size)
        start += size
    return out


def _check_width(width: int, skeleton: Skeleton, what: str = "features") -> None:
    expected = feature_size(skeleton.n_joints)
    if width != expected:
        raise ValueError(
            f"{what} have {width} values per frame, but a {skeleton.n_joints}-joint skeleton needs "
            f"{expected} (6 + 15 x {skeleton.n_joints}); features and skeleton do not belong together"
        )


def _joint(skeleton: Skeleton, name: str, why: str) -> int:
    if name not in skeleton.names:
        raise SkeletonError(f"{why} needs a joint named {name!r}; this {skeleton.n_joints}-joint skeleton has none")
    return skeleton.names.index(name)


def _translation_mask(skeleton: Skeleton) -> np.ndarray:
    """(J,) True where the joint has animated translation channels (their values live in ``pos``)."""
    chans = skeleton.channels or []
    mask = np.zeros(skeleton.n_joints, dtype=bool)
    for j, ch in enumerate(chans[: skeleton.n_joints]):
        mask[j] = any(str(c).lower().endswith("position") for c in ch)
    return mask


# --- small helpers ---------------------------------------------------------------------------------


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """(...,) angles about +Y -> (..., 4) quaternions; yaw 0 faces +Z, yaw pi/2 faces +X."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, np.sin(yaw / 2), z], axis=-1)


def _ground_headings(fwd: np.ndarray) -> np.ndarray:
    """(F, 3) forward vectors -> (F, 3) unit vectors on the ground; unusable frames borrow the nearest
    earlier usable one (or the first usable, or +Z when none is)."""
    g = fwd * _GROUND
    n = np.linalg.norm(g, axis=-1)
    ok = n > _EPS_DIR
    out = np.tile(_FORWARD, (len(g), 1))
    if not ok.any():
        return out
    out[ok] = g[ok] / n[ok, None]
    if not ok.all():
        idx = np.arange(len(g))
        last = np.maximum.accumulate(np.where(ok, idx, -1))
        last[last < 0] = int(np.flatnonzero(ok)[0])
        out = out[last]
    return out


def smooth_over_time(x: np.ndarray, sigma: float) -> np.ndarray:
    """x (F, ...) convolved over its first axis with a Gaussian of sd sigma frames (edge padding); sigma <= 0: x."""
    x = np.asarray(x)
    if sigma <= 0 or len(x) < 2:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    flat = x.reshape(len(x), -1)
    padded = np.pad(flat, ((r, r), (0, 0)), mode="edge")
    out = np.stack([np.convolve(padded[:, c], k, mode="valid") for c in range(flat.shape[1])], axis=-1)
    return out.reshape(x.shape).astype(x.dtype, copy=False)


def _smooth_headings(u: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smooth (F, 3) ground unit vectors over time (edge padding), renormalised."""
    if sigma <= 0 or len(u) < 2:
        return u
    s = smooth_over_time(u.astype(np.float64), sigma)
    n = np.linalg.norm(s, axis=-1)
    bad = n <= _EPS_DIR  # a full reversal inside the window: keep the raw heading there
    s[~bad] /= n[~bad, None]
    s[bad] = u[bad]
    return s


def _fill_first(v: np.ndarray, extrapolate: bool) -> None:
    """Frame 0 of a backward difference (len >= 2): ZeroEGGS's v[1] - (v[3] - v[2]), else (or too short) v[1]."""
    v[0] = v[1] - (v[3] - v[2]) if extrapolate and len(v) >= 4 else v[1]


def _backward_diff(x: np.ndarray, fps: float, extrapolate: bool = False) -> np.ndarray:
    v = np.zeros_like(x)
    if len(x) > 1:
        v[1:] = (x[1:] - x[:-1]) * fps
        _fill_first(v, extrapolate)
    return v


def _angular_velocity(q: np.ndarray, fps: float, extrapolate: bool = False) -> np.ndarray:
    """(F, ..., 4) unit quaternions -> (F, ..., 3) axis-angle rate of q[t] q[t-1]^-1 (backward)."""
    w = np.zeros(q.shape[:-1] + (3,))
    if len(q) > 1:
        w[1:] = quat_to_axis_angle(quat_mul(q[1:], quat_conj(q[:-1]))) * fps
        _fill_first(w, extrapolate)
    return w


def _previous(n: int) -> np.ndarray:
    """Index of each frame's previous frame (frame 0 its own): ZeroEGGS's frame for root velocities."""
    return np.maximum(np.arange(n) - 1, 0)


def _root_from_world(skel: Skeleton, world_rot, world_pos, root_joint: str) -> tuple[np.ndarray, np.ndarray]:
    """Root ground positions and unwrapped yaw (see the module docstring for the two conventions)."""
    j = _joint(skel, root_joint, "the character root")
    zeggs = root_joint == ZEGGS_ROOT_JOINT
    jf = _joint(skel, _ZEGGS_FACING_JOINT, "ZeroEGGS's root facing") if zeggs else j
    pos = world_pos[:, j] * _GROUND
    heading = _ground_headings(quat_rotate(world_rot[:, jf], _FORWARD))
    if not zeggs:
        heading = _smooth_headings(heading, FACING_SMOOTH_SIGMA)
    yaw = np.unwrap(np.arctan2(heading[:, 0], heading[:, 2]))
    return pos, yaw


def root_trajectory(motion: Motion, root_joint: str = ROOT_JOINT) -> tuple[np.ndarray, np.ndarray]:
    """The character root per frame: (positions (F, 3) on y = 0, unwrapped yaw (F,) rad about +Y).

    ``features_to_motion(motion_to_features(m, r), skel, start_position=pos[0], start_yaw=yaw[0], root_joint=r)``
    puts the motion back where it was.
    """
    wr, wp = forward_kinematics(quat_normalize(motion.rotations), motion.positions, motion.skeleton.parents)
    return _root_from_world(motion.skeleton, wr, wp, root_joint)


# --- features ---------------------------------------------------------------------------------------


def motion_to_features(motion: Motion, root_joint: str = ROOT_JOINT) -> np.ndarray:
    """(F, 6 + 15 J) float32 features of a motion (layout and difference scheme: module docstring), the root
    defined by ``root_joint`` (a model reads features with the root it was trained on: ModelConfig.root_joint;
    ``ZEGGS_ROOT_JOINT`` gives ZeroEGGS's own features)."""
    skel, fps = motion.skeleton, float(motion.fps)
    n = motion.n_frames
    if n == 0:
        raise ValueError("cannot compute pose features of a motion with no frames")
    if not (np.isfinite(motion.positions).all() and np.isfinite(motion.rotations).all()):
        raise ValueError("motion holds non-finite positions or rotations")
    zeggs = root_joint == ZEGGS_ROOT_JOINT
    rot = quat_normalize(motion.rotations)
    wr, wp = forward_kinematics(rot, motion.positions, skel.parents)
    root_pos, yaw = _root_from_world(skel, wr, wp, root_joint)
    root_inv = quat_conj(_yaw_quat(yaw))

    loc_pos = motion.positions.copy()
    loc_pos[:, 0] = quat_rotate(root_inv, wp[:, 0] - root_pos)
    loc_rot = rot.copy()
    loc_rot[:, 0] = quat_mul(root_inv, rot[:, 0])

    root_vel = np.zeros((n, 3))
    root_ang = np.zeros((n, 3))
    if n > 1 and zeggs:  # world velocity, frame 0 extrapolated, then seen from the previous frame's root
        root_vel = quat_rotate(root_inv[_previous(n)], _backward_diff(root_pos, fps, True))
        root_ang[:, 1] = _backward_diff(yaw, fps, True)
    elif n > 1:
        root_vel[1:] = quat_rotate(root_inv[1:], root_pos[1:] - root_pos[:-1]) * fps
        root_vel[0] = root_vel[1]
        root_ang[1:, 1] = np.diff(yaw) * fps
        root_ang[0] = root_ang[1]

    parts = [
        root_vel,
        root_ang,
        loc_pos.reshape(n, -1),
        quat_to_6d(loc_rot).reshape(n, -1),
        _backward_diff(loc_pos, fps, zeggs).reshape(n, -1),
        _angular_velocity(loc_rot, fps, zeggs).reshape(n, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _as_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def integrate_root(f: np.ndarray, n_joints: int, fps: float = 60, start_position=None, start_yaw: float = 0.0,
                   root_joint: str = ROOT_JOINT) -> tuple[np.ndarray, np.ndarray]:
    """(root position (F, 3), yaw (F,)) of features f integrated from a known start (see features_to_motion); a
    take made in pieces continues each piece from the last frame of the one before."""
    sl = feature_slices(n_joints)
    n = len(f)
    yaw = np.full(n, float(start_yaw))
    yaw[1:] += np.cumsum(f[1:, sl["root_angvel"]][:, 1] / float(fps))
    q_root = _yaw_quat(yaw)
    q_step = q_root[_previous(n)] if root_joint == ZEGGS_ROOT_JOINT else q_root
    step = quat_rotate(q_step, f[:, sl["root_vel"]] * _GROUND) / float(fps)
    step[0] = 0.0
    start = np.zeros(3) if start_position is None else np.asarray(start_position, dtype=np.float64).reshape(3)
    return start + np.cumsum(step, axis=0), yaw


def land_root(f: np.ndarray, n_joints: int, fps: float, start_position, start_yaw: float, end_position,
              end_yaw: float, root_joint: str = ROOT_JOINT) -> np.ndarray:
    """f with a constant yaw rate and ground velocity added so that integrating it from the start ends at the given
    position and yaw at its last frame: a mended stretch of a take rejoins the frames after it."""
    sl = feature_slices(n_joints)
    f = np.array(f, dtype=np.float64)
    m = len(f) - 1
    if m < 1:
        return f
    _, yaw = integrate_root(f, n_joints, fps, start_position, start_yaw, root_joint)
    f[1:, sl["root_angvel"].start + 1] += (end_yaw - yaw[-1]) * fps / m
    root, yaw = integrate_root(f, n_joints, fps, start_position, start_yaw, root_joint)
    err = (np.asarray(end_position, np.float64).reshape(3) - root[-1]) * _GROUND
    q = _yaw_quat(yaw)
    q_step = q[_previous(len(f))] if root_joint == ZEGGS_ROOT_JOINT else q
    f[1:, sl["root_vel"]] += quat_rotate(quat_conj(q_step[1:]), np.broadcast_to(err * fps / m, (m, 3)))
    return f


def features_to_motion(
    feats,
    skeleton: Skeleton,
    fps: float = 60,
    start_position=None,
    start_yaw: float = 0.0,
    root_joint: str = ROOT_JOINT,
) -> Motion:
    """Rebuild a Motion from (F, 6 + 15 J) features by integrating the root from a known start.

    The root starts at ``start_position`` (default origin) turned by ``start_yaw`` (rad about +Y)
    and then follows the root velocities (backward differences, see module docstring; ``root_joint``
    names the features' root only to pick ZeroEGGS's previous-frame convention for Spine2). Only the
    yaw rate and the ground-plane velocity are integrated: by construction the other root
    components are zero, and ignoring them keeps a generated root upright and on the ground.
    Rotations come from 6D by Gram-Schmidt. Hips = root transform x Hips-local; joints with
    translation channels take ``pos``; every other joint keeps the skeleton's rest offset.
    """
    f = _as_numpy(feats)
    if f.ndim != 2:
        raise ValueError(f"features must be (frames, {feature_size(skeleton.n_joints)}), got shape {f.shape}")
    _check_width(f.shape[1], skeleton)
    n, nj = f.shape[0], skeleton.n_joints
    sl = feature_slices(nj)
    fps = float(fps)

    root_pos, yaw = integrate_root(f, nj, fps, start_position, start_yaw, root_joint)
    q_root = _yaw_quat(yaw)

    loc_pos = f[:, sl["pos"]].reshape(n, nj, 3)
    rotations = sixd_to_quat(f[:, sl["rot6d"]].reshape(n, nj, 6))
    positions = np.broadcast_to(skeleton.offsets, (n, nj, 3)).copy()
    mask = _translation_mask(skeleton)
    positions[:, mask] = loc_pos[:, mask]
    positions[:, 0] = root_pos + quat_rotate(q_root, loc_pos[:, 0])
    rotations[:, 0] = quat_mul(q_root, rotations[:, 0])
    return Motion(skeleton, fps, positions, rotations)


# --- facing and mirroring ------------------------------------------------------------------------


def _median_angle(angles: np.ndarray) -> float:
    """Robust mean direction of angles: the ordinary median of the angles measured from their circular
    mean (wrapped to (-pi, pi]). A minority of outliers (a look-away) moves the circular mean a little
    and the median not at all; unlike a component-wise median it is exactly rotation-equivariant."""
    c, s = np.cos(angles).mean(), np.sin(angles).mean()
    ref = float(np.arctan2(s, c)) if np.hypot(c, s) > 1e-9 else float(angles[0])
    rel = np.angle(np.exp(1j * (angles - ref)))
    return ref + float(np.median(rel))


def sequence_facing(motion: Motion) -> float:
    """A sequence's facing: the robust median yaw (rad, 0 = +Z) of the head's ground-projected forward axis.

    Frames whose head forward is (nearly) vertical carry no heading and are skipped; a motion
    without any usable frame faces 0.
    """
    h = _joint(motion.skeleton, HEAD_JOINT, "facing normalisation")
    wr, _ = forward_kinematics(quat_normalize(motion.rotations), motion.positions, motion.skeleton.parents)
    g = quat_rotate(wr[:, h], _FORWARD) * _GROUND
    ok = np.linalg.norm(g, axis=-1) > 1e-3
    if not ok.any():
        return 0.0
    return _median_angle(np.arctan2(g[ok, 0], g[ok, 2]))


def rotate_about_vertical(motion: Motion, angle: float, pivot=None) -> Motion:
    """The motion turned by ``angle`` rad about +Y through ``pivot`` (default: first root position, on the ground)."""
    p = motion.positions[0, 0] * _GROUND if pivot is None else np.asarray(pivot, dtype=np.float64).reshape(3) * _GROUND
    q = _yaw_quat(np.asarray(angle, dtype=np.float64))
    pos = motion.positions.copy()
    rot = motion.rotations.copy()
    pos[:, 0] = p + quat_rotate(q, pos[:, 0] - p)
    rot[:, 0] = quat_mul(q, rot[:, 0])
    return Motion(motion.skeleton, motion.fps, pos, rot)


def normalize_facing(motion: Motion) -> Motion:
    """Turn the whole motion about the vertical through its first root (Hips) position, projected on
    the ground, so that its median head direction (``sequence_facing``) becomes +Z (paper, Sec. 4.1)."""
    if motion.n_frames == 0:
        return motion.copy()
    return rotate_about_vertical(motion, -sequence_facing(motion))


def mirror(motion: Motion) -> Motion:
    """Left/right mirror image across the plane x = 0 (data augmentation, paper Sec. 4.1).

    Every local quantity is reflected and taken from the joint's counterpart
    (``skeleton.mirror_map()``): translations (x, y, z) -> (-x, y, z), quaternions
    (w, x, y, z) -> (w, x, -y, -z) (i.e. M R M with M = diag(-1, 1, 1)). Because the map pairs
    parents with parents, world positions come out reflected and permuted exactly, and mirroring
    twice gives the input back bit for bit. Joints that keep their rest offset receive the
    reflected offset of their counterpart, so an asymmetric rig stays a faithful mirror image.
    """
    skel = motion.skeleton
    m = skel.mirror_map()
    par = skel.parents
    for j in range(skel.n_joints):
        pj, pm = par[j], par[m[j]]
        if m[m[j]] != j or (pj < 0) != (pm < 0) or (pj >= 0 and m[pj] != pm):
            raise SkeletonError(
                f"cannot mirror: joint {skel.names[j]!r} and its counterpart {skel.names[m[j]]!r} do not have mirrored parents"
            )
    return Motion(skel, motion.fps, motion.positions[:, m] * _MIRROR_POS, motion.rotations[:, m] * _MIRROR_QUAT)


# --- normalisation statistics --------------------------------------------------------------------


@dataclass(eq=False)
class FeatureStats:
    """Per-dimension mean and std of pose features (std floored so constant dimensions stay finite)."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self):
        self.mean = np.asarray(self.mean, dtype=np.float32).reshape(-1)
        self.std = np.asarray(self.std, dtype=np.float32).reshape(-1)
        if self.mean.shape != self.std.shape:
            raise ValueError(f"FeatureStats: mean has {self.mean.size} values but std has {self.std.size}")
        if not (np.isfinite(self.mean).all() and np.isfinite(self.std).all()) or (self.std <= 0).any():
            raise ValueError("FeatureStats: mean and std must be finite and std > 0")

    @property
    def dim(self) -> int:
        return int(self.mean.size)

    @classmethod
    def compute(cls, arrays, eps: float = 1e-4) -> FeatureStats:
        """Mean and population std over all frames of a list of (F_i, D) arrays, std floored at ``eps``.

        Streams the arrays (per-array moments merged with Chan's formula, float64) so a whole
        dataset never has to sit in memory as one block.
        """
        if isinstance(arrays, np.ndarray) and arrays.ndim == 2:
            arrays = [arrays]
        count, mean, m2, dim = 0, None, None, None
        for i, a in enumerate(arrays):
            a = _as_numpy(a)
            if a.ndim != 2:
                raise ValueError(f"FeatureStats.compute: array {i} must be (frames, dims), got shape {a.shape}")
            if dim is None:
                dim = a.shape[1]
                mean, m2 = np.zeros(dim), np.zeros(dim)
            elif a.shape[1] != dim:
                raise ValueError(f"FeatureStats.compute: array {i} has {a.shape[1]} dims, the first had {dim}")
            if len(a) == 0:
                continue
            if not np.isfinite(a).all():
                raise ValueError(f"FeatureStats.compute: array {i} holds non-finite values")
            nb = len(a)
            mb = a.mean(axis=0)
            m2b = ((a - mb) ** 2).sum(axis=0)
            tot = count + nb
            delta = mb - mean
            mean = mean + delta * (nb / tot)
            m2 = m2 + m2b + delta**2 * (count * nb / tot)
            count = tot
        if count == 0:
            raise ValueError("FeatureStats.compute: no frames given")
        return cls(mean, np.maximum(np.sqrt(m2 / count), eps))

    def _like(self, x):
        if hasattr(x, "detach"):  # torch tensor: same dtype and device
            import torch

            dtype = x.dtype if x.is_floating_point() else torch.float32
            return torch.as_tensor(self.mean, dtype=dtype, device=x.device), torch.as_tensor(
                self.std, dtype=dtype, device=x.device
            )
        x = np.asarray(x)
        dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32
        return self.mean.astype(dtype), self.std.astype(dtype)

    def _check(self, x):
        if x.shape[-1] != self.dim:
            raise ValueError(f"FeatureStats: last axis has {x.shape[-1]} values, the statistics have {self.dim}")

    def normalize(self, x):
        """(x - mean) / std on NumPy arrays or torch tensors (keeps type, dtype and device)."""
        self._check(x)
        mean, std = self._like(x)
        return (x - mean) / std

    def denormalize(self, x):
        """Inverse of ``normalize``."""
        self._check(x)
        mean, std = self._like(x)
        return x * std + mean

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for a safetensors file (keys ``mean`` and ``std``)."""
        return {"mean": self.mean.copy(), "std": self.std.copy()}

    @classmethod
    def from_arrays(cls, d) -> FeatureStats:
        try:
            return cls(_as_numpy(d["mean"]), _as_numpy(d["std"]))
        except KeyError as e:
            raise ValueError(f"FeatureStats.from_arrays: missing array {e.args[0]!r} (need 'mean' and 'std')") from None


# --- differentiable world positions for training losses -----------------------------------------


def features_to_world_torch(feats, skeleton: Skeleton, fps: float = 60.0, root_joint: str = ROOT_JOINT) -> dict:
    """Unnormalised features (B, T, D) tensor -> world quantities, differentiably, for losses.

    The root is integrated over the window from the origin facing +Z (the same scheme as
    ``features_to_motion`` with a zero start and the same ``root_joint``, which it matches), so
    positions are relative to the window's first root frame. Returns ``positions`` (B, T, J, 3) world joint positions,
    ``facing`` (B, T, 3) the root's world facing direction, ``rot6d`` (B, T, J, 6) world joint
    rotations in 6D.
    """
    import torch

    if feats.ndim != 3:
        raise ValueError(f"features_to_world_torch: expected (batch, time, dims), got shape {tuple(feats.shape)}")
    _check_width(feats.shape[-1], skeleton)
    b, t, _ = feats.shape
    nj = skeleton.n_joints
    sl = feature_slices(nj)
    dtype, dev = feats.dtype, feats.device

    zero = torch.zeros_like(feats[:, :1, 0])
    dyaw = torch.cat([zero, feats[:, 1:, sl["root_angvel"].start + 1] / fps], dim=1)
    yaw = torch.cumsum(dyaw, dim=1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vz = feats[:, 1:, 0], feats[:, 1:, 2]
    cs, ss = (c[:, :-1], s[:, :-1]) if root_joint == ZEGGS_ROOT_JOINT else (c[:, 1:], s[:, 1:])  # the step's frame
    step_x = torch.cat([zero, (cs * vx + ss * vz) / fps], dim=1)
    step_z = torch.cat([zero, (-ss * vx + cs * vz) / fps], dim=1)
    zeros_bt = torch.zeros_like(yaw)
    root = torch.stack([torch.cumsum(step_x, dim=1), zeros_bt, torch.cumsum(step_z, dim=1)], dim=-1)
    ones_bt = torch.ones_like(yaw)
    r_yaw = torch.stack(
        [
            torch.stack([c, zeros_bt, s], -1),
            torch.stack([zeros_bt, ones_bt, zeros_bt], -1),
            torch.stack([-s, zeros_bt, c], -1),
        ],
        dim=-2,
    )  # (B, T, 3, 3), rows

    loc_pos = feats[..., sl["pos"]].reshape(b, t, nj, 3)
    loc_rot = sixd_to_matrix(feats[..., sl["rot6d"]].reshape(b, t, nj, 6))
    offsets = torch.as_tensor(skeleton.offsets, dtype=dtype, device=dev)
    mask = _translation_mask(skeleton)

    wr, wp = [], []
    for j, p in enumerate(int(x) for x in skeleton.parents):
        if p < 0:
            wr.append(r_yaw @ loc_rot[:, :, j])
            wp.append(root + (r_yaw @ loc_pos[:, :, j, :, None])[..., 0])
            continue
        off = loc_pos[:, :, j] if mask[j] else offsets[j]
        wr.append(wr[p] @ loc_rot[:, :, j])
        wp.append(wp[p] + (wr[p] @ off.expand(b, t, 3)[..., None])[..., 0])
    world_rot = torch.stack(wr, dim=2)
    return {
        "positions": torch.stack(wp, dim=2),
        "facing": torch.stack([s, zeros_bt, c], dim=-1),
        "rot6d": matrix_to_6d(world_rot),
    }
