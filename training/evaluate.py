"""Evaluate a checkpoint on a prepared corpus: FGD, beat alignment, diversity, style accuracy, jitter,
foot sliding, with ablations (ground truth, the model, shuffled audio, shuffled style) in one table.

Usage: ``python -m training.evaluate --checkpoint C --data PREPARED_DIR --out REPORT_DIR``

``--data`` is a folder made by ``training.prepare_zeggs`` (or a raw corpus in the published layout,
which is prepared into ``REPORT_DIR/prepared`` first). Outputs ``report.md``, ``report.json``,
``per_style_accuracy.png`` and ``onsets_hand_speed.png``.

Protocol: every validation take (recorded, not mirrored) gives one test segment of ``--seconds``;
the style example is another stretch of the same take (the paper's training setup), so the target
style is the example's style. Shuffled audio pairs each segment's style example with another take's
audio and is scored against the segment's own audio onsets; shuffled style pairs the segment's audio
with an example from a take of a different style. The style classifier and the FGD autoencoder are
trained on ground-truth clips of the training split only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gesture_core.errors import ConfigError, GestureError
from training import metrics

STYLE_WINDOW = 300  # frames per classified clip (5 s)
EXAMPLE_FRAMES = 360  # style example length (6 s, inside the paper's 256-512 range... longer is allowed)


def _load_prepared(data: Path, out: Path) -> tuple[Path, dict]:
    if not (data / "index.json").is_file():
        if (data / "info.csv").is_file() or (data / "clean").is_dir():
            from training.prepare_zeggs import prepare

            target = out / "prepared"
            prepare(data, target)
            data = target
        else:
            raise GestureError(f"{data}: neither a prepared corpus (index.json) nor a dataset folder (info.csv)")
    return data, json.loads((data / "index.json").read_text())


class Corpus:
    """Prepared arrays plus helpers that turn a take's rows into world positions and audio features."""

    def __init__(self, folder: Path, index: dict):
        from gesture_core.skeleton import Skeleton

        self.index = index
        self.motion = np.load(folder / "motion.npy", mmap_mode="r")
        self.audio = {k: np.load(folder / f"{k}.npy", mmap_mode="r") for k in ("mel", "energy", "raw")}
        # the takes' waveform, for models that read the fbank (corpora prepared before it was stored have none)
        self.wave = np.load(folder / "wave.npy", mmap_mode="r") if (folder / "wave.npy").is_file() else None
        self.skeleton = Skeleton.from_dict(index["skeleton"])
        self.root_joint = index.get("root_joint", "Spine2")  # the features' root (older corpora: ZeroEGGS's)
        self.labels = index["labels"]
        self.takes = index["takes"]

    def motion_of(self, take: dict, a: int, b: int):
        from gesture_core.features import features_to_motion

        feats = np.asarray(self.motion[take["start"] + a : take["start"] + b])
        return features_to_motion(feats, self.skeleton, root_joint=self.root_joint)

    def positions(self, take: dict, a: int, b: int) -> np.ndarray:
        return self.motion_of(take, a, b).world()[1]

    def audio_of(self, take: dict, a: int, b: int):
        from gesture_core.audio import SAMPLE_RATE, AudioFeatures, mfcc_from_log_mel

        s = take["audio_start"]
        mel = np.asarray(self.audio["mel"][s + a : s + b])
        wave = None
        if self.wave is not None:
            w0 = take["wave_start"]
            wave = np.asarray(self.wave[w0 + round(a * SAMPLE_RATE / metrics.FPS) : w0 + round(b * SAMPLE_RATE / metrics.FPS)])
        return AudioFeatures(mel=mel, energy=np.asarray(self.audio["energy"][s + a : s + b]),
                             mfcc=mfcc_from_log_mel(mel), raw=np.asarray(self.audio["raw"][s + a : s + b]),
                             duration=(b - a) / metrics.FPS, wave=wave)

    def length(self, take: dict) -> int:
        return take["end"] - take["start"]


