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
    """(best wall seconds, best CPU seconds, result); CPU time is the fairer number on a shared machine."""
    wall, cpu = [], []
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu), out


def main():
    rng = np.random.default_rng(0)
    skel = zeggs()
    rot = R.euler_to_quat(rng.uniform(-90, 90, size=(FRAMES, skel.n_joints, 3)), degrees=True)
    motion = Motion.from_root(skel, 60.0, rng.normal(scale=30, size=(FRAMES, 3)), rot)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ten_minutes.bvh"
        t_write, c_write, _ = best_of(lambda: write_bvh(motion, path), n=1)
        mb = path.stat().st_size / 1e6
        t_parse, c_parse, back = best_of(lambda: read_bvh(path))
        t_naive, c_naive, rows = best_of(lambda: naive_parse(path), n=1)
    assert back.n_frames == FRAMES and rows.shape == (FRAMES, 6 + 3 * (skel.n_joints - 1))
    hdr = ("frames", "joints", "file MB", "parse wall s", "parse cpu s", "write wall s", "write cpu s")
    hdr += ("parse/2s (cpu)", "naive cpu s", "naive/parse (cpu)")
    vals = (FRAMES, skel.n_joints, f"{mb:.1f}", f"{t_parse:.2f}", f"{c_parse:.2f}", f"{t_write:.2f}", f"{c_write:.2f}")
    vals += (f"{c_parse / TARGET_S:.2f}", f"{c_naive:.2f}", f"{c_naive / c_parse:.1f}")
    print(" | ".join(hdr))
    print(" | ".join(str(v).rjust(len(h)) for v, h in zip(vals, hdr)))
    print(
        "parse = read_bvh (file -> Motion incl. Euler -> quaternions), best of 3; naive = split + float() rows only; cpu = process time"
    )


if __name__ == "__main__":
    main()
