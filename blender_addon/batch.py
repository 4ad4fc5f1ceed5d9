"""Batch generation without the UI, in Blender or in Python with the bpy module.

    blender -b scene.blend -P blender_addon/batch.py -- --audio A --style S.bvh --out OUT.blend [--seed N]
    python -m blender_addon.batch [--scene IN.blend] --audio A --label L --out OUT.blend [--preview P.png]

Style: --style S.bvh | --style-action NAME | --label L. Generation flags and defaults are those of
`gesture generate` (its sampling flags --sampler --steps --guidance --end-t --retime --smooth --temperature,
--style-range --blend --blend-weight --first-pose --device --checkpoint), and the job is run exactly as the
CLI runs it, so the same job and seed give the same motion. --csv JOBS.csv adds one take per row (the CLI's
columns; paths relative to the CSV; `out` is ignored, `action` names the take). Without a scene file a scene is built: our ZeroEGGS
armature, a sound strip, the keyed action(s), the frame range set to the strip. --preview writes a
contact sheet of stick figures (front view, from FK of the keyed action); --preview-video an MP4 of the take
rendered with Workbench, the speech muxed in. Errors: one line, exit code 2.
A Blender without Audaspace (the PyPI bpy 4.2 module) cannot add sound strips: --audio is then keyed
straight from the file, from --frame-start on, and no strip is added.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib
import io
import os
import struct
import sys
import zlib
from collections import Counter
from pathlib import Path

EXIT_USAGE = 2

if not __package__:  # run as a script (blender -P .../batch.py): import the add-on package by its folder name
    _pkg = Path(__file__).resolve().parent
    sys.path.insert(0, str(_pkg.parent))
    __package__ = _pkg.name
    importlib.import_module(_pkg.name)

from gesture_core.cli import Parser, UsageError  # noqa: E402  (after the package is importable)


def build_parser() -> argparse.ArgumentParser:
    from gesture_core.cli import add_option_flags

    p = Parser(prog="speech-gestures batch", description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", help="open this .blend first (python -m mode; with blender -b pass the file to blender)")
    p.add_argument("--audio", help="speech audio file (a sound strip is added for it); default: the scene's strip")
    p.add_argument("--strip", help="use this sound strip of the scene")
    p.add_argument("--frame-start", type=int, help="scene frame where --audio starts (default: the scene start)")
    p.add_argument("--fps", type=float, help="frame rate of a built scene (default 60)")
    p.add_argument("--style", help="style example BVH (75-joint ZeroEGGS skeleton)")
    p.add_argument("--style-action", help="style example: an action in the file")
    p.add_argument("--label", help="style label stored in the checkpoint")
    p.add_argument("--style-range", nargs=2, type=int, metavar=("START", "END"),
                   help="BVH frames START..END-1 (as gesture generate); for --style-action scene frames START..END")
    p.add_argument("--blend", help="second style: a BVH path, an action name or a label")
    p.add_argument("--blend-weight", type=float, help="weight of --blend in [0, 1] (default 0.5)")
    p.add_argument("--armature", help="armature object to animate: the ZeroEGGS rig or any humanoid, retargeted "
                   "(default: the active or only armature)")
    p.add_argument("--bone-map", help="bone map JSON ({\"bones\": {target bone: ZeroEGGS joint}}) overriding the "
                   "detected one (retargets even a ZeroEGGS-named rig)")
    p.add_argument("--in-place", action="store_true", help="retargeting: keep the hips over their rest spot "
                   "(default: the root's travel, scaled by the leg lengths)")
    p.add_argument("--character", help="FBX character to animate in a built scene instead of our own armature "
                   "(the ZeroEGGS rig, e.g. LaForgeFemale.fbx, or any humanoid, retargeted)")
    p.add_argument("--out", help="output .blend")
    p.add_argument("--csv", help="CSV of jobs, one take per row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--takes", type=int, default=1, help="takes per job, seeds seed..seed+takes-1")
    add_option_flags(p)  # --sampler --steps ... as gesture generate's
    p.add_argument("--first-pose", help="BVH whose first frame is the starting pose")
    p.add_argument("--device", default="cpu", help="cpu | cuda | mps")
    p.add_argument("--checkpoint", help="model checkpoint (default: the bundled model)")
    p.add_argument("--push-to-nla", action="store_true", help="put each take on its own NLA track")
    p.add_argument("--preview", help="write a PNG contact sheet of the (last) take")
    p.add_argument("--preview-video", help="write an MP4 of the (last) take on the character (Workbench, 15 fps, "
                   "320x400) with the speech muxed in")
    return p  # fmt: skip


# ----------------------------------------------------------------------------------------------- jobs

_JOB_KEYS = ("audio", "style", "style_action", "label", "style_range", "blend", "blend_weight", "seed", "first_pose")


def _rows(args) -> list[dict]:
    """One dict of job settings per take source: the command line, or each CSV row over it; "options" holds the
    sampling options (gesture_core.sampling), read as gesture generate reads them."""
    from gesture_core import cli
    from gesture_core.sampling import OPTION

    csv_keys = {*_JOB_KEYS, *OPTION, "style_range_start", "style_range_end", "out", "action"}
    base = {k: getattr(args, k) for k in (*_JOB_KEYS, *OPTION)}
    base["action"] = None
    base["options"] = cli.options_from(base)
    if not args.csv:
        return [base]
    path = Path(args.csv)
    if not path.is_file():
        raise UsageError(f"{args.csv}: CSV file does not exist")
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise UsageError(f"{args.csv}: no jobs (a header row and at least one row are needed)")
    unknown = sorted(k for k in rows[0] if k and k.strip() not in csv_keys)
    if unknown:
        raise UsageError(f"{args.csv}: unknown column(s) {', '.join(unknown)}; known: {', '.join(sorted(csv_keys))}")

    def rel(v):
        return str(v if Path(v).is_absolute() else path.parent / v)

    out = []
    for n, row in enumerate(rows, start=2):
        cell = {k.strip(): (v or "").strip() for k, v in row.items() if k}
        job = dict(base)
        try:
            for k in ("audio", "style", "first_pose"):
                if cell.get(k):
                    job[k] = rel(cell[k])
            for k in ("style_action", "label", "action", *OPTION):
                if cell.get(k):
                    job[k] = cell[k]
            if cell.get("style") or cell.get("style_action") or cell.get("label"):
                job.update(style=job["style"] if cell.get("style") else None,
                           style_action=cell.get("style_action") or None, label=cell.get("label") or None)
            if cell.get("blend"):
                b = cell["blend"]
                job["blend"] = rel(b) if b.lower().endswith(".bvh") else b
            rng = cell.get("style_range")
            if rng:
                parts = rng.replace(":", " ").split()
                job["style_range"] = (int(parts[0]), int(parts[1]))
            elif cell.get("style_range_start") or cell.get("style_range_end"):
                job["style_range"] = (int(cell.get("style_range_start") or 0), int(cell.get("style_range_end") or -1))
            for k, conv in (("seed", int), ("blend_weight", float)):
                if cell.get(k):
                    job[k] = conv(cell[k])
            job["options"] = cli.options_from(job, lambda o: o.name)
        except (ValueError, IndexError, UsageError) as e:
            raise UsageError(f"{args.csv}, line {n}: {e}") from None
        job["where"] = f"{args.csv}, line {n}"
        out.append(job)
    return out


def _style_dict(job: dict) -> dict:
    given = [k for k in ("style", "style_action", "label") if job.get(k)]
    if len(given) != 1:
        raise UsageError("give exactly one of --style (a BVH), --style-action (an action) or --label")
    if job.get("style"):
        return {"kind": "BVH", "bvh": job["style"]}
    if job.get("style_action"):
        return {"kind": "ACTION", "action": job["style_action"]}
    return {"kind": "LABEL", "label": job["label"]}


def _blend_dict(value: str | None):
    import bpy

    if not value:
        return None
    if value.lower().endswith(".bvh") or os.sep in value or "/" in value:
        return {"kind": "BVH", "bvh": value}
    if value in bpy.data.actions:
        return {"kind": "ACTION", "action": value}
    return {"kind": "LABEL", "label": value}


# ---------------------------------------------------------------------------------------------- scene


def _sound_strip_for(scene, audio: str, frame_start: int):
    """A sound strip playing `audio` (an existing one if the scene has it, else a new one on a free channel)."""
    import bpy

    from . import compat

    want = os.path.normcase(os.path.abspath(audio))
    strips = [s for s in compat.sequencer_strips(scene) if s.type == "SOUND"]
    for s in strips:
        if s.sound and os.path.normcase(os.path.abspath(bpy.path.abspath(s.sound.filepath))) == want:
            return s
    channel = 1 + max((s.channel for s in compat.sequencer_strips(scene)), default=0)
    return compat.new_sound_strip(scene, Path(audio).stem, audio, channel, frame_start)


def _import_character(path: str, bone_map: str | None = None):
    """Import an FBX character with Blender's importer; returns its armature (ZeroEGGS, or checked for retargeting)."""
    import bpy

    from . import operators

    if not Path(path).is_file():
        raise UsageError(f"{path}: character file does not exist")
    before = set(bpy.data.objects)
    chatter = io.StringIO()  # the importer prints a line per custom property it cannot read (75 for LaForge)
    try:
        with contextlib.redirect_stdout(chatter):
            bpy.ops.import_scene.fbx(filepath=str(Path(path).resolve()))
    except Exception:
        sys.stderr.write(chatter.getvalue())  # what the importer said before it failed
        raise
    new = [o for o in bpy.data.objects if o not in before]
    rigs = [o for o in new if o.type == "ARMATURE"]
    if len(rigs) != 1:
        raise UsageError(f"{path}: expected one armature in the character file, found {len(rigs)}")
    operators.resolve_armature(bpy.context, rigs[0].name, bone_map)
    print(import_summary(path, rigs[0], new, chatter.getvalue()))
    return rigs[0]


