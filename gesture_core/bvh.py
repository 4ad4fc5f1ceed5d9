"""BVH reading and writing: any channel layout per joint, End Sites, and fast bulk parsing of the MOTION block.

The skeleton keeps each joint's channel list so that writing a read file reproduces its layout. Euler
channels compose in the order listed (intrinsic): "Zrotation Yrotation Xrotation" is R = Rz @ Ry @ Rx.
A joint's position channels replace its rest offset (for the root they give the world position).
"""

from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path

import numpy as np

from .errors import BVHError
from .motion import Motion
from .rotations import euler_to_quat, quat_mul, quat_normalize, quat_to_euler
from .skeleton import JOINT_CHANNELS, ROOT_CHANNELS, Skeleton

_CHANNEL_NAMES = {f"{a}{k}".lower(): f"{a}{k}" for a in "XYZ" for k in ("position", "rotation")}
_CHUNK = 1024  # frames per Euler-conversion batch
_MOTION_RE = re.compile(r"^[ \t]*MOTION\b", re.MULTILINE)
_FRAMES_RE = re.compile(r"[ \t]*Frames[ \t]*:[ \t]*(\S*)[ \t]*\r?$")
_FRAME_TIME_RE = re.compile(r"[ \t]*Frame[ \t]+Time[ \t]*:[ \t]*(\S*)[ \t]*\r?$")
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")  # plain decimal
_COUNT_RE = re.compile(r"[0-9]{1,12}")  # ASCII digits only: str.isdigit() also takes '²', which int() refuses
# Bounds on what a usable file holds: mocap needs far less, and past them the motion math overflows.
MAX_VALUE = 1e6  # |offset|, |position| (cm: 10 km) and |angle| (degrees: ~2800 turns)
MIN_FPS, MAX_FPS = 1.0, 1000.0
MAX_FILE_BYTES = 200_000_000  # ~23 minutes of the 75-joint rig at 60 fps; parsing takes ~5x this in memory


def read_bvh(path) -> Motion:
    """Read a BVH file into a Motion whose skeleton carries the file's channels and End Sites."""
    path = Path(path)
    try:
        st = os.stat(path)  # before opening: opening a FIFO blocks, reading /dev/zero never ends
        if stat.S_ISDIR(st.st_mode):
            raise BVHError(path, "is a directory, not a BVH file")
        if not stat.S_ISREG(st.st_mode):
            raise BVHError(path, "not a regular file (a device, FIFO or socket)")
        if st.st_size > MAX_FILE_BYTES:
            raise BVHError(path, f"file is {st.st_size / 1e6:.0f} MB; at most {MAX_FILE_BYTES / 1e6:.0f} MB is read")
        data = path.read_bytes()
    except FileNotFoundError:
        raise BVHError(path, "file not found") from None
    except OSError as e:
        raise BVHError(path, f"cannot read file ({e.strerror or e})") from None
    if b"\x00" in data[:65536]:
        raise BVHError(path, "binary file, not a text BVH")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # joint names in legacy encodings; the structure is ASCII
    return parse_bvh_text(text, path)


# --- hierarchy -----------------------------------------------------------------------------------


def _tokens(text: str):
    """(token, line number) pairs; braces are tokens even when glued to a name."""
    for lineno, line in enumerate(text.splitlines(), 1):
        for tok in line.replace("{", " { ").replace("}", " } ").split():
            yield tok, lineno


