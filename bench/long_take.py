"""Long takes: peak memory and time of the whole `gesture generate` process against the length of the speech.

Run: .venv/bin/python bench/long_take.py [--minutes 0.05 5 30 60] [--threads 1]
Each length is one fresh `gesture generate` process (bundled model, its defaults, BVH output) on examples/speech.wav
repeated to that length; peak RSS is the child's (resource.getrusage RUSAGE_CHILDREN, one wrapper process per row),
time is its wall clock. Past a minute the CLI generates in segments (gesture_core.long_take), so memory should stay
flat and time per minute of speech constant; the last columns say so relative to the first long row.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

ROW = r"""
import json, resource, subprocess, sys, time
t = time.perf_counter()
p = subprocess.run(sys.argv[1:], capture_output=True, text=True)
dt = time.perf_counter() - t
print(json.dumps({"rc": p.returncode, "seconds": dt, "peak_gb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20,
                  "err": p.stderr[-500:]}))
"""


def speech_of(minutes: float, folder: Path) -> Path:
    """examples/speech.wav repeated (and cut) to `minutes`, as a 16 kHz WAV."""
    import numpy as np
    import soundfile as sf

    sys.path.insert(0, str(REPO))
    from gesture_core.audio import SAMPLE_RATE, load_audio

    one = load_audio(REPO / "examples" / "speech.wav")
    n = int(round(minutes * 60 * SAMPLE_RATE))
    wave = np.tile(one, n // len(one) + 1)[:n]
    path = folder / f"speech_{minutes:g}min.wav"
    sf.write(path, wave, SAMPLE_RATE)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[2 / 60, 5, 30])
    ap.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS for the runs (default: the CLI's choice)")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.threads:
        env["OMP_NUM_THREADS"] = str(args.threads)
    gesture = str(Path(sys.executable).with_name("gesture"))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for minutes in args.minutes:
            wav = speech_of(minutes, d)
            cmd = [gesture, "generate", "--audio", str(wav), "--style", str(REPO / "examples" / "style_oration.bvh"),
                   "--out", str(d / "take.bvh"), "--quiet"]
            r = json.loads(subprocess.run([sys.executable, "-c", ROW, *cmd], capture_output=True, text=True,
                                          env=env).stdout.splitlines()[-1])
            if r["rc"] != 0:
                print(f"{minutes:g} min: failed: {r['err']}", file=sys.stderr)
                return 1
            r["minutes"] = minutes
            r["s_per_min"] = r["seconds"] / minutes
            rows.append(r)
            print(f"{minutes:8.2f} min  {r['seconds']:8.1f} s  ({r['s_per_min']:6.1f} s per minute of speech, "
                  f"{60 / r['s_per_min']:4.1f}x real time)  peak {r['peak_gb']:.2f} GB", flush=True)
    long = [r for r in rows if r["minutes"] > 1]
    if len(long) > 1:
        a, b = long[0], long[-1]
        print(f"{b['minutes']:g} min over {a['minutes']:g} min: length x{b['minutes'] / a['minutes']:.1f}, "
              f"peak memory x{b['peak_gb'] / a['peak_gb']:.2f}, time per minute x{b['s_per_min'] / a['s_per_min']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
