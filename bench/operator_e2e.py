"""Bench: the Generate operator end to end for 60 s of speech, headless (bpy module), by stage.

Run: .venv/bin/python bench/operator_e2e.py [--checkpoint C]  (default: the bundled model).
Stages, measured in one run: prepare (read the scene), generate (gesture_core in this thread),
apply (bulk keying on the main thread), and the whole operator call; plus the ratio of apply
to the whole, since only apply blocks Blender's UI when the worker thread does the rest.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import soundfile as sf  # noqa: E402

from blender_addon import armature, backend, compat, operators, preferences  # noqa: E402
from gesture_core.audio import load_audio  # noqa: E402

SECONDS = 60


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    args = ap.parse_args()
    ckpt = args.checkpoint or str(backend.default_checkpoint())
    tmp = Path(tempfile.mkdtemp())
    speech = load_audio(REPO / "examples" / "speech.wav")
    wav = tmp / "speech60.wav"
    sf.write(wav, np.resize(speech, SECONDS * 16000), 16000)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ctx = bpy.context
    scene = ctx.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    ob = armature.create_zeggs_armature(ctx)
    compat.new_sound_strip(scene, "speech", str(wav), 1, 1)
    kw = dict(armature=ob.name, audio_strip="speech", style={"kind": "BVH", "bvh": str(REPO / "examples" / "style_oration.bvh")},
              seed=0, checkpoint=ckpt)

    t0, c0 = time.perf_counter(), time.process_time()
    prepared = operators.prepare_job(ctx, **kw)
    t1 = time.perf_counter()
    runner = backend.Runner(prepared.job, preferences.backend_choice(ctx)).run_here()
    t2 = time.perf_counter()
    if runner.state != "done":
        raise SystemExit(f"generation failed: {runner.error}")
    made = operators.apply_result(ctx, prepared, runner.result)
    t3, c3 = time.perf_counter(), time.process_time()
    prepared.job.cleanup()
    keys = sum(len(fc.keyframe_points) for fc in compat.action_fcurves(made[0].action, made[0].slot))

    print(f"Generate operator, {SECONDS} s of speech, scene at 30 fps, {keys} keys, bpy {bpy.app.version_string}")
    print(f"{'stage':<22}{'wall s':>9}{'share':>8}")
    for name, dt in (("prepare", t1 - t0), ("generate (worker)", t2 - t1), ("apply (main thread)", t3 - t2)):
        print(f"{name:<22}{dt:>9.3f}{dt / (t3 - t0):>8.1%}")
    print(f"{'whole operator':<22}{t3 - t0:>9.3f}{1:>8.0%}   cpu {c3 - c0:.2f} s, real-time factor {(t3 - t0) / SECONDS:.2f}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
