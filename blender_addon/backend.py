"""Where generation runs, without any Blender code: the job, the worker, the two backends.

A `WorkerJob` is plain data (paths, NumPy motions, numbers) built on Blender's main thread; `run_job` turns it
into one Motion per take with pure gesture_core, calling progress(done, total) and polling cancel() between
diffusion steps. Two backends run it off the main thread:

- in-process: a thread in Blender's own Python, when torch imports there;
- subprocess: this very file run by another Python interpreter (chosen in the add-on preferences) as
  `python backend.py --worker JOB.json`; it streams JSON lines ({"event": "progress", ...}) on stdout,
  writes the motions to an .npz and ends with {"event": "done"} or {"event": "error", "message": ...}.
  A line "cancel" on its stdin stops it between diffusion steps.

This module must import without bpy and without torch (the subprocess and the panel both import it).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gesture_core.cores import share_cpu_cores
from gesture_core.errors import AudioError, Cancelled, CheckpointError, ConfigError, GestureError
from gesture_core.sampling import ModelSampling, SamplingOptions, check_blend_weight

share_cpu_cores()  # before torch loads, here or in the worker process (which inherits it): Blender is busy too

REQUIRED_MODULES = ("torch", "numpy", "soundfile", "librosa", "safetensors")
PIP_HINT = "pip install torch numpy soundfile librosa safetensors"


class BackendError(GestureError):
    """Generation could not run (no usable backend, or the worker process failed)."""


# --------------------------------------------------------------------------------------------- the job


@dataclass
class StyleSource:
    """One style: a BVH file, an already-read motion (e.g. from a Blender action) or a checkpoint label.

    frame_range = (start, end) in the clip's own frames, end exclusive, as `gesture generate --style-range`.
    """

    bvh: str | None = None
    motion: object | None = None  # gesture_core.motion.Motion
    label: str | None = None
    frame_range: tuple[int, int] | None = None
    name: str = "style"

    def __post_init__(self):
        if sum(x is not None for x in (self.bvh, self.motion, self.label)) != 1:
            raise ConfigError("a style needs exactly one of a BVH file, a motion or a label")


@dataclass
class WorkerJob:
    """Everything one generation needs, as plain data (no Blender objects)."""

    audio_path: str
    style: StyleSource
    seeds: list[int] = field(default_factory=lambda: [0])
    audio_offset: float = 0.0  # seconds into the file where the used audio starts
    audio_duration: float | None = None  # seconds of audio to use (None: to the end of the file)
    blend: StyleSource | None = None
    blend_weight: float = 0.5
    options: SamplingOptions = field(default_factory=SamplingOptions)  # None in a field: the checkpoint's
    first_pose: str | None = None
    checkpoint: str | None = None
    device: str = "cpu"
    audio_name: str = ""  # what the takes are named after (the strip or file name)
    temp_dir: str | None = None  # removed by `cleanup` (holds e.g. an unpacked sound)
    keep: object | None = None  # a take (Motion, 60 fps) to mend: only frames regenerate[0]..regenerate[1]-1 change
    regenerate: tuple[int, int] | None = None  # with keep: the take's 60 fps frames to make anew, end exclusive

    def cleanup(self) -> None:
        if self.temp_dir and os.path.isdir(self.temp_dir):
            shutil.rmtree(self.temp_dir, ignore_errors=True)
        self.temp_dir = None


def load_job_audio(job: WorkerJob) -> np.ndarray:
    """The 16 kHz mono waveform of the job's audio segment (AudioError when the segment is empty)."""
    from gesture_core import audio as audio_mod

    wave = audio_mod.load_audio(job.audio_path)
    sr = audio_mod.SAMPLE_RATE
    a = max(0, int(round(job.audio_offset * sr)))
    b = len(wave) if job.audio_duration is None else a + int(round(job.audio_duration * sr))
    if a >= len(wave) or b <= a:
        raise AudioError(
            job.audio_path,
            f"the used segment ({job.audio_offset:.3f} s + {job.audio_duration or 0:.3f} s) lies outside the "
            f"{len(wave) / sr:.3f} s of audio",
        )
    seg = wave[a:b]
    if b > len(wave):  # the strip runs past the end of the file: the rest is silence
        seg = np.concatenate([seg, np.zeros(b - len(wave), dtype=seg.dtype)])
    return seg


