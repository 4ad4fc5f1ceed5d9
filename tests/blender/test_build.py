"""build_addon.py: the legacy zip and the extension zip install into a clean headless Blender and generate.

The Blender process gets no repo on its path, so everything it runs comes from the installed package.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from .runner import REPO, audio_mode, require_bpy
from .test_ui_ops import assets  # noqa: F401  (fixture)

pytestmark = pytest.mark.blender

INSTALL = """
import json, os, sys
import numpy as np
import bpy
PARAMS = json.loads(os.environ["SG_PARAMS"])
def emit(obj):
    print("RESULT " + json.dumps(obj), flush=True)
bpy.ops.wm.read_factory_settings(use_empty=True)
if PARAMS["kind"] == "addon":
    bpy.ops.preferences.addon_install(filepath=PARAMS["zip"], overwrite=True)
    bpy.ops.preferences.addon_enable(module="speech_gestures")
    modname = "speech_gestures"
else:
    bpy.ops.extensions.package_install_files(filepath=PARAMS["zip"], repo="user_default", enable_on_install=True)
    modname = "bl_ext.user_default.speech_gestures"
import importlib
mod = importlib.import_module(modname)
import gesture_core
ops = importlib.import_module(modname + ".operators")
compat = importlib.import_module(modname + ".compat")
ctx = bpy.context
bpy.ops.gesture.add_zeggs_armature()
ob = ctx.active_object
s = ctx.scene.gesture_settings
if PARAMS["audio"] == "STRIP":
    compat.new_sound_strip(ctx.scene, "Speech", PARAMS["wav"], 1, 1)
else:  # a bpy without Audaspace (the PyPI 4.2 module): the audio file itself
    s.audio_source, s.audio_file, s.audio_start = "FILE", PARAMS["wav"], 1
s.style_source = "LABEL"
s.style_label = PARAMS["label"]
res = sorted(bpy.ops.gesture.generate())
act = ob.animation_data.action
fcs = compat.action_fcurves(act, ob=ob)
emit({"res": res, "n_fc": len(fcs), "n_keys": len(fcs[0].keyframe_points), "strip_lens": [st.frame_final_duration for st in compat.sequencer_strips(ctx.scene)],
      "addon_file": mod.__file__, "core_file": gesture_core.__file__, "user": os.environ["BLENDER_USER_RESOURCES"],
      "panel": hasattr(bpy.types, "GESTURE_PT_main"), "prefs": ctx.preferences.addons.get(modname) is not None})
if PARAMS["kind"] == "addon":
    bpy.ops.preferences.addon_disable(module=modname)
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    sys.path.insert(0, str(REPO))
    import build_addon

    dist = tmp_path_factory.mktemp("dist")
    return build_addon.build(dist)


def test_zip_layouts(built):
    with zipfile.ZipFile(built["addon"]) as zf:
        names = set(zf.namelist())
    assert "speech_gestures/__init__.py" in names and "speech_gestures/vendor/gesture_core/generate.py" in names
    assert "speech_gestures/vendor/gesture_core/data/zeggs_skeleton.json" in names
    assert not any("__pycache__" in n for n in names)
    with zipfile.ZipFile(built["extension"]) as zf:
        names = set(zf.namelist())
        init = zf.read("__init__.py").decode()
    assert "blender_manifest.toml" in names and "vendor/gesture_core/checkpoint.py" in names
    assert "_VENDOR_DIR" in init and init.index("from __future__") < init.index("_VENDOR_DIR")


def test_wheels_are_listed_in_the_manifest(tmp_path):
    sys.path.insert(0, str(REPO))
    import build_addon

    wheels = tmp_path / "wheels"
    wheels.mkdir()
    (wheels / "torch-2.0.0-cp311-cp311-linux_x86_64.whl").write_bytes(b"PK\x05\x06" + b"\0" * 18)
    out = build_addon.build(tmp_path / "dist", wheels)
    with zipfile.ZipFile(out["extension"]) as zf:
        manifest = zf.read("blender_manifest.toml").decode()
        assert "wheels/torch-2.0.0-cp311-cp311-linux_x86_64.whl" in zf.namelist()
    import tomllib

    data = tomllib.loads(manifest)
    assert data["wheels"] == ["./wheels/torch-2.0.0-cp311-cp311-linux_x86_64.whl"]
    assert data["id"] == "speech_gestures" and "permissions" in data


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["addon", "extension"])
def test_install_enable_generate(built, assets, tmp_path, kind):  # noqa: F811
    require_bpy()
    from gesture_core.checkpoint import read_checkpoint_json

    label = read_checkpoint_json(assets["ckpt"])["labels"][0]
    user = tmp_path / "user"
    user.mkdir()
    script = tmp_path / "install.py"
    script.write_text(textwrap.dedent(INSTALL))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(BLENDER_USER_RESOURCES=str(user), SPEECH_GESTURES_CHECKPOINT=assets["ckpt"],
               SG_PARAMS=json.dumps({"kind": kind, "zip": str(built[kind]), "wav": assets["wav"], "label": label,
                                   "audio": audio_mode()}))  # fmt: skip
    proc = subprocess.run([sys.executable, str(script)], cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, (proc.stdout + proc.stderr)[-3000:]
    out = json.loads(lines[-1][7:])
    assert out["res"] == ["FINISHED"]
    assert out["n_fc"] == 75 * 4 + 3 and out["n_keys"] == 48  # 2 s of speech at the factory 24 fps
    assert out["strip_lens"] == ([48] if audio_mode() == "STRIP" else [])
    assert out["addon_file"].startswith(str(user)) and out["core_file"].startswith(str(user))
    assert Path(out["core_file"]).parent.parent.name == "vendor"
    assert out["panel"] and out["prefs"]
