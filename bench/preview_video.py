"""The batch preview video: what `--preview-video` adds to a headless batch job, per character, for 10 s of speech.

Run: .venv/bin/python bench/preview_video.py [--seconds 10] [--character FBX]
Each row is one fresh `python -m blender_addon.batch` process (bundled model, its defaults) on the first --seconds of
examples/speech.wav: first without a preview video, then with one, on our ZeroEGGS armature (drawn as a mannequin)
and, when the LaForge FBX is beside the checkout (or --character names one), on that character. The preview's cost
is the difference to the row without it; its rendering rate is the batch's own report (seconds per frame).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAFORGE = REPO.parent / "shared" / "zeggs" / "LaForgeFemale.fbx"
TARGET_S = 120.0  # 10 s of preview at 15 fps should take well under 2 minutes


def cut_speech(seconds: float, folder: Path) -> Path:
    """The first `seconds` of examples/speech.wav as a 16 kHz WAV."""
    import soundfile as sf

    sys.path.insert(0, str(REPO))
    from gesture_core.audio import SAMPLE_RATE, load_audio

    wave = load_audio(REPO / "examples" / "speech.wav")[: int(round(seconds * SAMPLE_RATE))]
    path = folder / f"speech_{seconds:g}s.wav"
    sf.write(path, wave, SAMPLE_RATE)
    return path


def run_batch(args: list[str]) -> tuple[float, str]:
    """Wall seconds and stdout of one batch process; exits on failure with its stderr."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "blender_addon.batch", *args], cwd=REPO, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if p.returncode != 0:
        sys.exit(f"batch failed ({p.returncode}): {p.stderr.strip()[-800:]}")
    return dt, p.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--character", default=str(LAFORGE) if LAFORGE.exists() else None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        wav = cut_speech(args.seconds, d)
        base = ["--audio", str(wav), "--style", str(REPO / "examples" / "style_oration.bvh"), "--seed", "0"]
        characters = [("ZeroEGGS armature (mannequin)", [])]
        if args.character:
            characters.append((Path(args.character).name, ["--character", args.character]))
        print(f"{args.seconds:g} s of speech, batch process wall time; preview = with video - without")
        for name, extra in characters:
            plain, _ = run_batch([*base, *extra, "--out", str(d / "plain.blend")])
            video, out = run_batch([*base, *extra, "--out", str(d / "video.blend"), "--preview-video", str(d / "v.mp4")])
            m = re.search(r"\((\d+) frames at .*?([\d.]+) s a frame", out)
            frames, per = (int(m.group(1)), float(m.group(2))) if m else (0, float("nan"))
            cost = video - plain
            print(f"{name:34s} without {plain:6.1f} s  with {video:6.1f} s  preview {cost:6.1f} s "
                  f"({frames} frames, {per:.2f} s a frame rendered; {cost / TARGET_S:.2f}x the 2-minute target, "
                  f"{(d / 'v.mp4').stat().st_size / 1e6:.1f} MB)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