def import_summary(path, rig, objects, chatter: str) -> str:
    """One line for an imported character: its armature, meshes, and the importer's warnings counted, not repeated."""
    meshes = sum(o.type == "MESH" for o in objects)
    warnings = Counter(line.removeprefix("WARNING: ").strip() for line in chatter.splitlines()
                       if line.startswith("WARNING"))
    said = "; ".join(f"{n} x {text!r}" for text, n in warnings.most_common())
    return (f"imported {Path(path).name}: armature {rig.name!r} ({len(rig.data.bones)} bones), {meshes} "
            f"mesh{'es' if meshes != 1 else ''}" + (f" (the FBX importer warned: {said})" if said else ""))


def run(args) -> list:
    """Do the whole batch (bpy already imported, scene open); returns the keying.KeyResults."""
    import bpy

    from gesture_core.errors import AudioError

    from . import armature as arm
    from . import backend, compat, operators, preferences

    built = False
    if args.scene:
        if not Path(args.scene).is_file():
            raise UsageError(f"{args.scene}: scene file does not exist")
        bpy.ops.wm.open_mainfile(filepath=str(Path(args.scene).resolve()))
    elif not bpy.data.filepath:
        built = True
        bpy.ops.wm.read_factory_settings(use_empty=True)
    if not args.out:
        raise UsageError("--out is required (the output .blend)")
    out = Path(args.out).resolve()
    if out.suffix.lower() != ".blend":
        raise UsageError(f"{args.out}: output must end in .blend")
    if not out.parent.is_dir():
        raise UsageError(f"{args.out}: output directory {str(out.parent)!r} does not exist")
    if args.takes < 1:
        raise UsageError(f"--takes must be at least 1, got {args.takes}")
    rows = _rows(args)
    video = None
    if args.preview_video:
        from . import preview_video

        video = preview_video.check_video_path(args.preview_video, [args.scene, args.out, args.audio, args.style,
                                                                    args.csv, args.preview, args.character])
    ctx = bpy.context
    scene = ctx.scene
    if built:
        # the FBX importer sets the scene rate from the file, so the rig comes first, the rate after
        ob = _import_character(args.character, args.bone_map) if args.character else arm.create_zeggs_armature(ctx)
        fps = args.fps or 60.0
        base = 1001.0 if abs(fps - round(fps)) > 1e-6 else 1.0
        scene.render.fps, scene.render.fps_base = int(round(fps * base)), base
        ctx.view_layer.objects.active = ob
        armature_name = ob.name
    else:
        armature_name = operators.resolve_armature(ctx, args.armature, args.bone_map).name
    ckpt = args.checkpoint or str(backend.default_checkpoint())
    can_strip = compat.sound_strips_supported()
    results = []
    for job in rows:
        where = job.get("where")
        try:
            strip_name, audio_file, start = args.strip, None, 1
            if job.get("audio"):
                if not Path(job["audio"]).is_file():
                    raise AudioError(job["audio"], "audio file not found")
                backend.check_audio_file(job["audio"])
                start = args.frame_start if args.frame_start is not None else scene.frame_start
                audio = str(Path(job["audio"]).resolve())
                if can_strip:
                    strip_name = _sound_strip_for(scene, audio, start).name
                else:  # no Audaspace in this build (the PyPI bpy 4.2 module): key from the file, add no strip
                    audio_file = audio
            prepared = operators.prepare_job(
                ctx,
                armature=armature_name,
                audio_strip=strip_name,
                audio_file=audio_file,
                audio_start=start,
                style=_style_dict(job),
                style_range=job["style_range"],
                blend=_blend_dict(job["blend"]),
                blend_weight=0.5 if job["blend_weight"] is None else job["blend_weight"],
                seed=job["seed"],
                takes=args.takes,
                options=job["options"],
                push_to_nla=args.push_to_nla,
                checkpoint=ckpt,
                device=args.device,
                first_pose=job["first_pose"],
                bone_map=args.bone_map,
                root_motion=not args.in_place,
            )
        except UsageError as e:
            raise UsageError(f"{where}: {e}" if where else str(e)) from None
        try:
            runner = backend.Runner(prepared.job, preferences.backend_choice(ctx)).run_here()
        finally:
            prepared.job.cleanup()
        if runner.state != "done":
            raise UsageError((f"{where}: " if where else "") + (runner.error or f"generation {runner.state}"))
        made = operators.apply_result(ctx, prepared, runner.result)
        if job.get("action"):
            made[-1].action.name = job["action"]
        results.extend(made)
    if built and results:
        scene.frame_start = min(r.frame_start for r in results)
        scene.frame_end = max(r.frame_end for r in results)
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    if args.preview and results:
        ob = bpy.data.objects[armature_name]
        write_preview(ob, results[-1].action, args.preview, scene)
    print(f"speech-gestures batch: wrote {out} ({len(results)} take(s): {', '.join(r.action.name for r in results)})")
    if video is not None and results:
        from . import preview_video

        info = preview_video.render_preview_video(scene, bpy.data.objects[armature_name], video, results[-1].frame_start,
                                                  results[-1].frame_end)
        print(f"speech-gestures batch: wrote {video} ({info['frames']} frames at {preview_video.PREVIEW_FPS} fps, "
              f"{info['seconds_per_frame']:.2f} s a frame{', drawn as a mannequin' if info['mannequin'] else ''})")
    if not can_strip and any(job.get("audio") for job in rows):
        print("speech-gestures batch: note: this Blender build has no Audaspace, so no sound strip was added "
              "(the keys start at the audio's start frame)")
    return results


