"""The Motion value that every stage passes around: skeleton, frame rate, local translations and rotations."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import Skeleton


@dataclass(eq=False)
class Motion:
    """Local joint transforms per frame.

    positions: (F, J, 3) local translation of each joint in its parent's frame; for the root
        (index 0) the world position. Joints without animated translation hold their rest offset.
    rotations: (F, J, 4) local rotations as unit quaternions, (w, x, y, z).
    """

    skeleton: Skeleton
    fps: float
    positions: np.ndarray
    rotations: np.ndarray

    def __post_init__(self):
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        j = self.skeleton.n_joints
        if self.positions.ndim != 3 or self.positions.shape[1:] != (j, 3):
            raise ValueError(f"positions must be (F, {j}, 3), got {self.positions.shape}")
        if self.rotations.shape != self.positions.shape[:2] + (4,):
            raise ValueError(f"rotations must be (F, {j}, 4), got {self.rotations.shape}")

    @classmethod
    def from_root(cls, skeleton: Skeleton, fps: float, root_positions, rotations) -> Motion:
        """Build from root positions (F, 3) and rotations (F, J, 4); other joints keep rest offsets."""
        root_positions = np.asarray(root_positions, dtype=np.float64)
        pos = np.broadcast_to(skeleton.offsets, (len(root_positions),) + skeleton.offsets.shape).copy()
        pos[:, 0] = root_positions
        return cls(skeleton, fps, pos, rotations)

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def duration(self) -> float:
        return self.n_frames / self.fps

    @property
    def root_positions(self) -> np.ndarray:
        return self.positions[:, 0]

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """(world rotations (F, J, 4), world positions (F, J, 3)) by forward kinematics."""
        from .rotations import forward_kinematics

        return forward_kinematics(self.rotations, self.positions, self.skeleton.parents)

    def slice(self, start: int, stop: int) -> Motion:
        return Motion(self.skeleton, self.fps, self.positions[start:stop].copy(), self.rotations[start:stop].copy())

    def copy(self) -> Motion:
        return self.slice(0, self.n_frames)

    def at_frames(self, frames, fps: float | None = None) -> Motion:
        """The motion at fractional frame indices (clipped to the clip): translations lerped, rotations slerped."""
        from .rotations import quat_slerp

        src = np.clip(np.asarray(frames, dtype=np.float64), 0.0, self.n_frames - 1)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, self.n_frames - 1)
        a = (src - i0)[:, None]
        pos = self.positions[i0] * (1 - a[..., None]) + self.positions[i1] * a[..., None]
        rot = quat_slerp(self.rotations[i0], self.rotations[i1], np.broadcast_to(a, (len(src), self.skeleton.n_joints)))
        return Motion(self.skeleton, self.fps if fps is None else fps, pos, rot)
