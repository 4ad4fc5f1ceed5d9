"""`gesture` command line: generate motion from speech (one job or a CSV batch) and inspect checkpoints.

Every input problem ends the program with exit code 2 and ONE line on stderr naming the file and the
problem, before any generation; no output file is written (results go to a temporary file that is renamed only
on success), and an output never replaces one of the job's inputs. In a batch, a job that fails while it runs
is reported with its CSV line and the others still run (unless --stop-on-error); the exit code is then 1.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import secrets
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .sampling import OPTIONS, SamplingOptions, check_blend_weight

EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_CANCELLED = 130
OUT_EXTS = (".bvh", ".npz")
TMP_PREFIX = ".gesture-"  # temporary outputs: .gesture-PID-RANDOM.tmp.EXT beside the output

CSV_COLUMNS = {
    "audio": "speech audio file (required)",
    "style": "style example BVH (75-joint ZeroEGGS skeleton); exactly one of style / label",
    "style_range_start": "first frame of the style example to use (optional)",
    "style_range_end": "frame after the last one to use (optional, exclusive)",
    "style_range": 'both in one cell, "START END" or "START:END" (instead of the two columns above)',
    "label": "style label stored in the checkpoint; exactly one of style / label",
    "blend": "second style to blend in: a BVH path, or a label name",
    "blend_weight": "weight of the blend style in [0, 1] (default 0.5 when blend is set)",
    "out": "output file, .bvh or .npz, relative to --out-dir (required)",
    "seed": "random seed (integer, default 0)",
    **{o.name: o.help for o in OPTIONS},  # the sampling options: one column each
    "first_pose": "BVH whose first frame is the starting pose (optional)",
}

EPILOG = (
    "batch mode: gesture generate --csv JOBS.csv --out-dir DIR\n"
    "  One job per row; a header row names the columns (any order, empty cells = default).\n"
    "  Input paths are relative to the CSV file's folder; --checkpoint and --device apply to every row.\n"
    "  Columns:\n" + "\n".join(f"    {k:<18} {v}" for k, v in CSV_COLUMNS.items())
)


class UsageError(Exception):
    """Bad command-line input; reported as one line with exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse that raises UsageError (one line, no usage dump) instead of exiting: the CLI and batch report it."""

    def error(self, message):
        raise UsageError(message)


@dataclass
class Job:
    line: int = 0  # a batch row's line in its CSV (the header is line 1), for messages
    audio: str | None = None
    style: str | None = None
    style_range: tuple[int, int] | None = None
    label: str | None = None
    blend: str | None = None
    blend_weight: float | None = None
    out: str | None = None
    seed: int = 0
    options: SamplingOptions = field(default_factory=SamplingOptions)  # None in a field: the checkpoint's
    first_pose: str | None = None
    keep: str | None = None  # a take to keep, regenerating only frames regenerate[0]..regenerate[1]-1 of it
    regenerate: tuple[int, int] | None = None
    csv: str = ""  # the batch CSV the row comes from

    @property
    def where(self) -> str:
        return f"{self.csv}, line {self.line}"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="gesture", description="Speech + style example -> co-speech gesture animation (75-joint ZeroEGGS rig).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    g = sub.add_parser(
        "generate",
        help="generate motion from speech",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Generate a BVH (75 joints, 60 fps) or NPZ (positions, rotations, skeleton, features) from speech.",
    )
    g.add_argument("--audio", help="speech audio file (WAV, FLAC, OGG, ...)")
    g.add_argument("--style", help="style example BVH on the 75-joint ZeroEGGS skeleton")
    g.add_argument("--style-range", nargs=2, type=int, metavar=("START", "END"), help="frames START..END-1 of the style BVH")
    g.add_argument("--label", help="style label stored in the checkpoint (instead of --style)")
    g.add_argument("--blend", help="second style to blend in: BVH path or label name")
    g.add_argument("--blend-weight", type=float, help="weight of --blend in [0, 1] (default 0.5)")
    g.add_argument("--out", help="output .bvh or .npz")
    g.add_argument("--csv", help="batch mode: CSV of jobs (see below)")
    g.add_argument("--out-dir", help="batch mode: folder for the outputs")
    g.add_argument("--stop-on-error", action="store_true",
                   help="batch mode: stop at the first job that fails while running (default: run the others)")
    g.add_argument("--checkpoint", help="model checkpoint (.safetensors with .json beside it); default: bundled model")
    g.add_argument("--seed", type=int, default=0)
    add_option_flags(g)
    g.add_argument("--first-pose", help="BVH whose first frame is the starting pose")
    g.add_argument("--keep", metavar="TAKE.bvh", help="a generated take to keep: only the --regenerate frames are made "
                   "anew (another --seed or style), every other frame is written exactly as it was")
    g.add_argument("--regenerate", nargs=2, metavar=("START", "END"),
                   help="frames START..END-1 of the --keep take (60 fps) to regenerate; the speech is the take's own")
    g.add_argument("--device", default="cpu", help="cpu | cuda")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="describe a checkpoint")
    i.add_argument("--checkpoint", help="checkpoint to describe (default: bundled model)")
    return p


def add_option_flags(parser) -> None:
    """One flag per sampling option (gesture_core.sampling.OPTIONS); integers are read by options_from, so a bad
    one is reported as '--steps must be an integer'."""
    for o in OPTIONS:
        parser.add_argument(o.flag, type=float if o.type is float else None, default=o.default, metavar=o.metavar,
                            help=o.help)


def options_from(values: dict, what=lambda o: o.flag) -> SamplingOptions:
    """SamplingOptions from {option name: a flag's or a CSV cell's value} (None or "" = not given: the default);
    UsageError naming what(option) for a value that is not of the option's type."""
    kw = {}
    for o in OPTIONS:
        v = values.get(o.name)
        if v is None or v == "":
            continue
        kw[o.name] = _int(v, what(o)) if o.type is int else _float(v, what(o)) if o.type is float else str(v)
    return SamplingOptions(**kw)