def _style_spec(src: StyleSource, loaded):
    """gesture_core StyleSpec for one source, built exactly as `gesture generate` builds it."""
    from gesture_core.generate import StyleSpec, load_style_motion

    if src.label is not None:
        loaded.label_embedding(src.label)  # ConfigError listing the known labels
        return StyleSpec(label=src.label)
    clip = src.bvh if src.bvh is not None else src.motion
    if src.bvh is not None and not Path(src.bvh).exists():
        raise ConfigError(f"{src.bvh}: style BVH does not exist")
    return StyleSpec(clip=load_style_motion(clip, src.frame_range, loaded.skeleton))


def check_job(job: WorkerJob, loaded):
    """Everything `run_job` needs, checked before any diffusion step: (wave, style spec, options resolved for the
    model, first pose)."""
    from gesture_core.bvh import read_bvh
    from gesture_core.generate import to_model_skeleton

    wave = load_job_audio(job)
    spec = _style_spec(job.style, loaded)
    if job.blend is not None:
        spec = spec.blended(_style_spec(job.blend, loaded), check_blend_weight(job.blend_weight))
    options = job.options.validate(loaded)
    first = None
    if job.first_pose:
        if not Path(job.first_pose).exists():
            raise ConfigError(f"{job.first_pose}: first-pose BVH does not exist")
        first = to_model_skeleton(read_bvh(job.first_pose), job.first_pose, loaded.skeleton)
    return wave, spec, options, first


def run_job(job: WorkerJob, progress=None, cancel=None) -> list:
    """One Motion (75 joints, 60 fps) per seed of the job; pure gesture_core, safe in any thread.

    progress(done, total) counts diffusion steps over all takes; cancel() -> True raises Cancelled between
    steps. The same job and seed give the same motion as `gesture generate` with the same flags.
    """
    from gesture_core.generate import generate_result, resolve_checkpoint, resolve_device

    if not job.seeds:
        raise ConfigError("at least one take is needed")
    device = resolve_device(job.device)
    loaded = resolve_checkpoint(job.checkpoint, device)
    wave, spec, options, first = check_job(job, loaded)
    if job.keep is not None:
        return [regenerate_job(job, loaded, wave, spec, options, progress, cancel, device)]
    n = len(job.seeds)
    motions = []
    for k, seed in enumerate(job.seeds):
        if cancel is not None and cancel():
            raise Cancelled("generation cancelled")

        def take_progress(done, total, _k=k):
            if progress is not None:
                progress(_k * total + done, n * total)

        result = generate_result(
            wave,
            spec,
            checkpoint=loaded,
            seed=int(seed),
            options=options,
            first_pose=first,
            progress=take_progress,
            cancel=cancel,
            device=device,
        )
        motions.append(result.motion)
    return motions


def regenerate_job(job: WorkerJob, loaded, wave, spec, options, progress=None, cancel=None, device=None):
    """The job's kept take with frames regenerate[0]..regenerate[1]-1 made anew with its first seed, as
    `gesture generate --keep --regenerate` makes them; the take is put on the model's skeleton first."""
    from gesture_core.motion import Motion
    from gesture_core.regenerate import regenerate_range

    if job.regenerate is None or job.first_pose:
        raise ConfigError("a take to mend needs the frames to regenerate, and no first pose")
    take = Motion.from_root(loaded.skeleton, job.keep.fps, job.keep.root_positions, job.keep.rotations)
    start, end = job.regenerate
    return regenerate_range(take, wave, spec, int(start), int(end), loaded, seed=int(job.seeds[0]), device=device,
                            options=options, progress=progress, cancel=cancel)


# ------------------------------------------------------------------------------------ serialising jobs


def _motion_arrays(prefix: str, m) -> dict:
    return {
        f"{prefix}positions": np.asarray(m.positions, np.float64),
        f"{prefix}rotations": np.asarray(m.rotations, np.float64),
        f"{prefix}fps": np.float64(m.fps),
        f"{prefix}skeleton": np.array(json.dumps(m.skeleton.to_dict())),
    }