# -------------------------------------------------------------------------------------------- preview


def write_png(path, rgb) -> None:
    """Minimal PNG writer (8-bit RGB, no filtering): enough for a contact sheet, no extra dependency."""
    import numpy as np

    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    Path(path).write_bytes(png)


def contact_sheet(world_pos, parents, n_cells: int = 8, cols: int = 4, cell: int = 160):
    """(H, W, 3) uint8 image: stick figures (front view, x right, y up) of n_cells poses evenly over time."""
    import numpy as np

    F = world_pos.shape[0]
    idx = np.linspace(0, F - 1, min(n_cells, F)).round().astype(int)
    rows = -(-len(idx) // cols)
    img = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    xy = world_pos[idx, :, :2] - world_pos[idx, :1, :2]  # each figure centred on its root: poses, not travel
    lo, hi = xy.reshape(-1, 2).min(0), xy.reshape(-1, 2).max(0)
    scale = 0.9 * cell / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2
    for c in range(len(idx)):
        oy, ox = (c // cols) * cell, (c % cols) * cell
        pts = (xy[c] - centre) * scale
        px = ox + cell / 2 + pts[:, 0]
        py = oy + cell / 2 - pts[:, 1]
        img[oy : oy + cell, ox] = img[oy, ox : ox + cell] = 200  # cell borders
        for j, p in enumerate(parents):
            if p < 0:
                continue
            n = int(max(abs(px[j] - px[p]), abs(py[j] - py[p]))) + 2
            xs = np.clip(np.linspace(px[p], px[j], n).round().astype(int), ox, ox + cell - 1)
            ys = np.clip(np.linspace(py[p], py[j], n).round().astype(int), oy, oy + cell - 1)
            img[ys, xs] = (30, 60, 160)
    return img


def write_preview(ob, action, path, scene=None) -> None:
    """Contact sheet of the keyed action on `ob`, read back through the rig (what Blender will play)."""
    from . import armature, reading

    if armature.is_zeggs_armature(ob):
        motion = reading.action_to_motion(ob, action, scene=scene)
        _, wp = motion.world()
        write_png(path, contact_sheet(wp, motion.skeleton.parents))
        return
    wp, parents = posed_heads(ob, action, scene)
    write_png(path, contact_sheet(wp, parents))


def posed_heads(ob, action, scene=None, n_frames: int = 8):
    """Bone heads of any armature at n_frames frames over the action, in gesture axes (x left, y up), and parents.

    Reads what Blender evaluates (frame_set), so it shows the keys as they play."""
    import bpy
    import numpy as np

    from gesture_core import retarget as rt

    from . import reading, retarget_rig

    scene = scene or bpy.context.scene
    rest = retarget_rig.target_rest(ob)
    axes = rt.Retargeter(rest, retarget_rig.bone_map_for(ob))
    a, b = reading.action_frame_range(action)
    keep = scene.frame_current
    out = []
    for f in np.linspace(a, b, n_frames).round().astype(int):
        scene.frame_set(int(f))
        out.append([tuple(pb.head) for pb in (ob.pose.bones[n] for n in rest.names)])
    scene.frame_set(keep)
    return axes.armature_to_gesture(np.array(out)), rest.parents


# ----------------------------------------------------------------------------------------------- main


def main(argv=None) -> int:
    from gesture_core.errors import GestureError

    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    try:
        args = build_parser().parse_args(argv)
        import bpy  # noqa: F401  (inside Blender already loaded; in python -m mode the bpy module)

        run(args)
    except (UsageError, GestureError) as e:
        print(f"speech-gestures batch: error: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # internal failure: still one line
        print(f"speech-gestures batch: internal error: {type(e).__name__}: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if code:
        sys.exit(code)