class _Hierarchy:
    def __init__(self):
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[list[float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: dict[int, np.ndarray] = {}


def _parse_hierarchy(text: str, path, motion_found: bool) -> _Hierarchy:
    h = _Hierarchy()
    toks = _tokens(text)
    last_line = max(1, text.count("\n") + (0 if text.endswith("\n") else 1))

    def nxt(what):
        try:
            return next(toks)
        except StopIteration:
            raise _eof(what) from None

    def _eof(what):
        if stack:
            kind, name, line = stack[-1]
            label = "End Site" if kind == "end" else f"joint {name!r}"
            if motion_found:
                return BVHError(
                    path,
                    f"unbalanced braces: MOTION reached while the '{{' of {label} (line {line}) is still open",
                    last_line,
                )
            return BVHError(
                path,
                f"truncated hierarchy: file ends inside {label} (its '{{' at line {line} is never closed)",
                last_line,
            )
        return BVHError(path, f"truncated hierarchy: file ends while expecting {what}", last_line)

    def number(what):
        tok, line = nxt(what)
        v, bad = _number(tok)
        if bad == "non-numeric":
            raise BVHError(path, f"expected a number for {what}, got {tok[:40]!r}", line)
        if bad:
            raise BVHError(path, f"{what} is {bad} ({tok[:40]}; |value| must be <= {MAX_VALUE:,.0f})", line)
        return v

    stack: list[tuple[str, str, int]] = []  # (kind, name, line of '{'); kind "joint" or "end"
    joint_stack: list[int] = []
    tok, line = nxt("HIERARCHY")
    if tok.upper() != "HIERARCHY":
        raise BVHError(path, f"not a BVH file: expected 'HIERARCHY', found {tok[:40]!r}", line)
    tok, line = nxt("ROOT")
    if tok.upper() != "ROOT":
        raise BVHError(path, f"expected 'ROOT' after HIERARCHY, found {tok[:40]!r}", line)
    pending = ("joint", *nxt("a root joint name"), -1)
    while True:
        if pending is not None:
            kind, name, name_line, parent = pending
            pending = None
            tok, line = nxt("'{'")
            if tok != "{":
                raise BVHError(
                    path,
                    f"expected '{{' after {'End Site' if kind == 'end' else 'joint ' + repr(name)}, found {tok!r}",
                    line,
                )
            stack.append((kind, name, line))
            if kind == "joint":
                if name in h.names:
                    raise BVHError(path, f"duplicate joint name {name!r}", name_line)
                h.names.append(name)
                h.parents.append(parent)
                h.offsets.append([0.0, 0.0, 0.0])
                h.channels.append(())
                joint_stack.append(len(h.names) - 1)
            continue
        tok, line = nxt("'}'")
        key = tok.upper()
        kind = stack[-1][0]
        if key == "OFFSET":
            off = [number("OFFSET x"), number("OFFSET y"), number("OFFSET z")]
            if kind == "end":
                h.end_sites[joint_stack[-1]] = np.array(off)
            else:
                h.offsets[joint_stack[-1]] = off
        elif key == "CHANNELS" and kind == "joint":
            ctok, cline = nxt("the channel count")
            if not _COUNT_RE.fullmatch(ctok) or int(ctok) > 6:
                raise BVHError(path, f"CHANNELS count must be 0-6, got {ctok!r}", cline)
            chans = []
            for _ in range(int(ctok)):
                c, cl = nxt("a channel name")
                if c.lower() not in _CHANNEL_NAMES:
                    raise BVHError(path, f"unknown channel {c!r} (expected X/Y/Z position or rotation)", cl)
                chans.append(_CHANNEL_NAMES[c.lower()])
            if len(set(chans)) != len(chans):
                raise BVHError(path, f"joint {stack[-1][1]!r} repeats a channel: {' '.join(chans)}", cline)
            h.channels[joint_stack[-1]] = tuple(chans)
        elif key == "JOINT" and kind == "joint":
            pending = ("joint", *nxt("a joint name"), joint_stack[-1])
        elif key == "END" and kind == "joint":
            site, sl = nxt("'Site'")
            if site.upper() != "SITE":
                raise BVHError(path, f"expected 'End Site', found 'End {site}'", sl)
            pending = ("end", "End Site", sl, joint_stack[-1])
        elif tok == "}":
            kind, _, _ = stack.pop()
            if kind == "joint":
                joint_stack.pop()
            if not stack:
                break
        elif key == "ROOT":
            raise BVHError(path, "unbalanced braces: a second ROOT starts inside the first joint's '{'", line)
        else:
            raise BVHError(
                path,
                f"unexpected {tok[:40]!r} inside {'End Site' if kind == 'end' else 'joint ' + repr(stack[-1][1])}",
                line,
            )
    # anything after the root's closing brace
    for tok, line in toks:
        if tok == "}":
            raise BVHError(path, "unbalanced braces: '}' after the root joint was closed", line)
        if tok.upper() == "ROOT":
            raise BVHError(path, "more than one ROOT: only single-rooted skeletons are supported", line)
        raise BVHError(path, f"unexpected {tok[:40]!r} after the hierarchy (expected MOTION)", line)
    return h


# --- motion block --------------------------------------------------------------------------------


def _number(tok: str) -> tuple[float | None, str | None]:
    """(value, problem or None): float() alone also takes '1_0' and non-ASCII digits, which BVH numbers are not."""
    try:
        v = float(tok)
    except ValueError:
        return None, "non-numeric"
    if not math.isfinite(v):
        return v, "non-finite"
    if not _NUMBER_RE.fullmatch(tok):
        return v, "non-numeric"
    return v, "out of range" if abs(v) > MAX_VALUE else None


def _header_value(line, regex, label, path, lineno):
    m = regex.match(line)
    if m is None:
        raise BVHError(path, f"missing '{label}' line after MOTION (found {line.strip()[:60]!r})", lineno)
    return m.group(1)


def _diagnose_rows(lines, first_line, n_cols, path):
    """Slow path, only when the bulk parse failed: find the first bad line and say what is wrong."""
    for i, line in enumerate(lines):
        toks = line.split()
        if not toks:
            continue
        for t in toks:
            bad = _number(t)[1]
            if bad == "out of range":
                raise BVHError(path, f"value {t} in frame data is out of range (|value| <= {MAX_VALUE:,.0f} cm or "
                                     "degrees)", first_line + i)
            if bad:
                raise BVHError(path, f"{bad} value {t[:40]!r} in frame data", first_line + i)
        if len(toks) != n_cols:
            raise BVHError(
                path, f"frame row has {len(toks)} values, the hierarchy's channels need {n_cols}", first_line + i
            )
    raise BVHError(path, "frame data could not be parsed", first_line)


def _parse_rows(body: str, first_line: int, n_cols: int, path) -> np.ndarray:
    """(rows, n_cols) float64 from the frame lines.

    np.loadtxt's C reader over the list of lines measured fastest here (faster than np.fromstring per line
    or on the whole block, and 2-4x faster than float() per token) and itself rejects ragged rows and
    non-numbers; on any failure the slow diagnosis finds the exact line and reason.
    """
    lines = body.splitlines()
    if not any(line.strip() for line in lines):  # stops at the first data row
        return np.zeros((0, n_cols))
    try:
        data = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        _diagnose_rows(lines, first_line, n_cols, path)
    if data.shape[1] != n_cols or not (data.max() <= MAX_VALUE and data.min() >= -MAX_VALUE):  # NaN fails too
        _diagnose_rows(lines, first_line, n_cols, path)
    return data


def parse_bvh_text(text: str, path="<memory>") -> Motion:
    """Parse BVH text; errors are BVHError naming `path` and, where one applies, the line."""
    if "\x00" in text[:65536]:
        raise BVHError(path, "binary file, not a text BVH")
    if not text or text.isspace():  # isspace stops at the first visible character
        raise BVHError(path, "empty file")
    m = _MOTION_RE.search(text)
    head = text if m is None else text[: m.start()]
    h = _parse_hierarchy(head, path, motion_found=m is not None)
    if m is None:
        raise BVHError(path, "missing MOTION section after the hierarchy")
    motion_line = text.count("\n", 0, m.start()) + 1

    # "Frames:" and "Frame Time:" lines, then the data rows
    pos = m.end()
    nl = text.find("\n", pos)
    pos = len(text) if nl < 0 else nl + 1
    header = []
    while len(header) < 2 and pos < len(text):
        nl = text.find("\n", pos)
        end = len(text) if nl < 0 else nl
        if text[pos:end].strip():
            header.append((text[pos:end], text.count("\n", 0, pos) + 1))
        pos = end + 1
    if not header:
        raise BVHError(path, "missing 'Frames:' line after MOTION", motion_line)
    frames_line = header[0][1]
    frames_tok = _header_value(header[0][0], _FRAMES_RE, "Frames:", path, frames_line)
    if not _COUNT_RE.fullmatch(frames_tok):
        raise BVHError(path, f"'Frames:' must be a whole number, got {frames_tok[:40]!r}", frames_line)
    n_frames = int(frames_tok)
    if len(header) < 2:
        raise BVHError(path, "missing 'Frame Time:' line after 'Frames:'", frames_line)
    ft_line = header[1][1]
    ft_tok = _header_value(header[1][0], _FRAME_TIME_RE, "Frame Time:", path, ft_line)
    frame_time, bad = _number(ft_tok)
    if bad == "non-numeric":
        raise BVHError(path, f"'Frame Time:' is not a number ({ft_tok[:40]!r})", ft_line)
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(path, f"'Frame Time:' must be positive, got {ft_tok[:40]}", ft_line)
    fps = _fps_from_frame_time(frame_time) if frame_time > 1e-9 else math.inf
    if not MIN_FPS <= fps <= MAX_FPS:
        raise BVHError(
            path, f"'Frame Time: {ft_tok[:40]}' is {fps:.3g} fps; expected {MIN_FPS:g} to {MAX_FPS:g} fps", ft_line
        )
    if n_frames == 0:
        raise BVHError(path, "the file has zero frames ('Frames: 0')", frames_line)

    n_cols = sum(len(c) for c in h.channels)
    if n_cols == 0:
        raise BVHError(path, "the hierarchy declares no channels, so there is no motion to read")
    data = _parse_rows(text[pos:], ft_line + 1, n_cols, path) if pos < len(text) else np.zeros((0, n_cols))
    if len(data) != n_frames:
        raise BVHError(path, f"'Frames: {n_frames}' but the file has {len(data)} frame rows", frames_line)

    skel = Skeleton(h.names, h.parents, h.offsets, h.end_sites, [tuple(c) for c in h.channels])
    positions, rotations = _channels_to_motion(skel, data)
    return Motion(skel, fps, positions, rotations)


def _fps_from_frame_time(frame_time: float) -> float:
    """1 / frame_time, snapped to a whole rate when the file merely rounded it (0.0166667 -> 60, not 59.99988)."""
    fps = 1.0 / frame_time
    whole = round(fps)
    return float(whole) if whole > 0 and abs(fps - whole) < 1e-4 * fps else fps


def _channels_to_motion(skel: Skeleton, data: np.ndarray):
    """Frame rows (F, C) -> local positions (F, J, 3) and rotations (F, J, 4), grouped by Euler order."""
    n, j = len(data), skel.n_joints
    positions = np.empty((n, j, 3))
    positions[:] = skel.offsets
    rotations = np.zeros((n, j, 4))
    rotations[..., 0] = 1.0
    by_order: dict[str, tuple[list[int], list[int]]] = {}
    col = 0
    for ji, chans in enumerate(skel.channels):
        rot_cols, rot_axes = [], ""
        for c in chans:
            axis = "XYZ".index(c[0])
            if c.endswith("position"):
                positions[:, ji, axis] = data[:, col]
            else:
                rot_cols.append(col)
                rot_axes += c[0]
            col += 1
        if len(rot_axes) == 3:
            joints, cols = by_order.setdefault(rot_axes, ([], []))
            joints.append(ji)
            cols.extend(rot_cols)
        elif rot_axes:  # one or two rotation channels: compose the single-axis turns in the listed order
            q = rotations[:, ji]
            for c, axis in zip(rot_cols, rot_axes):
                half = np.radians(data[:, c]) / 2
                qa = np.zeros((n, 4))
                qa[:, 0] = np.cos(half)
                qa[:, 1 + "XYZ".index(axis)] = np.sin(half)
                q = quat_mul(q, qa)
            rotations[:, ji] = quat_normalize(q)
    for order, (joints, cols) in by_order.items():
        sel = joints if len(joints) < j else slice(None)
        # chunks of frames keep the temporaries in cache: on long takes this is memory bound otherwise
        for a in range(0, n, _CHUNK):
            angles = data[a : a + _CHUNK, cols].reshape(-1, len(joints), 3)
            rotations[a : a + _CHUNK, sel] = euler_to_quat(angles, order, degrees=True)
    return positions, rotations


# --- writing -------------------------------------------------------------------------------------


def _default_channels(n_joints: int) -> list[tuple[str, ...]]:
    return [ROOT_CHANNELS] + [JOINT_CHANNELS] * (n_joints - 1)


def _fmt(v) -> str:
    return f"{float(v):.6f}"


def _checked_channels(skel, channels) -> list[tuple[str, ...]]:
    """Per-joint channel tuples (default: the skeleton's own), or ValueError naming the joint that cannot be written."""
    chans = channels if channels is not None else (skel.channels or _default_channels(skel.n_joints))
    chans = [tuple(_CHANNEL_NAMES.get(str(c).lower(), c) for c in cs) for cs in chans]
    if len(chans) != skel.n_joints:
        raise ValueError(f"write_bvh: {len(chans)} channel lists for {skel.n_joints} joints")
    for ji, cs in enumerate(chans):
        bad = [c for c in cs if c not in _CHANNEL_NAMES.values()]
        rot = "".join(c[0] for c in cs if c.endswith("rotation"))
        if bad or len(set(cs)) != len(cs) or len(rot) not in (0, 3):
            raise ValueError(
                f"write_bvh: joint {skel.names[ji]!r} needs 0 or 3 distinct rotation channels and known names, got {cs}"
            )
    return chans


def _header(skel, chans, n_frames: int, fps: float) -> str:
    """HIERARCHY and the MOTION lines up to the first frame."""
    out = ["HIERARCHY"]
    children = [[] for _ in range(skel.n_joints)]
    for ji, p in enumerate(skel.parents):
        if p >= 0:
            children[p].append(ji)

    def emit(ji, depth):
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if depth == 0 else 'JOINT'} {skel.names[ji]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {' '.join(_fmt(v) for v in skel.offsets[ji])}")
        out.append(f"{ind}\tCHANNELS {len(chans[ji])}{''.join(' ' + c for c in chans[ji])}")
        for c in children[ji]:
            emit(c, depth + 1)
        if ji in skel.end_sites:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {' '.join(_fmt(v) for v in np.asarray(skel.end_sites[ji]).reshape(3))}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    # iterative order would be nicer for deep rigs, but BVH rigs are shallow (tens of levels)
    emit(0, 0)
    out += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {1.0 / fps:.10f}"]
    return "\n".join(out) + "\n"


def _rows(motion: Motion, chans) -> str:
    """The motion's frames as BVH data lines (each ending in a newline)."""
    columns = []
    for ji, cs in enumerate(chans):
        rot_order = "".join(c[0] for c in cs if c.endswith("rotation"))
        euler = quat_to_euler(motion.rotations[:, ji], rot_order, degrees=True) if rot_order else None
        for c in cs:
            axis = "XYZ".index(c[0])
            if c.endswith("position"):
                columns.append(motion.positions[:, ji, axis])
            else:
                columns.append(euler[:, rot_order.index(c[0])])
    data = np.stack(columns, axis=1) if columns else np.zeros((motion.n_frames, 0))
    row_fmt = " ".join(["%.6f"] * data.shape[1])
    data = np.where(np.abs(data) < 5e-7, 0.0, data)  # no "-0.000000"
    return "".join(row_fmt % tuple(r) + "\n" for r in data.tolist())


def write_bvh(motion: Motion, path, channels=None) -> None:
    """Write `motion` as BVH text.

    channels: per-joint channel tuples; default the skeleton's own (as read), which for a skeleton
    without channel info are root 6 (X/Y/Zposition Z/Y/Xrotation) and others 3 (Z/Y/Xrotation).
    Values get 6 decimals (degrees and the skeleton's unit), far below the 1e-4 round-trip tolerance.
    """
    chans = _checked_channels(motion.skeleton, channels)
    with open(os.fspath(path), "w", encoding="utf-8", newline="\n") as f:
        f.write(_header(motion.skeleton, chans, motion.n_frames, motion.fps))
        f.write(_rows(motion, chans))


def write_bvh_pieces(pieces, path, skeleton, n_frames: int, fps: float, channels=None) -> int:
    """Write consecutive Motion pieces (an iterable, e.g. generate_segments) as one BVH of n_frames frames, a piece
    at a time, so a take never has to be held whole; ValueError if the pieces do not add up to n_frames."""
    chans = _checked_channels(skeleton, channels)
    written = 0
    with open(os.fspath(path), "w", encoding="utf-8", newline="\n") as f:
        f.write(_header(skeleton, chans, n_frames, fps))
        for m in pieces:
            written += m.n_frames
            if written > n_frames:
                raise ValueError(f"write_bvh_pieces: the pieces run past the {n_frames} frames announced")
            f.write(_rows(m, chans))
    if written != n_frames:
        raise ValueError(f"write_bvh_pieces: {written} frames written, {n_frames} announced")
    return written


def splice_bvh(kept_path, part: Motion, start: int, path) -> None:
    """Write the BVH at kept_path to `path` with its frames start..start + part.n_frames - 1 replaced by `part`'s,
    every other line copied as it was (the kept frames stay the same text, not a re-rounded copy). `part` must be on
    the kept file's skeleton, joint for joint; ValueError otherwise."""
    kept = read_bvh(kept_path)
    if kept.skeleton.names != part.skeleton.names:
        raise ValueError("splice_bvh: the new frames are not on the kept take's skeleton, joint for joint")
    with open(os.fspath(kept_path), encoding="utf-8", newline="") as f:
        lines = f.read().splitlines(keepends=True)
    at = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith("frame time"))
    rows = [ln for ln in lines[at + 1 :] if ln.strip()]
    if len(rows) != kept.n_frames or not 0 <= start <= start + part.n_frames <= len(rows):
        raise ValueError(f"splice_bvh: frames {start}..{start + part.n_frames} do not lie in the take's {len(rows)}")
    newline = "\r\n" if lines[at].endswith("\r\n") else "\n"
    new = [r + newline for r in _rows(part, _checked_channels(kept.skeleton, None)).splitlines()]
    rows[start : start + part.n_frames] = new
    if rows and not rows[-1].endswith(("\n", "\r")):
        rows[-1] += newline
    with open(os.fspath(path), "w", encoding="utf-8", newline="") as f:
        f.write("".join(lines[: at + 1]) + "".join(rows))