# ------------------------------------------------------------------------------------------ checking


def _int(value, what: str) -> int:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be an integer, got {value!r}") from None
    if not f.is_integer():
        raise UsageError(f"{what} must be an integer, got {value!r}")
    return int(f)


def _float(value, what: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be a number, got {value!r}") from None


def _check_out(out: str | None) -> Path:
    """The output path, checked before any work: a .bvh / .npz name in a folder this process can write."""
    import tempfile

    if not out:
        raise UsageError("--out is required (an output .bvh or .npz)")
    path = Path(out)
    if path.suffix.lower() not in OUT_EXTS:
        raise UsageError(f"{out}: output must end in .bvh or .npz, not {path.suffix or '(no extension)'!r}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{out}: output directory {str(parent)!r} does not exist")
    if path.exists() and not path.is_file():
        raise UsageError(f"{out}: exists and is not a regular file (a folder or a device); choose another name")
    try:  # the temporary file generation will write must be creatable there
        fd, probe = tempfile.mkstemp(dir=os.path.realpath(parent), prefix=TMP_PREFIX + "probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UsageError(f"{out}: cannot write in {str(parent)!r}: {e.strerror or e}") from None
    return path


def _same_file(a, b) -> bool:
    """Whether two paths name one file (links and .. resolved; hard links too, when both exist)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_not_an_input(out: Path, inputs: dict) -> None:
    """An output never replaces one of the job's own inputs (the style example, the audio, the checkpoint...)."""
    for what, path in inputs.items():
        if path and _same_file(out, path):
            raise UsageError(f"{out}: the output is the job's {what}; it would be overwritten: choose another --out")


def _is_bvh_ref(value: str) -> bool:
    return value.lower().endswith(".bvh") or os.sep in value or "/" in value


class Prepared:
    """A job whose every input has been read and checked; generation can no longer fail on bad input."""

    def __init__(self, job: Job, out: Path, wave, style, options: SamplingOptions, first_pose, keep=None):
        self.job, self.out, self.wave, self.style, self.first_pose = job, out, wave, style, first_pose
        self.options = options  # resolved for the model: no None left
        self.keep = keep  # (take Motion, start, end) when only part of a take is regenerated


def prepare(job: Job, loaded) -> Prepared:
    """Check and load a job's inputs; raises UsageError or a gesture_core error (all mapped to exit 2)."""
    from . import audio as audio_mod
    from .bvh import read_bvh
    from .checkpoint import json_path_for
    from .generate import StyleSpec, check_seed, load_style_motion, to_model_skeleton

    out = _check_out(job.out)
    blend_file = job.blend if job.blend is not None and _is_bvh_ref(job.blend) else None
    _check_not_an_input(out, {"audio": job.audio, "style example": job.style, "blend style": blend_file,
                              "first pose": job.first_pose, "kept take": job.keep, "checkpoint": loaded.path,
                              "checkpoint JSON": json_path_for(loaded.path) if loaded.path else None})
    check_seed(job.seed, "--seed")
    options = job.options.validate(loaded, flags=not job.csv)  # ConfigError naming the flag (a CSV row: the column)
    if not job.audio:
        raise UsageError("--audio is required")
    if not Path(job.audio).exists():
        raise UsageError(f"{job.audio}: audio file does not exist")
    wave = audio_mod.load_audio(job.audio)
    if (job.style is None) == (job.label is None):
        raise UsageError("give exactly one of --style (a BVH) or --label (a stored style)")
    if job.style_range is not None and job.style is None:
        raise UsageError("--style-range needs --style")

    def one(style_ref: str | None, label: str | None, rng=None) -> StyleSpec:
        if label is not None:
            loaded.label_embedding(label)  # ConfigError listing the known labels
            return StyleSpec(label=label)
        if not Path(style_ref).exists():
            raise UsageError(f"{style_ref}: style BVH does not exist")
        return StyleSpec(clip=load_style_motion(style_ref, rng, loaded.skeleton))

    spec = one(job.style, job.label, job.style_range)
    if job.blend is not None:
        w = check_blend_weight(0.5 if job.blend_weight is None else job.blend_weight, "--blend-weight")
        second = one(job.blend, None) if _is_bvh_ref(job.blend) else one(None, job.blend)
        spec = spec.blended(second, w)
    elif job.blend_weight is not None:
        raise UsageError("--blend-weight needs --blend")
    first = None
    if job.first_pose is not None:
        if not Path(job.first_pose).exists():
            raise UsageError(f"{job.first_pose}: first-pose BVH does not exist")
        first = to_model_skeleton(read_bvh(job.first_pose), job.first_pose, loaded.skeleton)
    keep = None
    if (job.keep is None) != (job.regenerate is None):
        raise UsageError("--keep TAKE.bvh and --regenerate START END go together")
    if job.keep is not None:
        from .regenerate import check_range

        if first is not None:
            raise UsageError("--first-pose cannot be given with --keep: the take's own frames start it")
        if not Path(job.keep).exists():
            raise UsageError(f"{job.keep}: the take to keep does not exist")
        take = to_model_skeleton(read_bvh(job.keep), job.keep, loaded.skeleton)
        start, end = check_range(*job.regenerate, take.n_frames, job.keep)
        heard = audio_mod.n_frames_for(len(wave), audio_mod.SAMPLE_RATE)
        if heard < end:
            raise UsageError(f"{job.audio}: the speech is {heard} frames long, shorter than the range to regenerate of "
                             f"{job.keep} (to frame {end}); give the take's own speech")
        keep = (take, start, end)
    return Prepared(job, out, wave, spec, options, first, keep)


# ------------------------------------------------------------------------------------------- running


def write_atomically(out: Path, write) -> None:
    """write(tmp) to a temporary file beside OUT, then rename it into place; nothing is left behind on failure."""
    remove_stale_temps(out.parent)
    tmp = out.with_name(f"{TMP_PREFIX}{os.getpid()}-{secrets.token_hex(4)}.tmp{out.suffix}")  # short: any name fits
    try:
        write(tmp)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_output(result, out: Path) -> None:
    """Write the result (BVH, or NPZ with the features and timing) to OUT atomically."""
    write_atomically(out, lambda tmp: _write_result(result, tmp))


def _write_result(result, tmp: Path) -> None:
    import numpy as np

    from .bvh import write_bvh

    if tmp.suffix.lower() == ".bvh":
        write_bvh(result.motion, tmp)
    else:
        m = result.motion
        wr, wp = m.world()
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                positions=m.positions.astype(np.float32),
                rotations=m.rotations.astype(np.float32),
                world_positions=wp.astype(np.float32),
                fps=np.float32(m.fps),
                joint_names=np.array(m.skeleton.names),
                parents=m.skeleton.parents,
                offsets=m.skeleton.offsets.astype(np.float32),
                features=result.features.astype(np.float32),
                timing=(result.timing if result.timing is not None else np.arange(m.n_frames)).astype(np.float32),
            )


def remove_stale_temps(folder: Path) -> None:
    """Remove temporary outputs left in folder by gesture processes that were killed (their PID is gone)."""
    for tmp in folder.glob(f"{TMP_PREFIX}*-*.tmp*"):
        pid = tmp.name[len(TMP_PREFIX) :].split("-", 1)[0]
        if not pid.isascii() or not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except (PermissionError, OverflowError, OSError):
            pass  # alive (another user's), or not a PID of ours


def run_job(p: Prepared, loaded, device, quiet: bool) -> None:
    from tqdm import tqdm

    from . import long_take
    from .audio import SAMPLE_RATE, n_frames_for
    from .bvh import write_bvh_pieces
    from .generate import FPS, generate_result

    bar = tqdm(total=1, file=sys.stderr, disable=quiet, delay=1.0, leave=False, desc=p.out.name, unit="step")

    def progress(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    j = p.job
    sampling = dict(options=p.options, first_pose=p.first_pose, progress=progress, device=device)
    n_frames = n_frames_for(len(p.wave), SAMPLE_RATE)
    try:
        if p.keep is not None:
            from .bvh import read_bvh, splice_bvh
            from .features import motion_to_features
            from .generate import GenerationResult
            from .motion import Motion
            from .regenerate import regenerate_range

            take, start, end = p.keep
            sampling.pop("first_pose")
            motion = regenerate_range(take, p.wave, p.style, start, end, loaded, j.seed, **sampling)
            if p.out.suffix.lower() == ".bvh" and take.skeleton.names == read_bvh(j.keep).skeleton.names:
                part = Motion(motion.skeleton, motion.fps, motion.positions[start:end], motion.rotations[start:end])
                write_atomically(p.out, lambda tmp: splice_bvh(j.keep, part, start, tmp))  # kept lines unchanged
            else:
                write_output(GenerationResult(motion=motion, features=motion_to_features(motion, loaded.config.root_joint)),
                             p.out)
            return
        seg = long_take.SEGMENT_S
        if p.out.suffix.lower() == ".bvh" and long_take.n_segments(n_frames, seg) > 1:  # written as it is made
            pieces = long_take.generate_segments(p.wave, p.style, loaded, j.seed, segment_s=seg, **sampling)
            write_atomically(p.out, lambda tmp: write_bvh_pieces(pieces, tmp, loaded.skeleton, n_frames, FPS))
            return
        result = generate_result(p.wave, p.style, checkpoint=loaded, seed=j.seed, **sampling)
    finally:
        bar.close()
    write_output(result, p.out)


def _split_range(text: str) -> tuple[int, int]:
    parts = text.replace(":", " ").replace(",", " ").split()
    if len(parts) != 2:
        raise UsageError(f"style_range must be 'START END', got {text!r}")
    return _int(parts[0], "style_range start"), _int(parts[1], "style_range end")


def read_jobs(csv_path: str, out_dir: str) -> list[Job]:
    """Jobs from a batch CSV (columns: CSV_COLUMNS); input paths relative to the CSV's folder."""
    path = Path(csv_path)
    if not path.is_file():
        raise UsageError(f"{csv_path}: CSV file does not exist")
    if not out_dir:
        raise UsageError("--csv needs --out-dir")
    if not Path(out_dir).is_dir():
        raise UsageError(f"{out_dir}: output directory does not exist")
    root = os.path.realpath(out_dir)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
            header = rows[0].keys() if rows else []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise UsageError(f"{csv_path}: cannot read the CSV: {e}") from None
    if not rows:
        raise UsageError(f"{csv_path}: no jobs (a header row and at least one job row are needed)")
    unknown = [c for c in header if c is not None and c.strip() not in CSV_COLUMNS]
    if unknown:
        raise UsageError(f"{csv_path}: unknown column(s) {', '.join(unknown)}; known: {', '.join(CSV_COLUMNS)}")
    base = path.parent

    def rel(v):
        return str(v if Path(v).is_absolute() else base / v)

    jobs = []
    for n, row in enumerate(rows, start=2):
        where = f"{csv_path}, line {n}"
        if None in row:
            raise UsageError(f"{where}: {len(row) - 1 + len(row[None])} cells, but the header names {len(row) - 1}")
        cell = {k.strip(): (v or "").strip() for k, v in row.items()}
        try:
            rng = None
            if cell.get("style_range"):
                rng = _split_range(cell["style_range"])
            elif cell.get("style_range_start") or cell.get("style_range_end"):
                rng = (_int(cell.get("style_range_start") or 0, "style_range_start"),
                       _int(cell.get("style_range_end") or -1, "style_range_end"))
            blend = cell.get("blend") or None
            job = Job(
                line=n,
                csv=csv_path,
                audio=rel(cell["audio"]) if cell.get("audio") else None,
                style=rel(cell["style"]) if cell.get("style") else None,
                style_range=rng,
                label=cell.get("label") or None,
                blend=rel(blend) if blend and _is_bvh_ref(blend) else blend,
                blend_weight=_float(cell["blend_weight"], "blend_weight") if cell.get("blend_weight") else None,
                out=str(Path(out_dir) / cell["out"]) if cell.get("out") else None,
                seed=_int(cell["seed"], "seed") if cell.get("seed") else 0,
                options=options_from(cell, lambda o: o.name),
                first_pose=rel(cell["first_pose"]) if cell.get("first_pose") else None,
            )
        except UsageError as e:
            raise UsageError(f"{where}: {e}") from None
        if not job.out:
            raise UsageError(f"{where}: the out column is empty")
        target = os.path.realpath(job.out)
        if os.path.isabs(cell["out"]) or os.path.commonpath([root, target]) != root:
            raise UsageError(f"{where}: out {cell['out']!r} lies outside --out-dir {out_dir}; give a path inside it")
        if _same_file(job.out, path):
            raise UsageError(f"{where}: out {cell['out']!r} is the CSV itself")
        jobs.append(job)
    seen: dict[str, int] = {}
    for j in jobs:
        key = os.path.realpath(j.out)
        if key in seen:
            raise UsageError(f"{j.where}: writes the same output as line {seen[key]}: {j.out}")
        seen[key] = j.line
    return jobs


def cmd_generate(args) -> int:
    from .errors import GestureError
    from .generate import resolve_checkpoint, resolve_device

    if args.csv:
        if args.keep or args.regenerate:
            raise UsageError("--keep and --regenerate mend one take; they do not combine with --csv")
        if args.out or args.audio or args.style or args.label:
            raise UsageError("--csv takes its jobs from the file; do not combine it with --audio/--style/--label/--out")
        jobs = read_jobs(args.csv, args.out_dir)
    else:
        if args.out_dir:
            raise UsageError("--out-dir is for batch mode (--csv); use --out for one job")
        if args.style and args.label:
            raise UsageError("--style and --label are mutually exclusive")
        if not args.audio:
            raise UsageError("--audio is required")
        if not args.style and not args.label:
            raise UsageError("one of --style (a BVH) or --label (a stored style) is required")
        jobs = [
            Job(
                audio=args.audio,
                style=args.style,
                style_range=tuple(args.style_range) if args.style_range else None,
                label=args.label,
                blend=args.blend,
                blend_weight=args.blend_weight,
                out=args.out,
                seed=args.seed,
                options=options_from({o.name: getattr(args, o.name) for o in OPTIONS}),
                first_pose=args.first_pose,
                keep=args.keep,
                regenerate=tuple(_int(v, "--regenerate") for v in args.regenerate) if args.regenerate else None,
            )
        ]
        _check_out(args.out)
    device = resolve_device(args.device)
    loaded = resolve_checkpoint(args.checkpoint, device)
    prepared = []
    for job in jobs:
        try:
            prepared.append(prepare(job, loaded))
        except (UsageError, GestureError) as e:
            if not args.csv:
                raise
            raise UsageError(f"{job.where}: {_one_line(e)}") from None
    if not args.csv:
        run_job(prepared[0], loaded, device, args.quiet)
        return 0
    return run_batch(prepared, loaded, device, args)


def run_batch(prepared: list[Prepared], loaded, device, args) -> int:
    """Run every checked job; one failing while it runs is reported with its line and the rest still run (unless
    --stop-on-error). stdout lists the outputs written; exit code 1 when any job failed."""
    from .errors import Cancelled

    failed = []
    for k, p in enumerate(prepared):
        try:
            run_job(p, loaded, device, args.quiet)
        except (Cancelled, KeyboardInterrupt):
            raise
        except Exception as e:  # a run-time failure of this job: say so, keep the others
            failed.append(str(p.job.line))
            print(f"gesture: error: {p.job.where}: {type(e).__name__}: {_one_line(e)} ({p.out} not written)",
                  file=sys.stderr)
            if args.stop_on_error:
                rest = [str(q.job.line) for q in prepared[k + 1 :]]
                if rest:
                    print(f"gesture: --stop-on-error: line(s) {', '.join(rest)} not run", file=sys.stderr)
                break
            continue
        print(p.out)
    if failed:
        print(f"gesture: {len(failed)} of {len(prepared)} job(s) failed (line(s) {', '.join(failed)}); the outputs "
              "listed on stdout were written", file=sys.stderr)
        return EXIT_FAILURE
    return 0


def cmd_info(args) -> int:
    from .generate import join_frames, model_geometry, resolve_checkpoint

    loaded = resolve_checkpoint(args.checkpoint)
    cfg = loaded.config
    cfg_d = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
    window, _, kinds = model_geometry(cfg)
    print(f"checkpoint:     {loaded.path}")
    print(f"format version: {loaded.format_version}")
    print(f"preset:         {loaded.preset or 'custom'}")
    print(f"parameters:     {loaded.n_parameters:,}")
    print(f"window:         {window} frames ({window / 60:.2f} s), {join_frames(window)} shared with the next")
    print(f"diffusion:      {loaded.diffusion_steps} steps")
    print(f"audio inputs:   {', '.join(kinds)}")
    print(f"skeleton:       {loaded.skeleton.n_joints} joints")
    print(f"labels ({len(loaded.labels)}):    {', '.join(loaded.labels) if loaded.labels else '(none)'}")
    print(f"guidance:       style {loaded.guidance():g} (the default; 1 = off)")
    end_t = loaded.end_t()
    print(f"sampling ends:  t = {end_t}" + (" (the whole chain)" if end_t == 0 else
                                            " (the chain stops there and keeps its clean estimate)"))
    retime = loaded.retime()
    print("retiming:       " + (f"stroke ends moved onto the speech's onsets by up to {retime:g} s" if retime else
                                  "off (the motion keeps its sampled timing)"))
    smooth = loaded.smooth()
    print("smoothing:      " + (f"a Gaussian of sd {smooth:g} frames over time" if smooth else "off"))
    print("training:       " + (json.dumps(loaded.training_info, sort_keys=True) if loaded.training_info else "(none recorded)"))
    print("config:")
    for k, v in cfg_d.items():
        print(f"  {k}: {json.dumps(v)}")
    return 0


def main(argv=None) -> int:
    from .cores import share_cpu_cores
    from .errors import Cancelled, GestureError

    share_cpu_cores()  # before torch loads: a busy machine must not make the job slower than one thread
    import warnings

    warnings.showwarning = _note  # notes (e.g. a style example cut to its first minute): one line each

    try:
        args = build_parser().parse_args(argv)
        return cmd_generate(args) if args.command == "generate" else cmd_info(args)
    except UsageError as e:
        print(f"gesture: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except Cancelled:
        print("gesture: cancelled", file=sys.stderr)
        return EXIT_CANCELLED
    except GestureError as e:
        print(f"gesture: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("gesture: interrupted", file=sys.stderr)
        return EXIT_CANCELLED
    except Exception as e:  # an internal failure: still one line, but a different exit code
        print(f"gesture: internal error: {type(e).__name__}: {_one_line(e)}", file=sys.stderr)
        return EXIT_FAILURE


def run() -> None:
    """The `gesture` command: main(), then exit without the interpreter's teardown. Unloading torch at exit took
    about 0.5 s of every run here; by the time main returns every output is written, renamed and closed (see
    write_atomically), so only the standard streams need flushing."""
    rc = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing more can be said
            pass
    os._exit(rc)


def _note(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"gesture: note: {' '.join(str(message).split())}", file=sys.stderr)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


if __name__ == "__main__":
    run()
