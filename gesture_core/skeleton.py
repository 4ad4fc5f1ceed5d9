"""Skeletons: joint names, parents, rest offsets, end sites, mirror pairs; the built-in ZeroEGGS rig."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import SkeletonError

_DATA = Path(__file__).with_name("data") / "zeggs_skeleton.json"
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")


@dataclass(eq=False)
class Skeleton:
    """A joint hierarchy in parent-before-child order; offsets in the skeleton's unit (cm for ZeroEGGS)."""

    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3) rest translation of each joint in its parent's frame
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint -> (3,) End Site offset
    channels: list[tuple[str, ...]] | None = None  # BVH channel names per joint (for writing)

    def __post_init__(self):
        self.names = list(self.names)
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        n = len(self.names)
        if self.parents.shape != (n,) or self.offsets.shape != (n, 3):
            raise SkeletonError(f"skeleton arrays disagree: {n} names, parents {self.parents.shape}, offsets {self.offsets.shape}")
        if len(set(self.names)) != n:
            raise SkeletonError("skeleton has duplicate joint names")
        for j, p in enumerate(self.parents):
            if (j == 0) != (p < 0) or p >= j:
                raise SkeletonError(f"joint {self.names[j]!r}: parents must come before children, one root at index 0")
        if self.channels is None:
            self.channels = [ROOT_CHANNELS] + [JOINT_CHANNELS] * (n - 1)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise SkeletonError(f"skeleton has no joint named {name!r}") from None

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def mirror_map(self) -> np.ndarray:
        """Index of each joint's left/right counterpart (itself for centre joints)."""
        out = np.arange(self.n_joints)
        for j, name in enumerate(self.names):
            for a, b in (("Left", "Right"), ("Right", "Left")):
                if a in name and name.replace(a, b) in self.names:
                    out[j] = self.names.index(name.replace(a, b))
        return out

    def missing_joints(self, required: list[str]) -> list[str]:
        have = set(self.names)
        return [n for n in required if n not in have]

    def same_topology(self, other: Skeleton) -> bool:
        return self.names == other.names and np.array_equal(self.parents, other.parents)

    def to_dict(self) -> dict:
        return {
            "names": self.names,
            "parents": self.parents.tolist(),
            "offsets": self.offsets.tolist(),
            "end_sites": {str(k): np.asarray(v).tolist() for k, v in self.end_sites.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> Skeleton:
        ends = {int(k): np.asarray(v, dtype=np.float64) for k, v in d.get("end_sites", {}).items()}
        return cls(d["names"], d["parents"], d["offsets"], ends)


@lru_cache(maxsize=1)
def _zeggs_data() -> dict:
    return json.loads(_DATA.read_text())


def zeggs() -> Skeleton:
    """The 75-joint ZeroEGGS skeleton (dataset order, cm, Y up, facing +Z); a fresh copy each call."""
    d = _zeggs_data()
    return Skeleton(d["names"], d["parents"], d["offsets"])


def zeggs_mean_pose() -> np.ndarray:
    """(75, 4) wxyz local rotations of the dataset's mean pose (a natural standing stance)."""
    q = np.array(_zeggs_data()["mean_pose"], dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)  # the file rounds to 6 decimals


def zeggs_labels() -> list[str]:
    """The 19 ZeroEGGS style labels, in the processed dataset's index order."""
    return list(_zeggs_data()["labels"])


ZEGGS_JOINTS: tuple[str, ...] = tuple(_zeggs_data()["names"])