def _motion_from(arrs, prefix: str):
    from gesture_core.motion import Motion
    from gesture_core.skeleton import Skeleton

    sk = Skeleton.from_dict(json.loads(str(arrs[f"{prefix}skeleton"])))
    return Motion(sk, float(arrs[f"{prefix}fps"]), arrs[f"{prefix}positions"], arrs[f"{prefix}rotations"])


def save_motions(path, motions) -> None:
    arrs = {"n": np.int64(len(motions))}
    for k, m in enumerate(motions):
        arrs.update(_motion_arrays(f"take{k}_", m))
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **arrs)
    os.replace(tmp, path)


def load_motions(path) -> list:
    with np.load(path, allow_pickle=False) as arrs:
        return [_motion_from(arrs, f"take{k}_") for k in range(int(arrs["n"]))]


def job_to_files(job: WorkerJob, folder) -> Path:
    """Write the job as JSON (+ an .npz for in-memory style motions) into folder; returns the JSON path."""
    folder = Path(folder)
    arrays = {}

    def style(src: StyleSource | None, key: str):
        if src is None:
            return None
        d = {
            "bvh": src.bvh,
            "label": src.label,
            "name": src.name,
            "frame_range": list(src.frame_range) if src.frame_range else None,
            "motion": None,
        }
        if src.motion is not None:
            arrays.update(_motion_arrays(f"{key}_", src.motion))
            d["motion"] = key
        return d

    d = {
        k: getattr(job, k)
        for k in ("audio_path", "seeds", "audio_offset", "audio_duration", "blend_weight", "first_pose",
                  "checkpoint", "device", "audio_name")
    }  # fmt: skip
    d["options"] = job.options.to_dict()
    d["style"] = style(job.style, "style")
    d["blend"] = style(job.blend, "blend")
    d["regenerate"] = list(job.regenerate) if job.regenerate is not None else None
    if job.keep is not None:
        arrays.update(_motion_arrays("keep_", job.keep))
    d["motions_npz"] = None
    if arrays:
        np.savez(folder / "job_motions.npz", **arrays)
        d["motions_npz"] = str(folder / "job_motions.npz")
    path = folder / "job.json"
    path.write_text(json.dumps(d))
    return path


def job_from_file(path) -> WorkerJob:
    d = json.loads(Path(path).read_text())
    arrs = np.load(d["motions_npz"], allow_pickle=False) if d.get("motions_npz") else None

    def style(s):
        if s is None:
            return None
        motion = _motion_from(arrs, f"{s['motion']}_") if s.get("motion") else None
        rng = tuple(s["frame_range"]) if s.get("frame_range") else None
        return StyleSource(bvh=s.get("bvh"), motion=motion, label=s.get("label"), frame_range=rng, name=s["name"])

    kw = {k: v for k, v in d.items() if k not in ("style", "blend", "motions_npz", "regenerate", "options")}
    job = WorkerJob(style=style(d["style"]), blend=style(d["blend"]), options=SamplingOptions.from_dict(d["options"]), **kw)
    if d.get("regenerate") is not None:
        job.regenerate = tuple(d["regenerate"])
        job.keep = _motion_from(arrs, "keep_")
    return job


# ------------------------------------------------------------------------------------- checkpoints


STYLE_MIN_FRAMES = 60  # gesture_core.generate.MIN_STYLE_FRAMES, repeated here so the panel needs no torch


def default_checkpoint() -> Path:
    """gesture_core.checkpoint.DEFAULT_CHECKPOINT, computed without importing torch (the panel may lack it)."""
    import gesture_core

    return Path(gesture_core.__file__).resolve().parent / "default_model" / "gesture_fast.safetensors"


def check_checkpoint(path) -> Path:
    """The checkpoint path if both of its files exist; CheckpointError naming the missing one otherwise."""
    p = Path(path) if path else default_checkpoint()
    if not p.is_file():
        if p.resolve() == default_checkpoint():
            raise CheckpointError(
                p, "the bundled model is not installed (file absent): set a checkpoint in the add-on preferences"
            )
        raise CheckpointError(p, "checkpoint file not found")
    sidecar = p.with_suffix(".json")
    if not sidecar.is_file():
        raise CheckpointError(sidecar, f"checkpoint JSON missing (expected beside {p.name})")
    return p