def _segments(corpus: Corpus, seconds: float, max_clips: int | None):
    """(take, segment [a, b), example [c, d)) for every whole segment of every validation take.

    A take of n frames gives n // seg segments, so long takes count more than once (11 clips made one clip 0.09
    of style accuracy); each example is up to EXAMPLE_FRAMES of the same take outside its segment (the longer of
    the stretches after and before it), never overlapping it. Ordered round-robin over takes, so ``max_clips``
    keeps as many takes as it can.
    """
    from gesture_core.generate import MIN_STYLE_FRAMES

    seg = int(round(seconds * metrics.FPS))
    per_take = []
    for t in corpus.takes:
        if t["split"] != "valid" or t["mirrored"]:
            continue
        n, rows = corpus.length(t), []
        for a in range(0, n - seg + 1, seg):
            b = a + seg
            after, before = (b, min(n, b + EXAMPLE_FRAMES)), (max(0, a - EXAMPLE_FRAMES), a)
            c, d = after if after[1] - after[0] >= before[1] - before[0] else before  # the longer; ties: after
            if d - c >= MIN_STYLE_FRAMES:
                rows.append((t, (a, b), (c, d)))
        per_take.append(rows)
    out = [rows[k] for k in range(max(map(len, per_take), default=0)) for rows in per_take if k < len(rows)]
    if max_clips:
        out = out[:max_clips]
    n_takes = len({id(t) for t, _, _ in out})
    if n_takes < 2:
        raise GestureError(f"need at least 2 validation takes of {seconds + MIN_STYLE_FRAMES / 60:.0f} s; found {n_takes}")
    return out


def _other_take(segs, i: int) -> int:
    """The next segment (cyclically) from another take: the shuffled-audio partner of segment i."""
    n = len(segs)
    return next(k % n for k in range(i + 1, i + n) if segs[k % n][0] is not segs[i][0])


def _joint_ids(skeleton, names) -> list[int]:
    return [skeleton.index(n) for n in names if n in skeleton.names]


