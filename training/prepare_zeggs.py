"""Turn the published ZeroEGGS dataset (info.csv + clean/NNN_Style_K.bvh/.wav) into memory-mappable arrays.

Usage: ``python -m training.prepare_zeggs --src DATA_DIR --out PREPARED_DIR``

Every take is put on the canonical 75-joint skeleton (rest offsets replaced, joints reordered to
dataset order), turned to face +Z (median head direction, ``normalize_facing``), and stored twice:
as recorded and mirrored (``mirror``, same style, same audio). Audio features at 16 kHz / 60 fps
(log-mel 80, energy, raw chunks) are stored once per recorded take; the mirrored take points at
the same audio rows. Normalisation statistics cover the training split including mirrored takes.

Output folder (written into a temporary sibling and renamed at the end, so a crash never leaves a
half-written corpus behind):

- ``motion.npy``   (N, 1131) float32 pose features of all takes, concatenated
- ``mel.npy`` (M, 80), ``energy.npy`` (M, 1), ``raw.npy`` (M, 267) float32 audio features
- ``wave.npy``     (N_samples,) float32 16 kHz waveform of every take, concatenated (sample 0 of a take = its frame 0):
  what the 100 fps fbank of the pretrained AST is cut from, window by window, as generation cuts it
- ``stats.npz``    FeatureStats arrays (mean, std) of the pose features, no pickled objects
- ``audio_stats.npz`` per audio kind ``KIND.mean`` / ``KIND.std`` (training split)
- ``index.json``   format version, skeleton, root joint of the features (``--root-joint``), labels, and per take: name, source files, style,
  label index, split, mirrored, motion [start, end), audio [audio_start, audio_end), waveform
  [wave_start, wave_end); ``audio_kinds``, the audio inputs the corpus can feed a model
  (``ModelConfig.audio_kinds``); plus per-style frame ranges per split.

The rows of ``info.csv`` whose ``anim_bvh`` ends in ``_mirror.bvh`` (ZeroEGGS' own mirrored
copies) are folded into their source take: this script mirrors every take itself.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gesture_core.errors import ConfigError, DatasetError, GestureError
from gesture_core.motion import Motion
from gesture_core.skeleton import Skeleton, zeggs, zeggs_labels

FORMAT_VERSION = 2  # 2: wave.npy, so models with the pretrained AST (fbank) can train
FPS = 60
AUDIO_KINDS = ("mel", "energy", "raw")  # stored per 60 fps frame
CORPUS_KINDS = (*AUDIO_KINDS, "fbank")  # what a corpus of this version feeds a model ("fbank": cut from wave.npy)
MAX_MISMATCH_S = 1.0  # audio vs motion length: beyond this (or MAX_MISMATCH_FRAC) the take is rejected
MAX_MISMATCH_FRAC = 0.05
_NAME_RE = re.compile(r"^(\d+)_([A-Za-z]+)_(\d+)$")


@dataclass
class TakeRow:
    """One recorded take as listed in info.csv."""

    name: str  # NNN_Style_K
    style: str
    validation: bool
    bvh: Path
    wav: Path


def _truthy(value: str, path: Path, line: int) -> bool:
    v = value.strip().lower()
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no", ""):
        return False
    raise DatasetError(path, f"validation column must be TRUE or FALSE, got {value!r}", line=line)


def find_layout(src: Path) -> tuple[Path, Path]:
    """(info.csv, folder of the clean takes) for a dataset folder as published, or the clean folder itself."""
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(src, "dataset folder does not exist")
    for info in (src / "info.csv", src.parent / "info.csv"):
        if info.is_file():
            break
    else:
        raise DatasetError(src / "info.csv", "info.csv not found (expected in the dataset folder)")
    clean = src / "clean" if (src / "clean").is_dir() else src
    return info, clean


def read_info(info: Path, clean: Path) -> list[TakeRow]:
    """Parse info.csv into one row per recorded take (``_mirror`` rows folded in), checking every file exists."""
    labels = set(zeggs_labels())
    try:
        text = info.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise DatasetError(info, f"cannot read: {e}") from None
    reader = csv.DictReader(text.splitlines())
    need = {"audio_filename", "anim_bvh", "style", "validation"}
    missing = need - set(reader.fieldnames or [])
    if missing:
        raise DatasetError(info, f"missing columns {sorted(missing)}", line=1)
    takes: dict[str, TakeRow] = {}
    for line, row in enumerate(reader, start=2):
        bvh_name = (row["anim_bvh"] or "").strip()
        wav_name = (row["audio_filename"] or "").strip()
        style = (row["style"] or "").strip()
        if not bvh_name or not wav_name:
            raise DatasetError(info, "row without anim_bvh or audio_filename", line=line)
        stem = Path(bvh_name).stem
        mirrored_row = stem.endswith("_mirror")
        if mirrored_row:
            stem = stem[: -len("_mirror")]
        m = _NAME_RE.match(stem)
        if not m:
            raise DatasetError(info, f"take name {bvh_name!r} does not follow NNN_Style_K", line=line)
        if style not in labels:
            raise DatasetError(info, f"unknown style {style!r} (known: {', '.join(sorted(labels))})", line=line)
        if m.group(2) != style:
            raise DatasetError(info, f"file {bvh_name!r} is named for style {m.group(2)!r} but the row says {style!r}", line=line)
        if Path(wav_name).stem != stem:
            raise DatasetError(info, f"audio {wav_name!r} does not match animation {bvh_name!r}", line=line)
        val = _truthy(row["validation"] or "", info, line)
        if stem in takes:
            if takes[stem].validation != val and not mirrored_row:
                raise DatasetError(info, f"take {stem} listed twice with different validation flags", line=line)
            continue
        takes[stem] = TakeRow(stem, style, val, clean / f"{stem}.bvh", clean / wav_name)
    if not takes:
        raise DatasetError(info, "lists no takes: the corpus is empty")
    for t in takes.values():
        for p in (t.bvh, t.wav):
            if not p.is_file():
                raise DatasetError(p, f"listed in {info.name} but missing")
    listed = {t.bvh.name for t in takes.values()} | {t.wav.name for t in takes.values()}
    for p in sorted(clean.iterdir()):
        if p.suffix.lower() in (".bvh", ".wav") and p.name not in listed and not p.stem.endswith("_mirror"):
            raise DatasetError(p, f"not listed in {info} (unmatched file)")
    return sorted(takes.values(), key=lambda t: t.name)


def canonical_motion(motion: Motion, path: Path, canon: Skeleton) -> Motion:
    """Put a take on the canonical skeleton: same joints (reordered by name), canonical rest offsets."""
    names = motion.skeleton.names
    missing = motion.skeleton.missing_joints(canon.names)
    extra = [n for n in names if n not in set(canon.names)]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing joints {missing}")
        if extra:
            parts.append(f"unexpected joints {extra}")
        raise DatasetError(path, "not the ZeroEGGS 75-joint skeleton: " + "; ".join(parts))
    order = np.array([names.index(n) for n in canon.names])
    file_parents = motion.skeleton.parents
    for j, src_j in enumerate(order):
        p = file_parents[src_j]
        want = canon.parents[j]
        got = names[p] if p >= 0 else None
        if (got is None) != (want < 0) or (want >= 0 and got != canon.names[want]):
            raise DatasetError(path, f"joint {canon.names[j]!r} has parent {got!r}, expected {canon.names[want] if want >= 0 else None!r}")
    pos = np.broadcast_to(canon.offsets, (motion.n_frames,) + canon.offsets.shape).copy()
    pos[:, 0] = motion.positions[:, order[0]]
    return Motion(canon, motion.fps, pos, motion.rotations[:, order])


def _check_lengths(n_motion: int, n_audio: int, path: Path, max_s: float, max_frac: float) -> int:
    diff = abs(n_motion - n_audio)
    longest = max(n_motion, n_audio, 1)
    if diff / FPS > max_s or diff / longest > max_frac:
        raise DatasetError(
            path,
            f"audio ({n_audio / FPS:.2f} s) and motion ({n_motion / FPS:.2f} s) differ by {diff / FPS:.2f} s; "
            f"allowed {max_s} s and {max_frac:.0%}",
        )
    return min(n_motion, n_audio)


def process_take(row: TakeRow, canon: Skeleton, max_s: float, max_frac: float, root_joint: str):
    """(features, mirrored features, audio feature dict, 16 kHz wave) for one take, trimmed to a common length."""
    from gesture_core import audio as gaudio
    from gesture_core.bvh import read_bvh
    from gesture_core.features import mirror, motion_to_features, normalize_facing

    try:
        motion = read_bvh(row.bvh)
    except GestureError:
        raise
    except Exception as e:  # a parser bug must still name the file
        raise DatasetError(row.bvh, f"cannot read BVH: {e}") from e
    if abs(motion.fps - FPS) > 0.5:
        raise DatasetError(row.bvh, f"frame rate {motion.fps:.2f} fps, expected {FPS}")
    motion = canonical_motion(motion, row.bvh, canon)
    wave = gaudio.load_audio(row.wav, sr=gaudio.SAMPLE_RATE)
    n_audio = gaudio.n_frames_for(len(wave), gaudio.SAMPLE_RATE, FPS)
    n = _check_lengths(motion.n_frames, n_audio, row.wav, max_s, max_frac)
    if n < 2:
        raise DatasetError(row.bvh, f"take has only {n} frames")
    motion = motion.slice(0, n)
    motion = normalize_facing(motion)
    feats = np.asarray(motion_to_features(motion, root_joint), dtype=np.float32)
    feats_m = np.asarray(motion_to_features(mirror(motion), root_joint), dtype=np.float32)
    af = gaudio.compute_features(wave, sr=gaudio.SAMPLE_RATE, fps=FPS, n_frames=n)
    audio = {k: np.asarray(af.as_array(k), dtype=np.float32).reshape(n, -1) for k in AUDIO_KINDS}
    for name, arr in [("motion", feats), ("mirrored motion", feats_m)] + list(audio.items()):
        if not np.all(np.isfinite(arr)):
            raise DatasetError(row.bvh if "motion" in name else row.wav, f"non-finite values in {name} features")
    wave = np.ascontiguousarray(wave[: int(round(n * gaudio.SAMPLE_RATE / FPS))], dtype=np.float32)
    return feats, feats_m, audio, wave


def _concat_to_npy(path: Path, parts: list[Path]) -> int:
    """Concatenate per-take .npy parts into one .npy without holding them all in memory."""
    from numpy.lib.format import open_memmap

    arrs = [np.load(p, mmap_mode="r") for p in parts]
    total = sum(a.shape[0] for a in arrs)
    out = open_memmap(path, mode="w+", dtype=np.float32, shape=(total,) + arrs[0].shape[1:])
    at = 0
    for a in arrs:
        out[at : at + len(a)] = a
        at += len(a)
    out.flush()
    del out
    return total


def prepare(src, out, max_mismatch_s: float = MAX_MISMATCH_S, max_mismatch_frac: float = MAX_MISMATCH_FRAC,
            log=print, root_joint: str | None = None) -> dict:
    """Prepare the dataset at ``src`` into ``out`` (replaced atomically); returns the index dict.

    root_joint: the joint that defines the features' root (default features.ROOT_JOINT, Hips; "Spine2" gives
    ZeroEGGS's own processed features)."""
    from gesture_core import audio as gaudio
    from gesture_core.features import ROOT_JOINT, FeatureStats, feature_size

    root_joint = root_joint or ROOT_JOINT

    src, out = Path(src), Path(out)
    info, clean = find_layout(src)
    rows = read_info(info, clean)
    canon = zeggs()
    if root_joint not in canon.names:
        raise ConfigError(f"--root-joint {root_joint!r} is not a joint of the ZeroEGGS skeleton")
    labels = zeggs_labels()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    parts_dir = tmp / "parts"
    parts_dir.mkdir(parents=True)
    try:
        takes, motion_parts, audio_parts, wave_parts = [], [], {k: [] for k in AUDIO_KINDS}, []
        m_at = a_at = w_at = 0
        t0 = time.time()
        for i, row in enumerate(rows):
            feats, feats_m, audio, wave = process_take(row, canon, max_mismatch_s, max_mismatch_frac, root_joint)
            n = len(feats)
            wave_parts.append(parts_dir / f"wave_{i:04d}.npy")
            np.save(wave_parts[-1], wave)
            for k in AUDIO_KINDS:
                p = parts_dir / f"{k}_{i:04d}.npy"
                np.save(p, audio[k])
                audio_parts[k].append(p)
            for mirrored, arr in ((False, feats), (True, feats_m)):
                p = parts_dir / f"motion_{i:04d}_{int(mirrored)}.npy"
                np.save(p, arr)
                motion_parts.append(p)
                takes.append({
                    "name": row.name + ("_mirror" if mirrored else ""),
                    "source_bvh": row.bvh.name,
                    "source_wav": row.wav.name,
                    "style": row.style,
                    "label": labels.index(row.style),
                    "split": "valid" if row.validation else "train",
                    "mirrored": mirrored,
                    "start": m_at,
                    "end": m_at + n,
                    "audio_start": a_at,
                    "audio_end": a_at + n,
                    "wave_start": w_at,
                    "wave_end": w_at + len(wave),
                })
                m_at += n
            a_at += n
            w_at += len(wave)
            log(f"[{i + 1}/{len(rows)}] {row.name}: {n} frames ({n / FPS:.1f} s), {time.time() - t0:.0f} s elapsed")
        _concat_to_npy(tmp / "motion.npy", motion_parts)
        for k in AUDIO_KINDS:
            _concat_to_npy(tmp / f"{k}.npy", audio_parts[k])
        _concat_to_npy(tmp / "wave.npy", wave_parts)
        shutil.rmtree(parts_dir)

        motion = np.load(tmp / "motion.npy", mmap_mode="r")
        train = [motion[t["start"] : t["end"]] for t in takes if t["split"] == "train"]
        if not train:
            raise DatasetError(info, "every take is marked validation: no training data for the statistics")
        stats = FeatureStats.compute(train)
        arrays = {k: np.asarray(v, dtype=np.float32) for k, v in stats.to_arrays().items()}
        np.savez(tmp / "stats.npz", **arrays)
        del motion, train
        # audio normalisation (stored in checkpoints as audio_stats; generation applies the same)
        audio_arrays = {}
        for k in AUDIO_KINDS:
            arr = np.load(tmp / f"{k}.npy", mmap_mode="r")
            st = FeatureStats.compute([arr[t["audio_start"] : t["audio_end"]] for t in takes
                                       if t["split"] == "train" and not t["mirrored"]])
            audio_arrays[f"{k}.mean"] = np.asarray(st.mean, dtype=np.float32)
            audio_arrays[f"{k}.std"] = np.asarray(st.std, dtype=np.float32)
            del arr
        np.savez(tmp / "audio_stats.npz", **audio_arrays)

        styles: dict[str, dict[str, list]] = {"train": {}, "valid": {}}
        for t in takes:
            styles[t["split"]].setdefault(t["style"], []).append([t["start"], t["end"]])
        index = {
            "format_version": FORMAT_VERSION,
            "fps": FPS,
            "feature_dim": int(feature_size(canon.n_joints)),
            "audio_dims": {k: int(np.load(tmp / f"{k}.npy", mmap_mode="r").shape[1]) for k in AUDIO_KINDS},
            "audio_kinds": list(CORPUS_KINDS),
            "wave_rate": gaudio.SAMPLE_RATE,
            "n_frames": m_at,
            "n_audio_frames": a_at,
            "labels": labels,
            "skeleton": canon.to_dict(),
            "root_joint": root_joint,
            "source": str(src.resolve()),
            "takes": takes,
            "style_ranges": styles,
        }
        (tmp / "index.json").write_text(json.dumps(index, indent=1))
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
        if old.exists():
            shutil.rmtree(old)
        return index
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.prepare_zeggs", description=__doc__.split("\n")[0])
    ap.add_argument("--src", required=True, help="dataset folder holding info.csv and clean/")
    ap.add_argument("--out", required=True, help="output folder (replaced atomically)")
    ap.add_argument("--max-mismatch-s", type=float, default=MAX_MISMATCH_S)
    ap.add_argument("--max-mismatch-frac", type=float, default=MAX_MISMATCH_FRAC)
    ap.add_argument("--root-joint", default=None,
                    help="joint whose ground projection and facing define the features' root (default Hips; "
                    "Spine2 = ZeroEGGS's processed features)")
    args = ap.parse_args(argv)
    try:
        index = prepare(args.src, args.out, args.max_mismatch_s, args.max_mismatch_frac, root_joint=args.root_joint)
    except GestureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n_train = sum(t["end"] - t["start"] for t in index["takes"] if t["split"] == "train")
    print(f"wrote {args.out}: {len(index['takes'])} takes (incl. mirrored), {index['n_frames']} frames, {n_train} train")
    return 0


if __name__ == "__main__":
    sys.exit(main())