def _model_config(path, key: str, default, kind=lambda v: v):
    """One value of a checkpoint's model config, read from its JSON and converted by kind (so checks come before
    any work starts)."""
    sidecar = Path(path).with_suffix(".json")
    try:
        return kind(json.loads(sidecar.read_text()).get("config", {}).get(key, default))
    except (OSError, ValueError, AttributeError, TypeError) as e:
        raise CheckpointError(sidecar, f"checkpoint JSON unreadable: {e}") from None


def model_sampling(path) -> ModelSampling:
    """The checkpoint as SamplingOptions.validate sees it, read from its JSON without torch, so the options are
    checked before any work starts. Its recommendations are left out: loading checks those, and the worker
    resolves the options with them."""
    return ModelSampling(_model_config(path, "diffusion_steps", 1000, int), {}, str(path))


_SIDECARS: dict = {}  # (what, JSON path) -> (mtime, value): the panel redraws often, the JSON rarely changes


def _from_sidecar(path, what: str, read, fallback):
    """read(parsed JSON) of a checkpoint's sidecar (None: the bundled model's), or fallback when it is missing or
    unreadable (loading reports that); cached by mtime."""
    sidecar = Path(path).with_suffix(".json") if path else default_checkpoint().with_suffix(".json")
    try:
        mtime = sidecar.stat().st_mtime_ns
    except OSError:
        return fallback
    hit = _SIDECARS.get((what, str(sidecar)))
    if hit is None or hit[0] != mtime:
        try:
            value = read(json.loads(sidecar.read_text()))
        except (OSError, ValueError, AttributeError, TypeError):
            value = fallback
        hit = _SIDECARS[(what, str(sidecar))] = (mtime, value)
    return hit[1]


def checkpoint_recommendation(path, name: str):
    """What a checkpoint recommends for the sampling option `name` (guidance, end_t, retime, smooth), read from its
    JSON for the panel; the option's own "names none" value (gesture_core.sampling.OPTIONS) where it names none."""
    from gesture_core.sampling import OPTION

    o = OPTION[name]
    return o.type(_from_sidecar(path, name, lambda meta: o.type(meta.get("sampling", {}).get(name, o.unset)), o.unset))


def checkpoint_labels(path) -> list[str]:
    """Style labels stored in a checkpoint's JSON (empty when unreadable)."""
    return list(_from_sidecar(path, "labels", lambda meta: [str(x) for x in meta.get("labels", [])], []))


def check_audio_file(path) -> None:
    """AudioError unless the file exists and (when soundfile imports here) its header can be read."""
    if not path:
        raise AudioError(None, "no audio file given")
    p = Path(path)
    if not p.is_file():
        raise AudioError(p, "audio file not found")
    if p.stat().st_size == 0:
        raise AudioError(p, "audio file is empty (0 bytes)")
    try:
        import soundfile as sf
    except ImportError:  # the worker's interpreter reads it; its error comes back from there
        return
    try:
        info = sf.info(str(p))
    except Exception as e:
        raise AudioError(p, f"not an audio file soundfile can read ({' '.join(str(e).split())})") from None
    if info.frames <= 0:
        raise AudioError(p, "audio file holds no samples")


# --------------------------------------------------------------------------------------------- backends


def gesture_core_root() -> str:
    """The folder holding the gesture_core package (repo root, or the installed add-on's own folder)."""
    import gesture_core

    return str(Path(gesture_core.__file__).resolve().parent.parent)


