"""BVH speed: write and parse 10 minutes of the 75-joint rig at 60 fps (36,000 frames) against the 2 s target.

A naive pure-Python line-split parser of the same MOTION block runs beside it for scale.
Run: .venv/bin/python bench/bvh_parse.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gesture_core import rotations as R  # noqa: E402
from gesture_core.bvh import read_bvh, write_bvh  # noqa: E402
from gesture_core.motion import Motion  # noqa: E402
from gesture_core.skeleton import zeggs  # noqa: E402

FRAMES = 36_000
TARGET_S = 2.0


def naive_parse(path: Path) -> np.ndarray:
    """The obvious loop: split every row and float() every token."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    return np.array([[float(t) for t in line.split()] for line in lines[start:] if line.strip()])


def best_of(fn, n=3):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    rng = np.random.default_rng(0)
    skel = zeggs()
    rot = R.euler_to_quat(rng.uniform(-90, 90, size=(FRAMES, skel.n_joints, 3)), degrees=True)
    motion = Motion.from_root(skel, 60.0, rng.normal(scale=30, size=(FRAMES, 3)), rot)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ten_minutes.bvh"
        t_write, _ = best_of(lambda: write_bvh(motion, path), n=1)
        mb = path.stat().st_size / 1e6
        t_parse, back = best_of(lambda: read_bvh(path))
        t_naive, rows = best_of(lambda: naive_parse(path), n=1)
    assert back.n_frames == FRAMES and rows.shape == (FRAMES, 6 + 3 * (skel.n_joints - 1))
    print(
        f"{'frames':>8} {'joints':>6} {'file MB':>8} {'parse s':>8} {'write s':>8} {'parse/2s':>9} {'naive s':>8} {'naive/parse':>11}"
    )
    print(
        f"{FRAMES:>8} {skel.n_joints:>6} {mb:>8.1f} {t_parse:>8.2f} {t_write:>8.2f} {t_parse / TARGET_S:>9.2f} "
        f"{t_naive:>8.2f} {t_naive / t_parse:>11.1f}"
    )
    print("parse = read_bvh (file -> Motion incl. Euler -> quaternions), best of 3; naive = rows of floats only")


if __name__ == "__main__":
    main()