def evaluate(checkpoint, data, out, seconds: float = 10.0, max_clips: int | None = None, seeds: int = 3,
             sampler: str = "dpmpp", steps: int | None = None, guidance: float | None = None, fgd_steps: int = 1500,
             log=print, audio_guidance: float | None = None, style_samples: int = 1, temperature: float = 1.0,
             beat_guidance: float | None = None, end_t: int | None = None, retime: float | None = None) -> dict:
    """Run the whole protocol; writes the report files into ``out`` and returns the report dict.

    style_samples > 1: the model row's style accuracy is the mean over that many samples per clip (seeds
    i, i + 10000, ...), since one sample per clip leaves a seed-to-seed spread of ~0.08 on 52 clips; the
    other metrics use the first sample. temperature: the style posterior's (generate's), 0 = its mean. Guidance
    scales left as None are the checkpoint's recommended ones (what `gesture generate` uses); the report records
    the scales used. retime (s): the generator's retiming of stroke ends onto the speech (None = the checkpoint's);
    with it on, rows "model, not retimed" and "shuffled audio, not retimed" show the same samples as sampled, so the
    network's own timing stays in view."""
    if style_samples < 1:
        raise ConfigError(f"style_samples must be >= 1, got {style_samples}")
    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.generate import StyleSpec, generate_result
    from gesture_core.rhythm import check_retime

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folder, index = _load_prepared(Path(data), out)
    corpus = Corpus(folder, index)
    loaded = load_checkpoint(checkpoint)
    scale = loaded.guidance_scales(guidance=guidance, audio_guidance=audio_guidance, beat_guidance=beat_guidance)
    guidance, audio_guidance, beat_guidance = scale["guidance"], scale["audio_guidance"], scale["beat_guidance"]
    end_t = loaded.end_t(end_t)
    retime = check_retime(loaded.retime(retime), "retime")
    hand_ids = _joint_ids(corpus.skeleton, metrics.HAND_JOINTS)
    foot_ids = _joint_ids(corpus.skeleton, metrics.FOOT_JOINTS)
    t0 = time.time()

    # --- references trained on the training split's ground truth only
    train_takes = [t for t in corpus.takes if t["split"] == "train"]
    train_pos = [corpus.positions(t, 0, corpus.length(t)) for t in train_takes]
    log(f"FGD autoencoder on {len(train_pos)} training takes ...")
    fgd = metrics.train_fgd_autoencoder(train_pos, steps=fgd_steps)
    train_lat = fgd.latents(train_pos)
    desc, lab = [], []
    for t, p in zip(train_takes, train_pos):
        for w in metrics.clip_windows(p, STYLE_WINDOW, STYLE_WINDOW // 2):
            desc.append(metrics.style_descriptor(w))
            lab.append(t["label"])
    present = sorted(set(lab))
    remap = {lbl: i for i, lbl in enumerate(present)}
    clf = metrics.train_style_classifier(np.stack(desc), np.array([remap[v] for v in lab]), len(present))

    def generated(audio, example, seed: int):
        """generate_result with the evaluation's sampling settings."""
        return generate_result(audio, StyleSpec(clip=example), loaded, seed=seed, sampler=sampler, steps=steps,
                               guidance=guidance, audio_guidance=audio_guidance, temperature=temperature,
                               beat_guidance=beat_guidance, end_t=end_t, retime=retime)

    def sample_with_events(audio, example, seed: int, n_frames: int):
        """World joint positions (n_frames, J, 3), the times (s) of the stroke ends drawn first (models with beat
        events; none otherwise), and the positions as sampled, before retiming (None when not retimed)."""
        r = generated(audio, example, seed)
        sampled = r.sampled.world()[1][:n_frames] if r.sampled is not None else None
        return r.motion.world()[1][:n_frames], r.beats[r.beats < n_frames] / metrics.FPS, sampled

    def sample(audio, example, seed: int, n_frames: int) -> np.ndarray:
        """World joint positions only (the extra style samples and the diversity seeds)."""
        return generated(audio, example, seed).motion.world()[1][:n_frames]

    def classify(pos: np.ndarray) -> int:
        wins = metrics.clip_windows(pos, STYLE_WINDOW, STYLE_WINDOW // 2) or [pos]
        votes = clf.predict(np.stack([metrics.style_descriptor(w) for w in wins]))
        return present[int(np.bincount(votes).argmax())]

    # --- test segments and the four conditions
    segs = _segments(corpus, seconds, max_clips)
    rng = np.random.default_rng(0)
    n = len(segs)
    audio_perm = [_other_take(segs, i) for i in range(n)]  # another take's audio
    style_perm = []
    for i, (t, _, _) in enumerate(segs):  # an example of a different style when there is one
        others = [k for k, (u, _, _) in enumerate(segs) if u["style"] != t["style"]]
        style_perm.append(int(rng.choice(others)) if others else (i + 1) % n)

    names = ["ground truth", "ground truth, other audio", "model", "shuffled audio", "shuffled style"]
    if retime > 0:  # the same samples before the warp
        names += ["model, not retimed", "shuffled audio, not retimed"]
    rows = {name: {"positions": [], "example_label": [], "take_label": [], "onsets": []} for name in names}
    onsets = [metrics.onset_times_from_mel(corpus.audio_of(t, a, b).mel) for t, (a, b), _ in segs]
    per_clip = []
    drawn = []  # the model row's drawn stroke ends per clip (s), with beat events
    diversity_scores = []
    extra_preds: list[list[int]] = [[] for _ in range(style_samples - 1)]  # model row, samples 2..K
    for i, (t, (a, b), (c, d)) in enumerate(segs):
        log(f"[{i + 1}/{n}] {t['name']} ({t['style']}), {time.time() - t0:.0f} s elapsed")
        gt = corpus.positions(t, a, b)
        example = corpus.motion_of(t, c, d)
        audio = corpus.audio_of(t, a, b)
        jobs = {
            "model": (audio, example, t),
            "shuffled audio": (corpus.audio_of(segs[audio_perm[i]][0], *segs[audio_perm[i]][1]), example, t),
            "shuffled style": (audio, corpus.motion_of(segs[style_perm[i]][0], *segs[style_perm[i]][2]),
                               segs[style_perm[i]][0]),
        }
        for name, clip_onsets in (("ground truth", onsets[i]), ("ground truth, other audio", onsets[audio_perm[i]])):
            rows[name]["positions"].append(gt)  # the second: the beat metric's chance level for real motion
            rows[name]["example_label"].append(t["label"])
            rows[name]["take_label"].append(t["label"])
            rows[name]["onsets"].append(clip_onsets)
        for name, (aud, ex, ex_take) in jobs.items():
            pos, events, sampled = sample_with_events(aud, ex, i, b - a)
            if name == "model":
                drawn.append(events)
            for row, p in ((name, pos), (f"{name}, not retimed", sampled)):
                if row not in rows:
                    continue
                rows[row]["positions"].append(p)
                rows[row]["example_label"].append(ex_take["label"])
                rows[row]["take_label"].append(t["label"])
                rows[row]["onsets"].append(onsets[i])  # shuffled audio: scored against the segment's own audio
            if name == "model":
                per_clip.append({"take": t["name"], "style": t["style"], "gt": gt, "model": pos, "sampled": sampled,
                                 "onsets": onsets[i]})
        for s, preds_s in enumerate(extra_preds, start=1):
            preds_s.append(classify(sample(audio, example, i + 10000 * s, b - a)))
        if i < 3 and seeds > 1:
            samples = [rows["model"]["positions"][-1]] + [sample(audio, example, 1000 + s, b - a)
                                                          for s in range(seeds - 1)]
            diversity_scores.append(metrics.diversity(samples))

    valid_gt = rows["ground truth"]["positions"]
    report = {"checkpoint": str(checkpoint), "data": str(folder), "n_clips": n, "seconds_per_clip": seconds,
              "sampler": sampler, "steps": steps, "guidance": guidance, "audio_guidance": audio_guidance,
              "beat_guidance": beat_guidance,
              "end_t": end_t,
              "retime": retime,
              "temperature": temperature,
              "beat_sigma_s": metrics.BEAT_SIGMA_S,
              "fgd_floor_valid_vs_train": metrics.frechet_distance(train_lat, fgd.latents(valid_gt)), "rows": {}}
    for name, r in rows.items():
        pos = r["positions"]
        preds = [classify(p) for p in pos]
        beats = [metrics.kinematic_beats(p, hand_ids) for p in pos]
        ba = [metrics.beat_alignment(on, kb) for on, kb in zip(r["onsets"], beats)]
        report["rows"][name] = {
            "fgd": metrics.frechet_distance(train_lat, fgd.latents(pos)),
            "beat_alignment": float(np.mean(ba)),
            "beat_alignment_se": _se(ba),
            "beat_alignment_per_clip": [float(v) for v in ba],
            "style_accuracy": float(np.mean([p == e for p, e in zip(preds, r["example_label"])])),
            "style_accuracy_vs_take": float(np.mean([p == e for p, e in zip(preds, r["take_label"])])),
            "stroke_ends_per_s": float(np.mean([len(kb) * metrics.FPS / len(p) for kb, p in zip(beats, pos)])),
            "jitter": float(np.mean([metrics.jitter(p) for p in pos])),
            "foot_sliding": float(np.mean([metrics.foot_sliding(p, foot_ids) for p in pos])),
            "per_style": _per_style(preds, r["example_label"], corpus.labels),
        }
    report["beat_gain_over_shuffled_audio"] = _paired_gain(report["rows"], "model", "shuffled audio")
    report["beat_gain_over_other_audio_gt"] = _paired_gain(report["rows"], "ground truth", "ground truth, other audio")
    report["beat_gain_not_retimed"] = _paired_gain(report["rows"], "model, not retimed", "shuffled audio, not retimed") \
        if retime > 0 else None
    report["beat_events"] = _beat_events(drawn, onsets, audio_perm, rows["model"]["positions"], hand_ids) \
        if loaded.config.beat_events else None
    report["rows"]["model"]["diversity"] = float(np.mean(diversity_scores)) if diversity_scores else None
    if extra_preds:
        target = rows["model"]["example_label"]
        accs = [report["rows"]["model"]["style_accuracy"]] + [
            float(np.mean([p == e for p, e in zip(preds_s, target)])) for preds_s in extra_preds]
        report["rows"]["model"]["style_accuracy_first_sample"] = accs[0]
        report["rows"]["model"]["style_accuracy_per_sample"] = accs
        # the model row's example is its own take's, so both accuracies are this one
        report["rows"]["model"]["style_accuracy"] = report["rows"]["model"]["style_accuracy_vs_take"] = float(np.mean(accs))
    report["style_samples"] = style_samples
    gt_acc = report["rows"]["ground truth"]["style_accuracy"]
    report["style_accuracy_ratio"] = report["rows"]["model"]["style_accuracy"] / gt_acc if gt_acc > 0 else None
    report["seconds"] = time.time() - t0
    _write(report, per_clip, corpus.labels, out, hand_ids)
    return report


def _beat_events(drawn, onsets, audio_perm, positions, hand_ids) -> dict:
    """Where a beat-event model's beats go wrong: are the drawn stroke ends on the speech's onsets (against another
    clip's onsets, the chance level), and does the motion stop on them (alignment of its stroke ends to the drawn
    ones)? Same score as the beat alignment."""
    on = [metrics.beat_alignment(onsets[i], ev) for i, ev in enumerate(drawn)]
    other = [metrics.beat_alignment(onsets[audio_perm[i]], ev) for i, ev in enumerate(drawn)]
    follow = [metrics.beat_alignment(ev, metrics.kinematic_beats(p, hand_ids)) for ev, p in zip(drawn, positions)]
    gain = np.subtract(on, other)
    per_s = [len(ev) * metrics.FPS / len(p) for ev, p in zip(drawn, positions)]
    return {"per_s": float(np.mean(per_s)), "on_onsets": float(np.mean(on)), "on_other_audio": float(np.mean(other)), "gain": {"mean": float(gain.mean()), "se": _se(gain)},
            "motion_on_events": float(np.mean(follow)), "motion_on_events_se": _se(follow)}


def _se(values) -> float:
    """Standard error of the mean over clips."""
    v = np.asarray(values, dtype=np.float64)
    return float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")


def _paired_gain(rows: dict, a: str, b: str) -> dict:
    """Beat alignment of row a minus row b, paired clip by clip (same clips, same onsets): mean and its se."""
    d = np.subtract(rows[a]["beat_alignment_per_clip"], rows[b]["beat_alignment_per_clip"])
    return {"mean": float(d.mean()), "se": _se(d)}


def _per_style(preds, targets, labels) -> dict:
    out = {}
    for lbl in sorted(set(targets)):
        hits = [p == t for p, t in zip(preds, targets) if t == lbl]
        out[labels[lbl]] = float(np.mean(hits))
    return out


def _write(report: dict, per_clip: list, labels: list, out: Path, hand_ids: list[int]) -> None:
    cols = [("fgd", "FGD"), ("beat_alignment", "beat align."), ("style_accuracy", "style acc. (example)"),
            ("style_accuracy_vs_take", "style acc. (take)"), ("stroke_ends_per_s", "stroke ends /s"),
            ("jitter", "jitter cm/s^3"),
            ("foot_sliding", "foot slide cm/s")]
    lines = ["# Evaluation report", "",
             f"Checkpoint `{report['checkpoint']}` on `{report['data']}`: {report['n_clips']} validation clips of "
             f"{report['seconds_per_clip']:.0f} s, sampler {report['sampler']} ({report['steps'] or 'default'} steps"
             f"{', stopping at t = ' + str(report['end_t']) if report.get('end_t') else ''}"
             f"{', stroke ends retimed onto the speech by up to ' + str(report['retime']) + ' s' if report.get('retime') else ''}), "
             f"guidance {report['guidance']} (style), {report['audio_guidance']} (speech), "
             f"{report['beat_guidance']} (beats), style temperature "
             f"{report['temperature']}.", "",
             "| condition | " + " | ".join(c[1] for c in cols) + " |",
             "| --- | " + " | ".join("---" for _ in cols) + " |"]
    for name, r in report["rows"].items():
        cells = [f"{r[k]:.3f}" + (f" +- {r['beat_alignment_se']:.3f}" if k == "beat_alignment" else "") for k, _ in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    ratio = report["style_accuracy_ratio"]
    lines += ["", f"- FGD floor (validation ground truth vs training ground truth): {report['fgd_floor_valid_vs_train']:.3f}",
              _gain_line("model", "shuffled audio", report["beat_gain_over_shuffled_audio"]),
              *([_gain_line("model, not retimed", "shuffled audio, not retimed", report["beat_gain_not_retimed"])]
                if report.get("beat_gain_not_retimed") else []),
              _gain_line("ground truth", "ground truth, other audio", report["beat_gain_over_other_audio_gt"]),
              f"- Style accuracy of the model relative to ground truth: {ratio:.2f}x" if ratio is not None else
              "- Style accuracy of ground truth is 0: ratio undefined",
              *_samples_line(report["rows"]["model"]),
              *_events_line(report.get("beat_events")),
              f"- Diversity across seeds (model, cm per joint per frame): {report['rows']['model']['diversity']}",
              f"- Beat alignment: mean over kinematic beats (stroke ends: minima of mean hand/forearm speed reached by a sudden stop, gesture_core.rhythm.kinematic_beats) of "
              f"exp(-d^2 / 2 sigma^2), sigma = {report['beat_sigma_s']} s, d = distance to the nearest audio onset "
              f"(spectral-flux peaks of the log-mel, threshold {metrics.ONSET_DELTA}). 'ground truth, other audio' scores "
              "the real motion against another clip's onsets: the metric's chance level.",
              *(["- Retiming (gesture_core.rhythm): a bounded time warp moves the sampled stroke ends onto the onsets "
                 "of the speech the clip was generated from (for 'shuffled audio', the other clip's); the 'not retimed' "
                 "rows are the same samples before it, the network's own timing."] if report.get("retime") else []),
              "- Style accuracy (example): a classifier trained on training-split ground truth labels each clip; "
              "the target is the style of the example given. (take): target is the style of the take whose audio is used.",
              f"- Took {report['seconds']:.0f} s.", "", "![per-style accuracy](per_style_accuracy.png)",
              "", "![onsets over hand speed](onsets_hand_speed.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    (out / "report.json").write_text(json.dumps(report, indent=1))
    _plots(report, per_clip, out, hand_ids)


def _samples_line(row: dict) -> list[str]:
    accs = row.get("style_accuracy_per_sample")
    if not accs:
        return []
    return [f"- Model style accuracy over {len(accs)} samples per clip: {np.mean(accs):.3f} (per sample: "
            f"{', '.join(f'{a:.3f}' for a in accs)}; sd {np.std(accs, ddof=1):.3f}); the table's other model "
            "metrics are from the first sample"]


def _events_line(ev: dict | None) -> list[str]:
    if not ev:
        return []
    return [f"- Drawn stroke ends (beat events, the model row): {ev['per_s']:.2f} per s; on the speech's onsets "
            f"{ev['on_onsets']:.3f}, on another clip's {ev['on_other_audio']:.3f} (gain {ev['gain']['mean']:+.3f} +- "
            f"{ev['gain']['se']:.3f}); the motion's stroke ends on the drawn ones {ev['motion_on_events']:.3f} +- "
            f"{ev['motion_on_events_se']:.3f} (the events set the timing; this says whether the denoiser follows it)"]


def _gain_line(a: str, b: str, gain: dict) -> str:
    z = gain["mean"] / gain["se"] if gain["se"] > 0 else float("nan")
    return (f"- Beat alignment, {a} minus {b} (paired over clips): {gain['mean']:+.3f} +- {gain['se']:.3f} (se), "
            f"{z:+.1f} se")


def _plots(report: dict, per_clip: list, out: Path, hand_ids: list[int]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt, model = report["rows"]["ground truth"]["per_style"], report["rows"]["model"]["per_style"]
    names = sorted(set(gt) | set(model))
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6, len(names) * 0.8), 3.5))
    ax.bar(x - 0.2, [gt.get(k, 0) for k in names], 0.4, label="ground truth")
    ax.bar(x + 0.2, [model.get(k, 0) for k in names], 0.4, label="model")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("style accuracy")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "per_style_accuracy.png", dpi=110)
    plt.close(fig)

    clip = per_clip[0]
    panels = [("gt", "ground truth"), ("model", "model")]
    if clip.get("sampled") is not None:  # retimed: the same sample before the warp, beside it
        panels = [("gt", "ground truth"), ("sampled", "model as sampled"), ("model", "model, retimed onto the speech")]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 2.25 * len(panels)), sharex=True)
    for ax, (key, title) in zip(axes, panels):
        speed = metrics.joint_speed(clip[key])[:, hand_ids].mean(1)
        t = np.arange(len(speed)) / metrics.FPS
        ax.plot(t, speed, lw=1, color="tab:blue", label="mean hand/forearm speed")
        for o in clip["onsets"]:
            ax.axvline(o, color="tab:red", lw=0.6, alpha=0.6)
        for b in metrics.kinematic_beats(clip[key], hand_ids):
            ax.plot(b, speed[min(len(speed) - 1, int(round(b * metrics.FPS)))], "k.", ms=4)
        ax.set_ylabel("cm/s")
        ax.set_title(f"{title}: {clip['take']} ({clip['style']}); red = audio onsets, dots = stroke ends", fontsize=9)
    axes[-1].set_xlabel("seconds")
    fig.tight_layout()
    fig.savefig(out / "onsets_hand_speed.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True, help="prepared corpus folder (or a dataset folder to prepare)")
    ap.add_argument("--out", required=True, help="report folder")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each test segment")
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--seeds", type=int, default=3, help="samples per clip for the diversity score")
    ap.add_argument("--sampler", default="dpmpp", choices=("ddpm", "ddim", "dpmpp"))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--guidance", type=float, default=None,
                    help="classifier-free guidance on style (default: the checkpoint's, as gesture generate's)")
    ap.add_argument("--audio-guidance", type=float, default=None,
                    help="classifier-free guidance on the speech (models trained with audio dropout; default: the "
                         "checkpoint's)")
    ap.add_argument("--beat-guidance", type=float, default=None,
                    help="classifier-free guidance on the drawn stroke ends (models with beat events; default: the "
                         "checkpoint's)")
    ap.add_argument("--end-t", type=int, default=None,
                    help="timestep the sampling chain stops at, keeping its clean estimate (0 = all the way; "
                         "default: the checkpoint's)")
    ap.add_argument("--retime", type=float, default=None,
                    help="seconds the generator may move stroke ends onto the speech's onsets (0 = off; default: "
                         "the checkpoint's)")
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="style posterior temperature, as gesture generate's (0 = the example's mean embedding)")
    ap.add_argument("--fgd-steps", type=int, default=1500)
    ap.add_argument("--style-samples", type=int, default=1,
                    help="samples per clip for the model's style accuracy (its seed-to-seed spread is large)")
    args = ap.parse_args(argv)
    try:
        report = evaluate(args.checkpoint, args.data, args.out, args.seconds, args.max_clips, args.seeds,
                          args.sampler, args.steps, args.guidance, args.fgd_steps, audio_guidance=args.audio_guidance,
                          style_samples=args.style_samples, temperature=args.temperature,
                          beat_guidance=args.beat_guidance, end_t=args.end_t, retime=args.retime)
    except GestureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "report.md").read_text())
    print(f"style accuracy ratio {report['style_accuracy_ratio']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