def torch_in_process() -> tuple[bool, str]:
    """(usable, detail): whether generation can run in this Python (torch and the audio libraries import)."""
    import importlib.util

    missing = [m for m in REQUIRED_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        return False, f"{', '.join(missing)} not importable in {sys.executable or 'this Python'}"
    return True, "torch in this Python"


_PROBE_CACHE: dict = {}


def probe_interpreter(python: str, timeout: float = 60.0) -> tuple[bool, str]:
    """(usable, detail) for an external interpreter: can it import gesture_core's requirements?

    Cached per (path, mtime) so the panel can ask on every redraw.
    """
    if not python:
        return False, "no Python interpreter set in the add-on preferences"
    p = Path(python)
    if not p.is_file():
        return False, f"{python}: no such file"
    if not os.access(p, os.X_OK):
        return False, f"{python}: not executable"
    key = (str(p), p.stat().st_mtime_ns)
    if key in _PROBE_CACHE:
        return _PROBE_CACHE[key]
    code = (
        "import importlib.util, sys, json; "
        f"m=[n for n in {list(REQUIRED_MODULES)!r} if importlib.util.find_spec(n) is None]; "
        "print(json.dumps({'missing': m, 'version': list(sys.version_info[:2])}))"
    )
    try:
        out = subprocess.run([str(p), "-c", code], capture_output=True, text=True, timeout=timeout)
        info = json.loads(out.stdout.strip().splitlines()[-1])
    except (OSError, subprocess.SubprocessError, ValueError, IndexError) as e:
        res = (False, f"{python}: could not run it ({type(e).__name__}: {e})")
    else:
        if tuple(info["version"]) < (3, 10):
            res = (False, f"{python}: Python {'.'.join(map(str, info['version']))}, need 3.10 or newer")
        elif info["missing"]:
            res = (False, f"{python}: lacks {', '.join(info['missing'])} (run: {python} -m {PIP_HINT})")
        else:
            res = (True, f"subprocess: {python}")
    _PROBE_CACHE[key] = res
    return res


@dataclass
class BackendChoice:
    kind: str | None  # "in-process" | "subprocess" | None (nothing works)
    detail: str
    python: str | None = None

    @property
    def ok(self) -> bool:
        return self.kind is not None

    def advice(self) -> str:
        """What the user has to do when no backend works."""
        return (
            "torch does not import in Blender's Python: in Preferences > Add-ons > Speech Gestures set "
            "'Python interpreter' to a Python 3.10+ (e.g. a venv's bin/python) where you ran "
            f"'{PIP_HINT}'"
        )


def choose_backend(python: str | None = None, prefer_subprocess: bool = False) -> BackendChoice:
    """In-process when torch imports here; else the preferences' interpreter if it has what it needs."""
    ok, detail = torch_in_process()
    if ok and not (prefer_subprocess and python):
        return BackendChoice("in-process", detail)
    if python:
        ok2, detail2 = probe_interpreter(python)
        if ok2:
            return BackendChoice("subprocess", detail2, python)
        return BackendChoice(None, f"{detail}; {detail2}", python)
    return BackendChoice(None, detail)


class Runner:
    """A job running in a worker thread; the main thread polls `state`, `fraction`, `result`, `error`.

    state: "running" -> "done" | "cancelled" | "failed". The worker only writes plain attributes, so the
    main thread can read them at any time without locks (each assignment is atomic in CPython).
    """

    def __init__(self, job: WorkerJob, choice: BackendChoice):
        self.job, self.choice = job, choice
        self.state = "idle"
        self.done = 0
        self.total = 0
        self.result = None
        self.error: str | None = None
        self.error_type: str | None = None
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.started = 0.0

    @property
    def fraction(self) -> float:
        return self.done / self.total if self.total else 0.0

    @property
    def busy(self) -> bool:
        return self.state == "running"

    def cancel(self) -> None:
        self._cancel.set()

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def _progress(self, done, total):
        self.total, self.done = int(total), int(done)

    def start(self) -> Runner:
        if not self.choice.ok:
            raise BackendError(self.choice.advice())
        self.state = "running"
        self.started = time.monotonic()
        self._thread = threading.Thread(target=self._work, name="speech-gestures-worker", daemon=True)
        self._thread.start()
        return self

    def run_here(self) -> Runner:
        """Run synchronously in the calling thread (scripts, batch mode, tests)."""
        if not self.choice.ok:
            raise BackendError(self.choice.advice())
        self.state = "running"
        self._work()
        return self

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _work(self):
        try:
            if self.choice.kind == "subprocess":
                motions = run_subprocess(self.job, self.choice.python, self._progress, self.cancelled)
            else:
                motions = run_job(self.job, self._progress, self.cancelled)
        except Cancelled:
            self.state = "cancelled"
        except GestureError as e:
            self.error, self.error_type = " ".join(str(e).split()), type(e).__name__
            self.state = "failed"
        except Exception as e:  # an internal failure: still reported as one line, never a traceback in the UI
            self.error, self.error_type = (
                f"internal error: {type(e).__name__}: {' '.join(str(e).split())}",
                type(e).__name__,
            )
            self.state = "failed"
        else:
            self.result = motions
            self.state = "done"


def run_subprocess(job: WorkerJob, python: str, progress=None, cancel=None, timeout: float | None = None) -> list:
    """Run the job with another interpreter (see the module docstring); returns the motions."""
    folder = Path(tempfile.mkdtemp(prefix="speech_gestures_job_"))
    try:
        job_path = job_to_files(job, folder)
        out = folder / "result.npz"
        env = dict(os.environ)
        root = gesture_core_root()
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env.pop("PYTHONHOME", None)  # Blender's own PYTHONHOME must not leak into another interpreter
        cmd = [python, str(Path(__file__).resolve()), "--worker", str(job_path), "--out", str(out)]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env, bufsize=1)  # fmt: skip
        err_lines: list[str] = []
        drain = threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True)
        drain.start()
        stop = threading.Event()

        def watch_cancel():
            while not stop.wait(0.05):
                if cancel is not None and cancel():
                    try:
                        proc.stdin.write("cancel\n")
                        proc.stdin.flush()
                    except (OSError, ValueError):
                        pass
                    if stop.wait(10.0):
                        return
                    proc.kill()
                    return

        watcher = threading.Thread(target=watch_cancel, daemon=True)
        watcher.start()
        final = None
        try:
            for line in proc.stdout:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue  # stray prints from libraries
                if msg.get("event") == "progress" and progress is not None:
                    progress(int(msg["done"]), int(msg["total"]))
                elif msg.get("event") in ("done", "error", "cancelled"):
                    final = msg
            proc.wait(timeout)
        finally:
            stop.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        drain.join(1.0)
        if final is None:
            if cancel is not None and cancel():
                raise Cancelled("generation cancelled")
            tail = " | ".join(s.strip() for s in err_lines[-3:] if s.strip()) or f"exit code {proc.returncode}"
            raise BackendError(f"the worker process ({python}) stopped without a result: {tail}")
        if final["event"] == "cancelled":
            raise Cancelled("generation cancelled")
        if final["event"] == "error":
            raise BackendError(final["message"])
        return load_motions(out)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# ------------------------------------------------------------------------------- the subprocess side


