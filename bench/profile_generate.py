"""Where the time of `gesture generate` goes: the bundled model at its defaults on 60 s of speech, by stage.

Run: .venv/bin/python bench/profile_generate.py [--seconds 60] [--threads N]
One process, as `gesture generate` runs: imports and checkpoint loading are timed first, then the first generation
runs under cProfile (no warm-up, so what it imports or sets up on first use counts, as it does for users), and each
stage is the cumulative time of the function that does it (nested stages are indented and counted inside their
parent); modules first imported during it are listed. Guidance's share is measured side by side, unprofiled and
warm: the same generation with guidance 1 (one denoiser pass per step instead of two) against the defaults.
Shares are of the whole process's wall time.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (label, depth, "module:qualified name"): the function that does each stage
STAGES = [
    ("audio features (per window)", 0, "gesture_core.generate:_AudioSource.window"),
    ("style embedding", 0, "gesture_core.generate:style_embedding"),
    ("conditions (audio encoder, fusion)", 0, "gesture_core.generate:_window_conditions"),
    ("sampler (all steps)", 0, "gesture_core.diffusion:GaussianDiffusion.sample"),
    ("denoiser passes", 1, "gesture_core.models.gesture_model:GestureModel.predict"),
    ("DiT (blocks and output filter)", 2, "gesture_core.models.dit:GestureDiT.forward"),
    ("prior's output filter", 3, "gesture_core.models.prior:SpectralPrior.output_filter"),
    ("prior's Wiener estimate", 2, "gesture_core.models.prior:SpectralPrior.wiener"),
    ("smoothing", 0, "gesture_core.features:smooth_over_time"),
    ("features -> motion (root, FK)", 0, "gesture_core.features:features_to_motion"),
    ("retiming onto the speech", 0, "gesture_core.rhythm:retime_to_speech"),
    ("writing the BVH", 0, "gesture_core.bvh:write_bvh"),
]


def cumulative(stats: pstats.Stats, where: str) -> float:
    """Cumulative seconds of the function named "module:qualname" (matched by its code object's file and line)."""
    import importlib
    import inspect

    module, qualname = where.split(":")
    fn = importlib.import_module(module)
    for part in qualname.split("."):
        fn = getattr(fn, part)
    code = inspect.unwrap(fn).__code__  # past decorators such as torch.no_grad
    return sum(v[3] for (f, line, name), v in stats.stats.items()
               if name == code.co_name and line == code.co_firstlineno and os.path.samefile(f, code.co_filename))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    sys.path.insert(0, str(REPO))
    import numpy as np
    import torch

    from gesture_core.audio import SAMPLE_RATE, load_audio
    from gesture_core.bvh import read_bvh, write_bvh
    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.generate import StyleSpec, generate_result

    if args.threads:
        torch.set_num_threads(args.threads)
    t_import = time.perf_counter() - t_start
    t = time.perf_counter()
    loaded = load_checkpoint(None)
    t_load = time.perf_counter() - t
    one = load_audio(REPO / "examples" / "speech.wav")
    n = int(round(args.seconds * SAMPLE_RATE))
    wave = np.tile(one, n // len(one) + 1)[:n]
    style = StyleSpec(clip=read_bvh(REPO / "examples" / "style_oration.bvh"))
    before = set(sys.modules)
    with tempfile.TemporaryDirectory() as d:
        prof = cProfile.Profile()
        t = time.perf_counter()
        prof.enable()
        r = generate_result(wave, style, loaded, seed=0)
        write_bvh(r.motion, Path(d) / "take.bvh")
        prof.disable()
        t_gen = time.perf_counter() - t
    late = sorted({m.split(".")[0] for m in set(sys.modules) - before})
    t = time.perf_counter()
    generate_result(wave, style, loaded, seed=0, guidance=1.0)
    t_unguided = time.perf_counter() - t
    t = time.perf_counter()
    generate_result(wave, style, loaded, seed=0)
    t_warm = time.perf_counter() - t
    total = t_import + t_load + t_gen
    stats = pstats.Stats(prof)
    print(f"{args.seconds:g} s of speech, bundled model at its defaults ({loaded.sampling}), "
          f"{torch.get_num_threads()} torch thread(s); profiled generation {t_gen:.2f} s "
          f"(cProfile adds a little)")
    print(f"{'stage':44s} {'seconds':>8s} {'share':>6s}")
    print(f"{'imports (torch, gesture_core)':44s} {t_import:8.2f} {t_import / total:6.1%}")
    print(f"{'checkpoint load':44s} {t_load:8.2f} {t_load / total:6.1%}")
    for label, depth, where in STAGES:
        s = cumulative(stats, where)
        print(f"{'  ' * depth + label:44s} {s:8.2f} {s / total:6.1%}")
    print(f"{'whole (imports + load + generation + write)':44s} {total:8.2f}  "
          f"= {args.seconds / total:.1f}x real time")
    print(f"packages first imported during the generation: {', '.join(late) or 'none'}")
    print(f"guidance side by side (warm, not profiled): generation at the defaults {t_warm:.2f} s, with guidance 1 "
          f"{t_unguided:.2f} s: guidance costs about {max(t_warm - t_unguided, 0) / total:.0%} of the whole")
    return 0


if __name__ == "__main__":
    sys.exit(main())
