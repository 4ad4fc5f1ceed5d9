"""Per-scene generation settings (Scene.gesture_settings), drawn by the panel and read by the operator.

Dynamic enum items (sound strips, checkpoint labels) are cached in module lists: Blender keeps only
pointers to the item strings, so the Python strings must outlive the callback.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from gesture_core.sampling import OPTION, OPTIONS, SamplingOptions

NO_ITEM = "__none__"
_strip_items: list = []
_label_items: list = []


def _sound_strip_items(self, context):
    from . import compat

    scene = getattr(context, "scene", None)
    names = sorted(s.name for s in compat.sequencer_strips(scene) if s.type == "SOUND") if scene else []
    _strip_items[:] = [(NO_ITEM, "(active sound strip)", "Use the active sound strip, or the only one")]
    _strip_items.extend((n, n, f"Sound strip {n!r}") for n in names)
    return _strip_items


def _label_enum_items(self, context):
    from . import backend, preferences

    labels = backend.checkpoint_labels(preferences.checkpoint_path(context))
    _label_items[:] = [(NO_ITEM, "(no labels in checkpoint)", "")] if not labels else []
    _label_items.extend((n, n, f"Style label {n!r} stored in the checkpoint") for n in labels)
    return _label_items


def _is_armature(self, ob):
    return ob.type == "ARMATURE"


STYLE_SOURCES = [
    ("ACTION", "Action", "An action in this file (e.g. a BVH imported with Blender's importer, or an earlier take)"),
    ("LABEL", "Label", "A style label stored in the checkpoint"),
]
SAMPLER_ITEMS = [
    ("dpmpp", "DPM++", "Fast: 12 steps by default"),
    ("ddim", "DDIM", "50 steps by default"),
    ("ddpm", "DDPM", "Every diffusion step, as in the paper (slow)"),
]


MODEL_OPTIONS = tuple(o.name for o in OPTIONS if o.unset is not None)  # the model recommends these (None in a job)


def _tip(name: str, extra: str = "") -> str:
    """A sampling option's tooltip: the help text of its flag, capitalised as Blender's tooltips are."""
    h = OPTION[name].help
    return h[0].upper() + h[1:] + extra


def _option_property(name: str, **blender):
    """A Blender property for a sampling option: its name, tooltip, default and limits from
    gesture_core.sampling.OPTIONS (the help text the command line shows too); `blender` adds or overrides."""
    o = OPTION[name]
    kw = {"name": o.label, "description": _tip(name)}
    if o.type is str:
        return EnumProperty(items=SAMPLER_ITEMS, default=o.default, **{**kw, **blender})
    for key, value in (("min", o.low), ("max", o.high), ("soft_max", o.soft_high)):
        if value is not None:
            kw[key] = o.type(value)
    kw["default"] = o.type(o.default if o.default is not None else o.unset if o.unset is not None else 0)
    return (IntProperty if o.type is int else FloatProperty)(**{**kw, **blender})


class GESTURE_PG_settings(bpy.types.PropertyGroup):
    armature: PointerProperty(
        name="Armature",
        type=bpy.types.Object,
        poll=_is_armature,
        description="Armature to animate: the ZeroEGGS rig, or any humanoid (retargeted through its bone map); "
        "empty: the active object, or the only armature",
    )
    root_motion: BoolProperty(
        name="Root Motion",
        default=True,
        description="Retargeting: move the hips with the take's travel, scaled by the leg lengths (off: in place)",
    )
    audio_source: EnumProperty(
        name="Audio",
        items=[
            ("STRIP", "Sound Strip", "A sound strip of the scene's Video Sequencer"),
            ("FILE", "File", "An audio file"),
        ],
        default="STRIP",
        description="Where the speech comes from",
    )
    audio_strip: EnumProperty(name="Strip", items=_sound_strip_items, description="Sound strip with the speech")
    audio_file: StringProperty(
        name="Audio File", subtype="FILE_PATH", description="Speech audio (// = relative to the .blend)"
    )
    audio_start: IntProperty(name="Start Frame", default=1, description="Scene frame where an audio file starts")

    style_source: EnumProperty(name="Style", items=STYLE_SOURCES, default="ACTION",
                               description="Where the example of the gesture style comes from")
    style_action: PointerProperty(name="Style Action", type=bpy.types.Action, description="Example motion of the style")
    style_use_range: BoolProperty(name="Frame Range", default=False, description="Use only part of the style action")
    style_frame_start: IntProperty(name="Start", default=1, description="First frame of the style action to use")
    style_frame_end: IntProperty(name="End", default=250, description="Last frame of the style action to use")
    style_label: EnumProperty(name="Label", items=_label_enum_items,
                              description="A style the model learned, by its name (stored in the checkpoint)")

    use_blend: BoolProperty(name="Blend", default=False, description="Blend a second style into the first")
    blend_source: EnumProperty(name="Blend Style", items=STYLE_SOURCES, default="LABEL",
                               description="Where the second style comes from")
    blend_action: PointerProperty(name="Blend Action", type=bpy.types.Action,
                                  description="Example motion of the second style")
    blend_label: EnumProperty(name="Blend Label", items=_label_enum_items, description="The second style, by its name")
    blend_weight: FloatProperty(name="Weight", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                                description="How much of the second style (0: the first only, 1: the second only)")

    seed: IntProperty(name="Seed", default=0, min=0,
                      description="Random seed: the same seed and settings give the same take")
    takes: IntProperty(name="Takes", default=1, min=1, max=16, description="Takes with seeds seed, seed+1, ...")
    sampler: _option_property("sampler")
    steps: _option_property("steps", min=0, description=_tip("steps", "; 0: the sampler's default"))
    use_model_guidance: BoolProperty(
        name="Model's Guidance", default=True,
        description="Use the guidance scale, chain end, retiming and smoothing the model recommends (shown beside); "
                    "off: the fields below",
    )
    guidance: _option_property("guidance")
    end_t: _option_property("end_t", max=999)  # the bundled models' last timestep; the job is checked against its own
    retime: _option_property("retime", step=5, precision=2)
    smooth: _option_property("smooth", step=50, precision=1)
    temperature: _option_property("temperature")
    push_to_nla: BoolProperty(name="Push to NLA", default=False, description="Put each take on its own NLA track")


classes = (GESTURE_PG_settings,)


def register_extra():
    bpy.types.Scene.gesture_settings = PointerProperty(type=GESTURE_PG_settings)


def unregister_extra():
    if hasattr(bpy.types.Scene, "gesture_settings"):
        del bpy.types.Scene.gesture_settings


def keywords(settings) -> dict:
    """The settings as plain keywords for operators.prepare_job (names match its parameters)."""

    def opt(v):
        return None if v in ("", NO_ITEM) else v

    def style(src, action, label):
        return {"kind": src, "action": action.name if (src == "ACTION" and action) else None,
                "label": opt(label) if src == "LABEL" else None}  # fmt: skip

    kw = {
        "armature": settings.armature.name if settings.armature else None,
        "audio_strip": opt(settings.audio_strip) if settings.audio_source == "STRIP" else None,
        "audio_file": settings.audio_file if settings.audio_source == "FILE" else None,
        "audio_start": settings.audio_start,
        "style": style(settings.style_source, settings.style_action, settings.style_label),
        "style_range": (settings.style_frame_start, settings.style_frame_end) if settings.style_use_range else None,
        "blend": style(settings.blend_source, settings.blend_action, settings.blend_label)
        if settings.use_blend
        else None,
        "blend_weight": settings.blend_weight,
        "seed": settings.seed,
        "takes": settings.takes,
        # a None field: the checkpoint's recommendation
        "options": SamplingOptions(
            sampler=settings.sampler, steps=settings.steps or None, temperature=settings.temperature,
            **({} if settings.use_model_guidance else {k: getattr(settings, k) for k in MODEL_OPTIONS}),
        ),
        "push_to_nla": settings.push_to_nla,
        "root_motion": settings.root_motion,
    }
    return kw
