"""Run a Blender script in a fresh interpreter (the current one), so pytest itself never imports bpy.

Why a subprocess: bpy 4.5 hangs at exit while a script-defined class stays registered, and one
bpy session per test keeps the scenes independent. The script prints one line
`RESULT <json>`; run_blender returns that object.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

PRELUDE = """
import json, sys
import numpy as np
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
def emit(obj):
    print("RESULT " + json.dumps(obj), flush=True)
"""


def bpy_available() -> bool:
    return importlib.util.find_spec("bpy") is not None


def require_bpy():
    if not bpy_available():
        pytest.skip(f"bpy is not importable by {sys.executable} (install bpy==4.5.15 or use .venv-blender5)")


PROBE_SOUND = """
import json, os, struct, wave
import bpy
from blender_addon import compat
bpy.ops.wm.read_factory_settings(use_empty=True)
wav = os.path.abspath("probe.wav")
with wave.open(wav, "wb") as w:
    w.setnchannels(1); w.setsampwidth(2); w.setframerate(16000)
    w.writeframes(struct.pack("<1600h", *([0] * 1600)))
try:
    compat.new_sound_strip(bpy.data.scenes.new("probe"), "probe", wav, 1, 1)
    err = None
except RuntimeError as e:
    err = " ".join(str(e).split())
print("RESULT " + json.dumps({"version": bpy.app.version_string, "error": err,
                              "build_option": bool(bpy.app.build_options.audaspace)}), flush=True)
"""


@functools.cache
def sound_strip_probe() -> dict:
    """Try once per session, in a scratch scene, to add a sound strip: {"version", "error", "build_option"}."""
    require_bpy()
    with tempfile.TemporaryDirectory(prefix="bpy_sound_probe_") as tmp:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
                   BLENDER_USER_RESOURCES=tmp)
        proc = subprocess.run([sys.executable, "-c", PROBE_SOUND], cwd=tmp, env=env, capture_output=True, text=True,
                              timeout=120)  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise AssertionError(f"sound strip probe failed (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"[-3000:])
    return json.loads(lines[-1][len("RESULT ") :])


def sound_strip_skip_reason() -> str | None:
    """None when this bpy can add sound strips, else why it cannot (the skip reason of tests that need one)."""
    probe = sound_strip_probe()
    if probe["error"] is None:
        return None
    why = ("the PyPI bpy 4.2 module is built without Audaspace (Blender 4.2 itself has it)"
           if probe["version"].startswith("4.2") else "this bpy build has no Audaspace")
    return (f"needs a sound strip: bpy {probe['version']} cannot add one ({probe['error']!r}, "
            f"bpy.app.build_options.audaspace={probe['build_option']}); {why}")


def require_sound_strips():
    """Skip the calling test when this bpy module cannot add Video Sequencer sound strips."""
    reason = sound_strip_skip_reason()
    if reason:
        pytest.skip(reason)


def audio_mode() -> str:
    """Audio source for tests where it is incidental: a sound strip where possible, else an audio file."""
    return "STRIP" if sound_strip_skip_reason() is None else "FILE"


def run_blender(body: str, tmp_path: Path, timeout: float = 180, **params) -> dict:
    """Run PRELUDE + body with `PARAMS` (a dict of params) defined; return the emitted result."""
    require_bpy()
    script = tmp_path / "blender_script.py"
    script.write_text(PRELUDE + f"PARAMS = json.loads({json.dumps(json.dumps(params))})\n" + textwrap.dedent(body))
    env = dict(os.environ)
    user = tmp_path / "blender_user"
    user.mkdir(exist_ok=True)
    env["BLENDER_USER_RESOURCES"] = str(user)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=timeout
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = "\n".join((proc.stdout + "\n" + proc.stderr).splitlines()[-40:])
        raise AssertionError(f"Blender script failed (rc {proc.returncode}):\n{tail}")
    return json.loads(lines[-1][len("RESULT ") :])
