"""The Bone Map sub-panel and its preset operators: see and save / load the map of a rig that is not ZeroEGGS.

Why separate: the map belongs to retargeting only; the ZeroEGGS path and its panels stay as they were.
A row is edited with its pencil (a bone search), or the whole map as its JSON file (Save Preset, edit, Load
Preset); an edited or loaded map is stored on the armature and overrides detection.
"""

from __future__ import annotations

import bpy
from bpy.props import StringProperty

from gesture_core.errors import GestureError, SkeletonError
from gesture_core.skeleton import ZEGGS_JOINTS

from .panels import _armature_status, _SettingsPanel

_JOINTS = frozenset(ZEGGS_JOINTS)


def _line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _map_target(context):
    """The armature whose bone map the preset operators act on: the panel's target, else the active armature."""
    s = getattr(context.scene, "gesture_settings", None)
    ob = s.armature if s is not None and s.armature is not None else getattr(context, "active_object", None)
    if ob is None or ob.type != "ARMATURE":
        raise SkeletonError("no target armature: choose one in the panel or make it active")
    return ob


class GESTURE_OT_bone_map_save(bpy.types.Operator):
    """Save the target's bone map (saved on the armature, or detected) as a JSON preset to edit and share"""

    bl_idname = "gesture.bone_map_save"
    bl_label = "Save Bone Map"

    filepath: StringProperty(subtype="FILE_PATH", description="Bone map JSON file to write")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        self.filepath = self.filepath or "bone_map.json"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from gesture_core import bone_map as bm

        from . import retarget_rig

        try:
            ob = _map_target(context)
            bmap = retarget_rig.bone_map_for(ob)
            bm.save_bone_map(bmap, bpy.path.abspath(self.filepath))
        except (GestureError, OSError) as e:
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Saved the bone map of {ob.name!r} ({len(bmap.bones)} bones) to {self.filepath}")
        return {"FINISHED"}


class GESTURE_OT_bone_map_load(bpy.types.Operator):
    """Load a bone map JSON preset onto the target armature (checked against its bones; overrides detection)"""

    bl_idname = "gesture.bone_map_load"
    bl_label = "Load Bone Map"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", description="Bone map JSON file to read")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from . import retarget_rig

        try:
            ob = _map_target(context)
            bmap = retarget_rig.bone_map_for(ob, self.filepath)
        except GestureError as e:
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        retarget_rig.store_bone_map(ob, bmap)
        self.report({"INFO"}, f"Bone map of {ob.name!r}: {len(bmap.bones)} bones from {self.filepath}")
        return {"FINISHED"}


class GESTURE_OT_bone_map_clear(bpy.types.Operator):
    """Forget the bone map saved on the target armature and detect it from the bone names again"""

    bl_idname = "gesture.bone_map_clear"
    bl_label = "Detect Bone Map Again"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from . import retarget_rig

        try:
            ob = _map_target(context)
        except GestureError as e:
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        if retarget_rig.BONE_MAP_PROP in ob.data:
            del ob.data[retarget_rig.BONE_MAP_PROP]
        return {"FINISHED"}


_bone_items: list = []


def _bone_enum_items(self, context):
    try:
        ob = _map_target(context)
    except GestureError:
        ob = None
    _bone_items[:] = [("", "(none: unmapped)", "Leave this joint unmapped: the bone keeps its rest pose")]
    _bone_items.extend((b.name, b.name, f"Bone {b.name!r}") for b in (ob.data.bones if ob is not None else ()))
    return _bone_items


class GESTURE_OT_bone_map_set(bpy.types.Operator):
    """Map a ZeroEGGS joint to another bone of the target (or unmap it); the map is then stored on the armature"""

    bl_idname = "gesture.bone_map_set"
    bl_label = "Set Bone"
    bl_options = {"REGISTER", "UNDO"}
    bl_property = "bone_choice"

    joint: StringProperty(name="Joint", description="ZeroEGGS joint whose bone is chosen")
    bone: StringProperty(name="Bone", description="Target bone for the joint (empty: unmapped)")
    bone_choice: bpy.props.EnumProperty(name="Bone", items=_bone_enum_items, description="Target bone for the joint")

    def invoke(self, context, event):
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from gesture_core import bone_map as bm
        from gesture_core.skeleton import zeggs

        from . import retarget_rig

        bone = self.bone or (self.bone_choice if self.properties.is_property_set("bone_choice") else "")
        try:
            ob = _map_target(context)
            if self.joint not in zeggs().names:
                raise SkeletonError(f"{self.joint!r} is not a ZeroEGGS joint")
            if bone and bone not in ob.data.bones:
                raise SkeletonError(f"armature {ob.name!r} has no bone named {bone!r}")
        except GestureError as e:
            self.report({"ERROR"}, _line(e))
            return {"CANCELLED"}
        current = retarget_rig.stored_map(ob)
        if current is None:
            rest = retarget_rig.target_rest(ob)
            current = bm.detect_bone_map(rest.names, rest.parents)
        bones = {b: j for b, j in current.bones.items() if j != self.joint and b != bone}
        if bone:
            bones[bone] = self.joint
        retarget_rig.store_bone_map(ob, bm.BoneMap(bones))
        return {"FINISHED"}


class GESTURE_PT_bone_map(_SettingsPanel, bpy.types.Panel):
    """The bone map of a rig that is not the ZeroEGGS one: each body part and its bone, failed rows marked."""

    bl_label = "Bone Map"
    bl_idname = "GESTURE_PT_bone_map"

    def draw(self, context):
        from . import retarget_rig
        from .armature import is_zeggs_armature

        s = context.scene.gesture_settings
        layout = self.layout
        ob, _ = _armature_status(context, s)
        ob = ob or s.armature or getattr(context, "active_object", None)
        if ob is None or ob.type != "ARMATURE":
            layout.label(text="Choose a target armature")
            return
        if is_zeggs_armature(ob):
            layout.label(text="ZeroEGGS rig: keyed bone for bone, no map", icon="CHECKMARK")
            return
        layout.prop(s, "root_motion")
        stored = retarget_rig.stored_map(ob)
        layout.label(text="Map saved on the armature" if stored else "Detected from bone names", icon="INFO")
        col = layout.column(align=True)
        for row in retarget_rig.map_rows(ob):
            r = col.row(align=True)
            r.label(text=row.part, icon="CHECKMARK" if row.ok and row.target else "ERROR" if not row.ok else "DOT")
            r.label(text=row.target or f"({row.note})")
            if row.source in _JOINTS:
                r.operator("gesture.bone_map_set", text="", icon="GREASEPENCIL").joint = row.source
        row = layout.row(align=True)
        row.operator("gesture.bone_map_save", text="Save Preset", icon="EXPORT")
        row.operator("gesture.bone_map_load", text="Load Preset", icon="IMPORT")
        if stored:
            layout.operator("gesture.bone_map_clear", text="Detect Again", icon="FILE_REFRESH")


classes = (GESTURE_OT_bone_map_save, GESTURE_OT_bone_map_load, GESTURE_OT_bone_map_clear, GESTURE_OT_bone_map_set,
           GESTURE_PT_bone_map)  # fmt: skip
