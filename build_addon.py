"""Build the installable Blender packages into dist/:

- speech_gestures-<version>-addon.zip: a legacy add-on (folder speech_gestures/ inside the zip), for
  Preferences > Add-ons > Install from Disk (any Blender 4.2+);
- speech_gestures-<version>-extension.zip: a 4.2+ extension (blender_manifest.toml at the zip root), for
  Preferences > Get Extensions > Install from Disk; `--wheels DIR` bundles the platform wheels found in DIR
  (torch and what it needs) and lists them in the manifest's `wheels`.

Both carry the blender_addon code plus gesture_core vendored under vendor/ (with the bundled model files
in gesture_core/default_model/ when they exist). gesture_core imports itself absolutely, so the packaged
__init__.py gets a few lines that put vendor/ on sys.path; a repo checkout needs none of that because
gesture_core sits beside blender_addon.

    python build_addon.py [--dist DIR] [--wheels DIR]
"""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent
ADDON_SRC = REPO / "blender_addon"
CORE_SRC = REPO / "gesture_core"
PACKAGE = "speech_gestures"
VENDOR = "vendor"
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".ruff_cache"}
SKIP_SUFFIXES = {".pyc", ".pyo", ".tmp"}

VENDOR_SNIPPET = '''
# --- added by build_addon.py: the vendored gesture_core lives in vendor/ beside this file
import os as _os
import sys as _sys

_VENDOR_DIR = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "vendor")
if _os.path.isdir(_VENDOR_DIR) and _VENDOR_DIR not in _sys.path:
    _sys.path.insert(0, _VENDOR_DIR)
# ---
'''


def version() -> str:
    text = (ADDON_SRC / "blender_manifest.toml").read_text()
    m = re.search(r'^version\s*=\s*"([^"]+)"', text, re.MULTILINE)
    return m.group(1) if m else "0.0.0"


def _files(root: Path):
    for p in sorted(root.rglob("*")):
        if p.is_file() and not (set(p.relative_to(root).parts) & SKIP_DIRS) and p.suffix not in SKIP_SUFFIXES:
            yield p


def patched_init() -> str:
    """The add-on's __init__.py with the vendor/ sys.path lines after the __future__ import."""
    text = (ADDON_SRC / "__init__.py").read_text()
    marker = "from __future__ import annotations\n"
    if marker in text:
        return text.replace(marker, marker + VENDOR_SNIPPET, 1)
    return VENDOR_SNIPPET.lstrip() + text


def manifest_with_wheels(wheels: list[str]) -> str:
    """blender_manifest.toml with a top-level `wheels = [...]` (inserted before the first [table])."""
    text = (ADDON_SRC / "blender_manifest.toml").read_text()
    if not wheels:
        return text
    text = re.sub(r"^wheels\s*=.*$\n?", "", text, flags=re.MULTILINE)
    line = "wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]\n\n"
    m = re.search(r"^\[", text, re.MULTILINE)
    return text[: m.start()] + line + text[m.start() :] if m else text + "\n" + line


def _write_tree(zf: zipfile.ZipFile, prefix: str, manifest: str | None) -> int:
    n = 0
    for p in _files(ADDON_SRC):
        rel = p.relative_to(ADDON_SRC).as_posix()
        if rel == "blender_manifest.toml":
            continue
        data = patched_init() if rel == "__init__.py" else p.read_bytes()
        zf.writestr(prefix + rel, data)
        n += 1
    for p in _files(CORE_SRC):
        zf.write(p, f"{prefix}{VENDOR}/gesture_core/{p.relative_to(CORE_SRC).as_posix()}")
        n += 1
    if manifest is not None:
        zf.writestr(prefix + "blender_manifest.toml", manifest)
    return n


def build(dist: Path, wheels_dir: Path | None = None) -> dict[str, Path]:
    dist.mkdir(parents=True, exist_ok=True)
    ver = version()
    legacy = dist / f"{PACKAGE}-{ver}-addon.zip"
    ext = dist / f"{PACKAGE}-{ver}-extension.zip"
    with zipfile.ZipFile(legacy, "w", zipfile.ZIP_DEFLATED) as zf:
        _write_tree(zf, f"{PACKAGE}/", None)
    wheels = []
    if wheels_dir is not None:
        if not wheels_dir.is_dir():
            raise SystemExit(f"build_addon: error: {wheels_dir}: wheels directory does not exist")
        wheels = sorted(p.name for p in wheels_dir.glob("*.whl"))
        if not wheels:
            raise SystemExit(f"build_addon: error: {wheels_dir}: no .whl files in it")
    with zipfile.ZipFile(ext, "w", zipfile.ZIP_DEFLATED) as zf:
        _write_tree(zf, "", manifest_with_wheels(wheels))
        for w in wheels:
            zf.write(wheels_dir / w, f"wheels/{w}")
    model = CORE_SRC / "default_model"
    has_model = model.is_dir() and any(model.glob("*.safetensors"))
    print(f"built {legacy}\nbuilt {ext}" + (f" ({len(wheels)} wheels)" if wheels else "")
          + ("" if has_model else "\nnote: no bundled model in gesture_core/default_model (set a checkpoint in the preferences)"))  # fmt: skip
    return {"addon": legacy, "extension": ext}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Build the Speech Gestures add-on and extension zips")
    ap.add_argument("--dist", default=str(REPO / "dist"), help="output folder (default: dist/)")
    ap.add_argument("--wheels", help="folder of .whl files to bundle in the extension (torch and its needs)")
    args = ap.parse_args(argv)
    build(Path(args.dist), Path(args.wheels) if args.wheels else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
