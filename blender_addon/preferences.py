"""Add-on preferences: checkpoint, device, and the Python interpreter of the subprocess backend.

The add-on can also be registered without addon_utils (tests, the batch script), where no preferences
entry exists: the accessors then fall back to the defaults, or to environment variables
SPEECH_GESTURES_CHECKPOINT / SPEECH_GESTURES_DEVICE / SPEECH_GESTURES_PYTHON.
"""

from __future__ import annotations

import os

import bpy
from bpy.props import EnumProperty, StringProperty

ADDON_ID = __package__

DEVICE_ITEMS = [
    ("cpu", "CPU", "Run the model on the CPU"),
    ("cuda", "CUDA", "NVIDIA GPU (needs a CUDA build of torch)"),
    ("mps", "MPS", "Apple GPU (Metal)"),
]


class GESTURE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    checkpoint: StringProperty(
        name="Checkpoint",
        subtype="FILE_PATH",
        description="Model checkpoint (.safetensors with its .json beside it); empty: the bundled model",
    )
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="cpu")
    python: StringProperty(
        name="Python Interpreter",
        subtype="FILE_PATH",
        description="Python 3.10+ with torch, numpy, soundfile, librosa, safetensors; used when torch does not "
        "import in Blender's own Python",
    )

    def draw(self, context):
        from . import backend

        col = self.layout.column()
        col.prop(self, "checkpoint")
        col.label(text=f"Default: {backend.default_checkpoint()}")
        col.prop(self, "device")
        col.prop(self, "python")
        choice = backend_choice(context)
        box = col.box()
        if choice.ok:
            box.label(text=f"Backend: {choice.kind} ({choice.detail})", icon="CHECKMARK")
        else:
            box.label(text="No working backend", icon="ERROR")
            for line in _wrap(choice.advice(), 90):
                box.label(text=line)


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) or [""]


def get(context=None):
    """The preferences of this add-on, or None when it was registered without addon_utils."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def checkpoint_path(context=None) -> str:
    """Absolute checkpoint path: the preference (// resolved), else the environment, else the bundled model."""
    from . import backend

    p = get(context)
    value = (p.checkpoint if p is not None else "") or os.environ.get("SPEECH_GESTURES_CHECKPOINT", "")
    return bpy.path.abspath(value) if value else str(backend.default_checkpoint())


def device(context=None) -> str:
    p = get(context)
    return p.device if p is not None else os.environ.get("SPEECH_GESTURES_DEVICE", "cpu")


def python_path(context=None) -> str:
    p = get(context)
    value = (p.python if p is not None else "") or os.environ.get("SPEECH_GESTURES_PYTHON", "")
    return bpy.path.abspath(value) if value else ""


def backend_choice(context=None):
    from . import backend

    return backend.choose_backend(
        python_path(context), prefer_subprocess=bool(os.environ.get("SPEECH_GESTURES_SUBPROCESS"))
    )


classes = (GESTURE_AP_preferences,)