def _emit(**msg) -> None:
    sys.stdout.write(json.dumps(msg) + "\n")
    sys.stdout.flush()


def worker_main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Speech Gestures generation worker (run by the Blender add-on)")
    ap.add_argument("--worker", required=True, help="job JSON written by job_to_files")
    ap.add_argument("--out", required=True, help="where the motions (.npz) go")
    args = ap.parse_args(argv)
    flag = threading.Event()

    def read_stdin():
        for line in sys.stdin:
            if line.strip() == "cancel":
                flag.set()
                return

    threading.Thread(target=read_stdin, daemon=True).start()
    last = [0.0]

    def progress(done, total):
        now = time.monotonic()
        if now - last[0] > 0.05 or done == total:
            last[0] = now
            _emit(event="progress", done=done, total=total)

    try:
        job = job_from_file(args.worker)
        motions = run_job(job, progress, flag.is_set)
        save_motions(args.out, motions)
    except Cancelled:
        _emit(event="cancelled")
        return 130
    except GestureError as e:
        _emit(event="error", type=type(e).__name__, message=" ".join(str(e).split()))
        return 2
    except Exception as e:
        _emit(event="error", type=type(e).__name__, message=f"internal error: {type(e).__name__}: {e}")
        return 1
    _emit(event="done", result=args.out)
    return 0


if __name__ == "__main__":
    sys.exit(worker_main())
