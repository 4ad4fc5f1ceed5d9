"""The Gesture tab of the 3D Viewport sidebar: target, audio, style, backend status, progress; sampling and guidance
in collapsed sub-panels, as Blender's own panels keep their advanced settings."""

from __future__ import annotations

import bpy

from gesture_core.errors import GestureError


def _armature_status(context, settings):
    """(object or None, message or None): the armature that would be animated, or why there is none."""
    from . import operators

    try:
        return operators.resolve_armature(context, settings.armature.name if settings.armature else None), None
    except GestureError as e:
        return None, " ".join(str(e).split())


def _wrapped(layout, text: str, icon: str = "NONE", width: int = 48):
    import textwrap

    lines = textwrap.wrap(text, width) or [""]
    col = layout.column(align=True)
    for i, line in enumerate(lines):
        col.label(text=line, icon=icon if i == 0 else "BLANK1")


def _guidance_text(guidance: float, end_t: int = 0, retime: float = 0.0, smooth: float = 0.0) -> str:
    """The model's guidance scale (chain end, retiming, smoothing) in a few characters, e.g. 'style 1.5, stop t 40,
    retime 0.25 s, smooth 2' ('off' when the scale is 1, the chain runs to 0 and nothing is retimed or smoothed)."""
    on = ([f"style {guidance:g}"] if guidance != 1.0 else []) + ([f"stop t {end_t}"] if end_t else [])
    on += ([f"retime {retime:g} s"] if retime else []) + ([f"smooth {smooth:g}"] if smooth else [])
    return ", ".join(on) if on else "off"


class SidebarPanel:
    """Where every panel of the add-on lives: the 3D Viewport's sidebar, tab Gesture."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Gesture"


class GESTURE_PT_main(SidebarPanel, bpy.types.Panel):
    """What to animate, with which speech and style, and the Generate button; settings in the sub-panels."""

    bl_label = "Speech Gestures"
    bl_idname = "GESTURE_PT_main"

    def draw(self, context):
        from . import operators, preferences

        layout = self.layout
        s = getattr(context.scene, "gesture_settings", None)
        if s is None:
            layout.label(text="Add-on settings not registered", icon="ERROR")
            return

        box = layout.box()
        box.label(text="Target", icon="ARMATURE_DATA")
        box.prop(s, "armature")
        ob, problem = _armature_status(context, s)
        if ob is not None:
            from .armature import is_zeggs_armature

            what = "75 ZeroEGGS bones" if is_zeggs_armature(ob) else "retargeted: see Bone Map"
            box.label(text=f"Animating {ob.name!r} ({what})", icon="CHECKMARK")
        else:
            _wrapped(box, problem, "ERROR")
            box.operator("gesture.add_zeggs_armature", text="Add ZeroEGGS Armature", icon="ADD")

        box = layout.box()
        box.label(text="Speech", icon="SOUND")
        box.row().prop(s, "audio_source", expand=True)
        if s.audio_source == "STRIP":
            box.prop(s, "audio_strip")
        else:
            box.prop(s, "audio_file")
            box.prop(s, "audio_start")

        box = layout.box()
        box.label(text="Style", icon="POSE_HLT")
        box.row().prop(s, "style_source", expand=True)
        if s.style_source == "ACTION":
            box.prop(s, "style_action", text="")
            row = box.row(align=True)
            row.prop(s, "style_use_range")
            sub = row.row(align=True)
            sub.enabled = s.style_use_range
            sub.prop(s, "style_frame_start")
            sub.prop(s, "style_frame_end")
        else:
            box.prop(s, "style_label")
        box.prop(s, "use_blend")
        if s.use_blend:
            box.row().prop(s, "blend_source", expand=True)
            box.prop(s, "blend_action" if s.blend_source == "ACTION" else "blend_label", text="")
            box.prop(s, "blend_weight")

        choice = preferences.backend_choice(context)
        if choice.ok:
            layout.label(text=f"Backend: {choice.kind}", icon="CHECKMARK")
        else:
            box = layout.box()
            box.label(text="No generation backend", icon="ERROR")
            _wrapped(box, choice.advice())

        runner = operators.active_runner()
        if runner is not None:
            text = f"Generating {100 * runner.fraction:.0f}%"
            if hasattr(layout, "progress"):  # UILayout.progress: Blender 4.0+
                layout.progress(factor=runner.fraction, text=text)
            else:
                layout.label(text=text)
            layout.operator("gesture.cancel", text="Cancel", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.5
            row.enabled = choice.ok
            row.operator("gesture.generate", icon="PLAY")


class _SettingsPanel(SidebarPanel):
    """A sub-panel of the main one, collapsed: what most takes leave at the defaults."""

    bl_parent_id = "GESTURE_PT_main"
    bl_options = {"DEFAULT_CLOSED"}


class GESTURE_PT_sampling(_SettingsPanel, bpy.types.Panel):
    """Seed, takes, sampler and steps."""

    bl_label = "Sampling"
    bl_idname = "GESTURE_PT_sampling"

    def draw(self, context):
        s = context.scene.gesture_settings
        col = self.layout.column(align=True)
        for name in ("seed", "takes", "sampler", "steps", "temperature"):
            col.prop(s, name)
        self.layout.prop(s, "push_to_nla")


class GESTURE_PT_guidance(_SettingsPanel, bpy.types.Panel):
    """The model's recommended guidance, chain end, retiming and smoothing, or the user's own."""

    bl_label = "Guidance"
    bl_idname = "GESTURE_PT_guidance"

    def draw(self, context):
        from . import backend, preferences

        s = context.scene.gesture_settings
        col = self.layout.column(align=True)
        ckpt = preferences.checkpoint_path(context)
        model = _guidance_text(*(backend.checkpoint_recommendation(ckpt, k) for k in ("guidance", "end_t", "retime",
                                                                                       "smooth")))
        col.prop(s, "use_model_guidance", text=f"Model's Guidance ({model})")
        sub = col.column(align=True)
        sub.enabled = not s.use_model_guidance
        for name in ("guidance", "end_t", "retime", "smooth"):
            sub.prop(s, name)


classes = (GESTURE_PT_main, GESTURE_PT_sampling, GESTURE_PT_guidance)
