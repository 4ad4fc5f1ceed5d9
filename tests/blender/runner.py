"""Run a Blender script in a fresh interpreter (the current one), so pytest itself never imports bpy.

Why a subprocess: bpy 4.5 hangs at exit while a script-defined class stays registered, and one
bpy session per test keeps the scenes independent. The script prints one line
`RESULT <json>`; run_blender returns that object.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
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
