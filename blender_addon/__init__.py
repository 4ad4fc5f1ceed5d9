"""Speech Gestures for Blender: speech + a style example -> co-speech gesture keys on a ZeroEGGS armature.

One source tree serves as a legacy add-on (bl_info) and as a 4.2+ extension (blender_manifest.toml).
Submodules that define Blender classes expose a `classes` tuple (and optionally
`register_extra()` / `unregister_extra()`); register() picks up whichever of them exist.
"""

from __future__ import annotations

import importlib
import importlib.util

bl_info = {
    "name": "Speech Gestures",
    "author": "Speech Gestures contributors",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D Viewport > Sidebar > Gesture",
    "description": "Generate co-speech gesture animation for a 75-bone ZeroEGGS armature from a sound strip and a style example",
    "category": "Animation",
}

_CLASS_MODULES = ("preferences", "properties", "operators", "panels", "retarget_ui", "regenerate")
_registered: list = []
_hooked: list = []


def _class_modules():
    mods = []
    for name in _CLASS_MODULES:
        if importlib.util.find_spec(f"{__name__}.{name}") is not None:
            mods.append(importlib.import_module(f"{__name__}.{name}"))
    return mods


def register():
    import bpy

    for mod in _class_modules():
        for cls in getattr(mod, "classes", ()):
            bpy.utils.register_class(cls)
            _registered.append(cls)
        hook = getattr(mod, "register_extra", None)
        if hook is not None:
            hook()
            _hooked.append(mod)


def unregister():
    import bpy

    while _hooked:
        _hooked.pop().unregister_extra()
    while _registered:
        bpy.utils.unregister_class(_registered.pop())
