"""The one place that knows how Blender 4.2-4.5 and 5.0 differ in the animation and sequencer APIs,
and which builds cannot add sound strips (no Audaspace: the PyPI bpy 4.2 module).

Everything goes through the layered-action path (slots, layers, keyframe strips, channelbags),
which exists in 4.4+ and is the only path in 5.0 (`Action.fcurves` / `Action.groups` are gone);
4.2/4.3 (no slots) fall back to the legacy `Action.fcurves`, with the action standing in for
the channelbag and None for the slot.
Using it on 4.5 as well avoids the "Legacy Slot" trap: writing through the legacy
`action.fcurves` after assigning the action leaves `animation_data.action_slot` unset and
nothing animates. Feature detection inspects RNA, never the version number.
"""

from __future__ import annotations

import bpy

_SLOT_ID_TYPE = "OBJECT"


def has_layered_actions() -> bool:
    """True when actions have slots (Blender 4.4+); this add-on needs them."""
    return "slots" in bpy.types.Action.bl_rna.properties and hasattr(bpy.types, "ActionChannelbag")


def _fcurves_new_params() -> set[str]:
    if not has_layered_actions():
        return {"action_group"}
    fn = bpy.types.ActionChannelbagFCurves.bl_rna.functions["new"]
    return {p.identifier for p in fn.parameters}


def fcurve_new_takes_group() -> bool:
    """Whether `channelbag.fcurves.new` accepts `group_name=` (5.0) or needs a separate group (4.x)."""
    return "group_name" in _fcurves_new_params()


def slot_less(channelbag) -> bool:
    """True for the 4.2/4.3 fallback, where an Action plays the channelbag's part."""
    return isinstance(channelbag, bpy.types.Action) and not has_layered_actions()


def new_action(name: str, slot_name: str | None = None):
    """A new, empty action with one OBJECT slot and one keyframe layer: returns (action, slot)."""
    action = bpy.data.actions.new(name)
    if not has_layered_actions():
        return action, None
    slot = action.slots.new(id_type=_SLOT_ID_TYPE, name=slot_name or name)
    ensure_channelbag(action, slot)
    return action, slot


def ensure_channelbag(action, slot):
    """The channelbag holding `slot`'s F-curves in the first keyframe strip (created when missing)."""
    if slot is None:
        return action
    if len(action.layers) == 0:
        layer = action.layers.new("Layer")
    else:
        layer = action.layers[0]
    if len(layer.strips) == 0:
        strip = layer.strips.new(type="KEYFRAME")
    else:
        strip = layer.strips[0]
    return strip.channelbag(slot, ensure=True)


def find_channelbag(action, slot):
    """The existing channelbag of `slot` or None (never creates anything)."""
    if slot is None:
        return action
    return next(_channelbags(action, slot), None)


def _channelbags(action, slot):
    """The channelbags of `slot` in every keyframe strip of every layer."""
    for layer in action.layers:
        for strip in layer.strips:
            if strip.type == "KEYFRAME":
                bag = strip.channelbag(slot)
                if bag is not None:
                    yield bag


def new_fcurve(channelbag, data_path: str, index: int, group_name: str | None = None, _takes_group=None):
    """Create an F-curve in `channelbag`, in group `group_name` (created on demand)."""
    if slot_less(channelbag):
        return channelbag.fcurves.new(data_path, index=index, action_group=group_name or "")
    takes_group = fcurve_new_takes_group() if _takes_group is None else _takes_group
    if group_name and takes_group:
        return channelbag.fcurves.new(data_path, index=index, group_name=group_name)
    fc = channelbag.fcurves.new(data_path, index=index)
    if group_name:
        group = channelbag.groups.get(group_name) or channelbag.groups.new(group_name)
        fc.group = group
    return fc


def action_slot_for(action, ob=None):
    """The slot of `action` that animates `ob`: the one assigned to it, else the first OBJECT slot."""
    if not has_layered_actions():
        return None
    ad = getattr(ob, "animation_data", None) if ob is not None else None
    if ad is not None and ad.action == action and ad.action_slot is not None:
        return ad.action_slot
    for slot in action.slots:
        if slot.target_id_type in (_SLOT_ID_TYPE, "UNSPECIFIED"):
            return slot
    return None


def action_fcurves(action, slot=None, ob=None) -> list:
    """All F-curves of one slot of `action` across its layers (slot defaults to `action_slot_for`)."""
    if not has_layered_actions():
        return list(action.fcurves)
    if slot is None:
        slot = action_slot_for(action, ob)
    if slot is None:
        return []
    return [fc for bag in _channelbags(action, slot) for fc in bag.fcurves]


def assign_action(ob, action, slot) -> None:
    """Make (action, slot) the active animation of `ob` (slot after action, as Blender requires)."""
    ad = ob.animation_data or ob.animation_data_create()
    ad.action = action
    if slot is not None:
        ad.action_slot = slot


def current_action(ob):
    """(action, slot) currently assigned to `ob`, or (None, None)."""
    ad = ob.animation_data
    if ad is None or ad.action is None:
        return None, None
    return ad.action, getattr(ad, "action_slot", None)  # 4.2/4.3 have no slots


def push_to_nla(ob, action, slot, start: float, track_name: str):
    """Put (action, slot) on a new NLA track starting at `start`; returns the strip."""
    ad = ob.animation_data or ob.animation_data_create()
    track = ad.nla_tracks.new()
    track.name = track_name
    strip = track.strips.new(track_name, int(round(start)), action)
    if hasattr(strip, "action_slot") and slot is not None:  # NLA strips have slots from 4.4 on
        strip.action_slot = slot
    return strip


def sequencer_strips(scene, recursive: bool = True) -> list:
    """Sequencer strips of `scene` (`strips`/`strips_all` in 4.4+, `sequences` in older versions)."""
    se = scene.sequence_editor
    if se is None:
        return []
    for name in ("strips_all", "sequences_all") if recursive else ("strips", "sequences"):
        coll = getattr(se, name, None)
        if coll is not None:
            return list(coll)
    return []


def sound_strips_supported() -> bool:
    """Whether this Blender can add sound strips: False for builds without Audaspace.

    The PyPI `bpy` 4.2 module (4.2.23) is one: `new_sound` raises "Blender compiled without
    Audaspace support" (Blender 4.2 itself has Audaspace). Audio files still work there.
    `bpy.app.build_options.audaspace` exists in 4.2, 4.5 and 5.0.
    """
    return bool(getattr(bpy.app.build_options, "audaspace", True))


def new_sound_strip(scene, name: str, filepath: str, channel: int, frame_start: int):
    """Add a sound strip through the data API (the operator cannot run headless)."""
    se = scene.sequence_editor or scene.sequence_editor_create()
    coll = se.strips if hasattr(se, "strips") else se.sequences
    return coll.new_sound(name, filepath, channel, frame_start)


def scene_fps(scene) -> float:
    """The scene frame rate as a float (fps / fps_base, e.g. 30000/1001 for 29.97)."""
    return scene.render.fps / scene.render.fps_base


def output_format(image_settings) -> tuple:
    """(media type or None, file format) of render output settings: Blender 5.0 lists a file format only under its
    media type (FFMPEG under VIDEO, PNG under IMAGE); 4.x has no media type."""
    return getattr(image_settings, "media_type", None), image_settings.file_format


def set_output_format(image_settings, media_type: str | None, file_format: str) -> None:
    """Set what output_format returns (the media type first, where the Blender has one)."""
    if media_type is not None and hasattr(image_settings, "media_type"):
        image_settings.media_type = media_type
    image_settings.file_format = file_format
