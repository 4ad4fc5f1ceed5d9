"""Generation speed: preset x sampler x steps x guidance -> seconds per 60 s of audio, real-time factor, peak memory.

Run: .venv/bin/python bench/generate.py [--quick] [--threads N]   (N torch threads per row, default 1: on a
2-core machine shared with anything else, 2 OpenMP threads spin at barriers and run several times slower)
Then, as users run it: the whole `gesture generate` process on 60 s of speech with the bundled model's defaults
(default threads, and one thread), on a quiet machine and while another process keeps every core busy, beside
the spinning OpenMP policy that was torch's default; and the Blender add-on's Generate operator
(bench/operator_e2e.py). Where CUDA is present, GPU rows follow the CPU ones (the bundled model's defaults, the paper preset with dpmpp-12
and with every one of DDPM's 1000 steps); their peak memory is the GPU's (torch.cuda.max_memory_allocated).

Random-weight models (speed does not depend on training), style from a stored label embedding, CPU. Preset
"bundled" is the architecture of the bundled model (the config in its checkpoint JSON). cfg = style guidance:
!= 1 is one more denoiser pass per step. retime = seconds of retiming onto the speech
(gesture_core.rhythm, after sampling; 0 = off).
Every row runs in a fresh process: one warm-up window first (imports, allocator, mel basis), then the timed
clip. Peak memory = increase of the process's peak RSS (resource.getrusage ru_maxrss, after minus before the
timed run), i.e. what the timed generation needed beyond the warm-up. Rows marked "scaled" were timed on a
shorter clip and scaled by the number of windows a 60 s clip needs (cost is linear in windows: each is
encoded once and denoised at every step); DDPM with all 1000 steps is measured that way, and so is the paper
preset.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SECONDS = 60.0
# (preset, sampler, steps, style guidance, seconds actually generated; < 60 = scaled by windows
# [, retime seconds])
ROWS = [
    ("fast", "dpmpp", 8, 1.0, 60.0),
    ("fast", "dpmpp", 12, 1.0, 60.0),
    ("fast", "dpmpp", 20, 1.0, 60.0),
    ("fast", "dpmpp", 12, 2.0, 60.0),
    ("fast", "ddim", 50, 1.0, 60.0),
    ("fast", "ddpm", 1000, 1.0, 5.0),
    ("bundled", "dpmpp", 12, 1.0, 60.0),
    ("bundled", "dpmpp", 12, 2.0, 60.0),
    ("bundled", "dpmpp", 12, 2.0, 60.0, 0.25),  # the bundled model's defaults (its JSON's sampling)
    ("bundled", "dpmpp", 8, 2.0, 60.0),
    ("paper", "dpmpp", 12, 1.0, 10.0),
    ("paper", "dpmpp", 20, 1.0, 10.0),
]
QUICK_ROWS = [("fast", "dpmpp", 12, 1.0, 60.0), ("fast", "ddpm", 1000, 1.0, 3.0),
              ("bundled", "dpmpp", 12, 1.0, 60.0), ("bundled", "dpmpp", 12, 2.0, 60.0),
              ("bundled", "dpmpp", 12, 2.0, 60.0, 0.25), ("paper", "dpmpp", 12, 1.0, 10.0)]
GPU_ROWS = [("bundled", "dpmpp", 12, 2.0, 60.0, 0.25), ("fast", "ddpm", 1000, 1.0, 20.0),
            ("paper", "dpmpp", 12, 1.0, 60.0), ("paper", "ddpm", 1000, 1.0, 20.0)]


def model_config(preset: str):
    """ModelConfig of a named preset, or of the bundled model ("bundled", read from its checkpoint JSON)."""
    from gesture_core.checkpoint import DEFAULT_CHECKPOINT
    from gesture_core.models.gesture_model import ModelConfig

    if preset != "bundled":
        return ModelConfig.preset(preset)
    d = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["config"]
    return ModelConfig.from_checkpoint_dict(d)


def child(preset: str, sampler: str, steps: int, guidance: float, seconds: float,
          retime: float = 0.0) -> dict:
    import numpy as np
    import torch

    from gesture_core.checkpoint import LoadedModel
    from gesture_core.features import FeatureStats
    from gesture_core.generate import StyleSpec, generate_result, join_frames, window_starts
    from gesture_core.models.gesture_model import GestureModel
    from gesture_core.skeleton import zeggs

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "1")))
    device = os.environ.get("BENCH_DEVICE", "cpu")
    torch.manual_seed(0)
    cfg = model_config(preset)
    model = GestureModel(cfg)
    with torch.no_grad():  # adaLN-Zero starts at zero; perturb so the network does real work
        for p in model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    model.eval()
    loaded = LoadedModel(
        model, cfg, FeatureStats(np.zeros(cfg.pose_dim), np.ones(cfg.pose_dim)), zeggs(), ["Neutral"],
        torch.randn(1, cfg.style_width), training_info={"preset": preset},
    ).to(torch.device(device))  # fmt: skip
    rng = np.random.default_rng(0)
    style = StyleSpec(label="Neutral")

    def wave(sec):
        return (0.1 * rng.standard_normal(int(sec * 16000))).astype(np.float32)

    generate_result(wave(cfg.window / 60), style, checkpoint=loaded, sampler=sampler, steps=min(steps, 20),
                    guidance=guidance, retime=retime)  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    w = wave(seconds)
    t0 = time.perf_counter()
    r = generate_result(w, style, checkpoint=loaded, sampler=sampler, steps=steps, guidance=guidance,
                        retime=retime)
    if device == "cuda":
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device == "cuda":  # the GPU's peak, not the host's
        before, after = 0, torch.cuda.max_memory_allocated() / 1024
    n_win = len(r.windows)
    n_win_60 = len(window_starts(round(SECONDS * 60), cfg.window, join_frames(cfg.window)))
    per60 = dt / n_win * n_win_60 if seconds < SECONDS else dt * SECONDS / seconds
    return {
        "preset": preset, "sampler": sampler, "steps": steps, "guidance": guidance,
        "retime": retime, "seconds": seconds,
        "windows": n_win, "windows_60": n_win_60, "time": dt, "per60": per60, "rss_mib": (after - before) / 1024,
        "params": sum(p.numel() for p in model.parameters()), "threads": torch.get_num_threads(), "device": device,
    }  # fmt: skip


def busy_cores() -> subprocess.Popen:
    """Another process that keeps every core busy (float matmuls on all threads), as Blender or a second job does."""
    code = "import torch\nx = torch.randn(512, 512)\nwhile True:\n    x = torch.tanh(x @ x)\n"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def as_users_run_it() -> list[tuple[str, float]]:
    """(case, wall seconds) of the whole `gesture generate` process for 60 s of speech, and of the add-on operator."""
    import tempfile

    import numpy as np
    import soundfile as sf

    from gesture_core.audio import load_audio

    tmp = Path(tempfile.mkdtemp())
    wav = tmp / "speech60.wav"
    sf.write(wav, np.resize(load_audio(REPO / "examples" / "speech.wav"), int(SECONDS * 16000)), 16000)
    cmd = [sys.executable, "-m", "gesture_core", "generate", "--audio", str(wav), "--style",
           str(REPO / "examples" / "style_oration.bvh"), "--out", str(tmp / "take.bvh"), "--quiet"]  # fmt: skip
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "BENCH_THREADS")}
    cases = [("defaults, quiet machine", {}, False), ("1 thread, quiet machine", {"OMP_NUM_THREADS": "1"}, False),
             ("defaults, cores busy", {}, True), ("1 thread, cores busy", {"OMP_NUM_THREADS": "1"}, True),
             ("spinning OpenMP (OMP_WAIT_POLICY=ACTIVE), cores busy", {"OMP_WAIT_POLICY": "ACTIVE"}, True)]  # fmt: skip
    out = []
    for name, env, busy in cases:
        other = busy_cores() if busy else None
        try:
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, env={**base, **env, "PYTHONPATH": str(REPO)}, capture_output=True)
            out.append((name, time.perf_counter() - t0))
        finally:
            if other is not None:
                other.kill()
                other.wait()
        print(f"  done: {name}: {out[-1][1]:.1f} s", file=sys.stderr)
    op = subprocess.run([sys.executable, str(REPO / "bench" / "operator_e2e.py")], capture_output=True, text=True,
                        env={**base, "PYTHONPATH": str(REPO)})  # fmt: skip
    line = next((x for x in op.stdout.splitlines() if x.startswith("whole operator")), None)
    if line is not None:
        out.append(("Blender Generate operator, quiet machine (bpy module)", float(line.split()[2])))
    else:
        print(f"operator bench failed: {op.stderr[-1000:]}", file=sys.stderr)
    return out


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        p, s, k, g, sec, rt = sys.argv[2:8]
        print("RESULT " + json.dumps(child(p, s, int(k), float(g), float(sec), float(rt))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few rows only")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per row (default 1)")
    ap.add_argument("--no-users", action="store_true", help="skip the whole-process and add-on timings")
    args = ap.parse_args()
    import torch

    rows = [(r, "cpu") for r in (QUICK_ROWS if args.quick else ROWS)]
    if torch.cuda.is_available():
        rows += [(r, "cuda") for r in GPU_ROWS]
    threads = str(args.threads)
    results = []
    for (preset, sampler, steps, guidance, seconds, *rest), device in rows:
        retime = rest[0] if rest else 0.0
        cmd = [sys.executable, __file__, "--child", preset, sampler, str(steps), str(guidance),
               str(seconds), str(retime)]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(REPO), "BENCH_THREADS": threads, "BENCH_DEVICE": device}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env)
        line = next((x for x in out.stdout.splitlines() if x.startswith("RESULT ")), None)
        if line is None:
            print(f"row {preset}/{sampler}/{steps} failed:\n{out.stderr[-2000:]}", file=sys.stderr)
            return 1
        results.append(json.loads(line[7:]))
        print(f"  done {preset} {sampler} {steps} on {device}: {results[-1]['per60']:.2f} s / 60 s", file=sys.stderr)
    ref = {(r["preset"], r["device"]): r["per60"] for r in results if r["sampler"] == "ddpm" and r["steps"] == 1000}
    fast_ddpm = ref.get(("fast", "cpu"))
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"\nGeneration speed on this machine ({os.cpu_count()} CPUs, torch threads {results[0]['threads']}, "
          f"load average now {load}: other processes share these cores, so times are upper bounds),")
    print("random-weight models, one label style, seconds per 60 s of audio (RTF = generation time / audio time)")
    print("peak mem = ru_maxrss increase during the timed run (fresh process, after one warm-up window)\n")
    gpu = f", GPU rows on {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    print(f"CPU rows on {os.cpu_count()} CPUs{gpu}\n")
    hdr = f"{'device':<6} {'preset':<7} {'params':>7} {'sampler':<7} {'steps':>5} {'cfg':>4} {'retime':>6} {'s/60s audio':>11} {'RTF':>6} " \
          f"{'peak mem':>9} {'vs DDPM-1000':>12}  note"  # fmt: skip
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        base = ref.get((r["preset"], r["device"]), ref.get(("fast", r["device"]), fast_ddpm))
        speed = base / r["per60"] if base else math.nan
        note = ""
        if r["seconds"] < SECONDS:
            note = f"scaled: {r['seconds']:g} s = {r['windows']} windows timed, x {r['windows_60']}/{r['windows']}"
        if (r["preset"], r["device"]) not in ref and base:
            note += (", " if note else "") + "speed-up vs fast DDPM-1000"
        print(f"{r['device']:<6} {r['preset']:<7} {r['params'] / 1e6:>6.1f}M {r['sampler']:<7} {r['steps']:>5} {r['guidance']:>4g} "
              f"{r['retime']:>6g} "
              f"{r['per60']:>11.2f} {r['per60'] / SECONDS:>6.3f} {r['rss_mib']:>7.0f}Mi {speed:>11.0f}x  {note}")  # fmt: skip
    fast_few = [r for r in results if r["preset"] == "fast" and r["sampler"] == "dpmpp" and r["steps"] == 12
                and r["device"] == "cpu"
                and r["guidance"] == 1 and not r["retime"]]
    if fast_few:
        ok = fast_few[0]["per60"] <= 6.0
        print(f"\nfloor (fast + dpmpp-12, 60 s of audio in <= 6 s): {'PASS' if ok else 'FAIL'} ({fast_few[0]['per60']:.2f} s)")
    if not args.no_users:
        users = as_users_run_it()
        print(f"\nAs users run it: 60 s of speech, the bundled model's defaults, whole process ({os.cpu_count()} CPUs)")
        one = dict(users).get("1 thread, cores busy")
        for name, dt in users:
            vs = f"   {one / dt:.2f}x one thread's speed on busy cores" if one and "busy" in name else ""
            print(f"  {name:<55} {dt:>6.1f} s  {SECONDS / dt:>5.1f}x real time{vs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
