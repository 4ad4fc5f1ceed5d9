"""Evaluate a checkpoint on a prepared corpus: FGD, beat alignment, diversity, style accuracy, jitter,
foot sliding, with ablations (ground truth, the model, shuffled audio, shuffled style) in one table.

Usage: ``python -m training.evaluate --checkpoint C --data PREPARED_DIR --out REPORT_DIR``

``--data`` is a folder made by ``training.prepare_zeggs`` (or a raw corpus in the published layout,
which is prepared into ``REPORT_DIR/prepared`` first). Outputs ``report.md``, ``report.json``,
``per_style_accuracy.png``, ``onsets_hand_speed.png``, ``silence_probe.png`` and ``unseen_examples.png``.

Protocol: every validation take (recorded, not mirrored) gives one test segment of ``--seconds``;
the style example is another stretch of the same take (the paper's training setup), so the target
style is the example's style. Shuffled audio pairs each segment's style example with another take's
audio and is scored against the segment's own audio onsets; shuffled style pairs the segment's audio
with an example from a take of a different style. The style classifier and the FGD autoencoder are
trained on ground-truth clips of the training split only.

What a user sees, measured on the network's output as sampled (before any retiming, which gets rows of its own):
rest in pauses (hand speed in pauses of at least 1.5 s over hand speed in speech, beside ground truth's), a silence
probe (held-out speech with 6 s of silence spliced in), following unseen style examples (stretched and scaled
ground truth and an arm-led generator, ``training.unseen_styles``: generated hand speed against the example's), and
the beat gain over shuffled audio without retiming; a targets section says which of these pass.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gesture_core.errors import ConfigError, GestureError
from gesture_core.sampling import OPTIONS, SamplingOptions
from training import metrics

STYLE_WINDOW = 300  # frames per classified clip (5 s)
EXAMPLE_FRAMES = 360  # style example length (6 s, inside the paper's 256-512 range... longer is allowed)
PROBE_SILENCE_S = 6.0  # silence spliced between the probe's two sentences
PROBE_SENTENCE_S = 4.0  # speech before and after it (cut at the quietest frame near this length)
PROBE_TAKES = 4  # default takes probed
UNSEEN_EXAMPLES = 24  # default unseen style examples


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
             sampler: str | None = None, steps: int | None = None, guidance: float | None = None, fgd_steps: int = 1500,
             log=print, style_samples: int = 1, temperature: float | None = None,
             end_t: int | None = None, retime: float | None = None,
             probe_takes: int = PROBE_TAKES, unseen_examples: int = UNSEEN_EXAMPLES,
             example_seconds: float = EXAMPLE_FRAMES / 60, smooth: float | None = None,
             options: SamplingOptions | None = None) -> dict:
    """Run the whole protocol; writes the report files into ``out`` and returns the report dict.

    style_samples > 1: the model row's style accuracy is the mean over that many samples per clip (seeds
    i, i + 10000, ...), since one sample per clip leaves a seed-to-seed spread of ~0.08 on 52 clips; the
    other metrics use the first sample. temperature: the style posterior's (generate's), 0 = its mean. A guidance
    scale left as None is the checkpoint's recommended one (what `gesture generate` uses); the report records
    the scale used. retime (s): the generator's retiming of stroke ends onto the speech (None = the checkpoint's);
    with it on, rows "model, not retimed" and "shuffled audio, not retimed" show the same samples as sampled, so the
    network's own timing stays in view. probe_takes: validation takes given the silence probe; unseen_examples: style
    examples no training take resembles, each example_seconds long (0 skips either). options: the sampling options
    as one SamplingOptions instead of the keywords; the report records them as resolved for the checkpoint."""
    if style_samples < 1:
        raise ConfigError(f"style_samples must be >= 1, got {style_samples}")
    if probe_takes < 0 or unseen_examples < 0 or example_seconds * metrics.FPS < 60:
        raise ConfigError(f"probe_takes and unseen_examples must be >= 0 and example_seconds >= 1, got {probe_takes}, "
                          f"{unseen_examples}, {example_seconds}")
    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.generate import StyleSpec, generate_result, sampling_options

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folder, index = _load_prepared(Path(data), out)
    corpus = Corpus(folder, index)
    opts = sampling_options(options, sampler=sampler, steps=steps, guidance=guidance, end_t=end_t, retime=retime,
                            smooth=smooth, temperature=temperature)
    loaded = load_checkpoint(checkpoint)
    opts = opts.validate(loaded)
    retime = opts.retime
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
        return generate_result(audio, StyleSpec(clip=example), loaded, seed=seed, options=opts)

    def sample_both(audio, example, seed: int, n_frames: int):
        """World joint positions (n_frames, J, 3), and the positions as sampled, before retiming (None when not
        retimed)."""
        r = generated(audio, example, seed)
        sampled = r.sampled.world()[1][:n_frames] if r.sampled is not None else None
        return r.motion.world()[1][:n_frames], sampled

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
    energies = [np.asarray(corpus.audio["energy"][t["audio_start"] + a : t["audio_start"] + b]) for t, (a, b), _ in segs]
    as_sampled = "model, not retimed" if retime > 0 else "model"  # the network's own output
    per_clip = []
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
            pos, sampled = sample_both(aud, ex, i, b - a)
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
              **opts.to_dict(),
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
    report["beat_gain_not_retimed"] = _paired_gain(report["rows"], as_sampled,
                                                   "shuffled audio, not retimed" if retime > 0 else "shuffled audio")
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
    report["as_sampled_row"] = as_sampled
    post = {"model, retimed": rows["model"]["positions"]} if retime > 0 else {}
    report["rest_in_silence"] = _rest_in_silence(
        energies, {"ground truth": valid_gt, "model": rows[as_sampled]["positions"], **post}, hand_ids)
    log(f"silence probe on {probe_takes} takes, {unseen_examples} unseen examples, {time.time() - t0:.0f} s elapsed")
    report["silence_probe"], traces = _silence_probe(corpus, segs, generated, probe_takes, hand_ids)
    report["unseen_examples"] = _unseen(corpus, segs, generated, unseen_examples, example_seconds, hand_ids)
    report["targets"] = _targets(report)
    report["seconds"] = time.time() - t0
    _write(report, per_clip, corpus.labels, out, hand_ids, traces)
    return report


def _as_sampled(r):
    """(motion as the network sampled it, the retimed motion or None): a GenerationResult's two outputs."""
    return (r.sampled, r.motion) if r.sampled is not None else (r.motion, None)


def _ratio(num, den):
    return num / den if num is not None and den else None


def _rest_in_silence(energies, positions: dict, hand_ids) -> dict:
    """Hand speed in long pauses over hand speed in speech, pooled frame-weighted over the clips that have a long
    pause, for each named set of clips (same clips, same audio)."""
    with_pause = [i for i, e in enumerate(energies) if metrics.pause_segments(metrics.speech_mask(e))]
    out = {"n_clips": len(with_pause), "pause_s": 0.0, "rows": {}}
    for name, pos in positions.items():
        parts = [metrics.pause_and_speech_speed(pos[i], energies[i], hand_ids) for i in with_pause]
        speech = sum(p["speech_sum"] for p in parts) / max(1, sum(p["speech_n"] for p in parts)) if parts else None
        pause = sum(p["pause_sum"] for p in parts) / max(1, sum(p["pause_n"] for p in parts)) if parts else None
        out["pause_s"] = sum(p["pause_n"] for p in parts) / metrics.FPS
        out["rows"][name] = {"speech": speech, "pause": pause, "ratio": _ratio(pause, speech)}
    out["model_over_ground_truth"] = _ratio(out["rows"]["model"]["ratio"], out["rows"]["ground truth"]["ratio"])
    return out


def probe_audio(wave: np.ndarray, energy: np.ndarray, sentence_s: float = PROBE_SENTENCE_S,
                silence_s: float = PROBE_SILENCE_S) -> tuple[np.ndarray, tuple[int, int]]:
    """(16 kHz wave, [a, b) frames of the silence): the take's first ~sentence_s of speech, silence_s of zeros, the
    next ~sentence_s. Each cut is the quietest frame within 0.5 s of its length, so no word is cut in half."""
    from gesture_core.audio import SAMPLE_RATE

    fps, e = metrics.FPS, np.asarray(energy, np.float64).reshape(len(energy), -1)[:, 0]
    n = min(len(e), int(len(wave) * fps / SAMPLE_RATE))

    def quiet(target: float, lo: int) -> int:
        t = int(round(min(target * fps, n)))
        if t >= n:
            return n
        a, b = max(lo, t - fps // 2), min(n, t + fps // 2 + 1)
        return a + int(np.argmin(e[a:b])) if b > a else t

    c1 = quiet(min(sentence_s, n / fps / 2), fps // 2)
    c2 = quiet(c1 / fps + sentence_s, c1 + fps)
    s1, s2 = (int(round(c * SAMPLE_RATE / fps)) for c in (c1, c2))
    gap = int(round(silence_s * fps))
    out = np.concatenate([wave[:s1], np.zeros(int(round(silence_s * SAMPLE_RATE)), np.float32), wave[s1:s2]])
    return out.astype(np.float32), (c1, c1 + gap)


def _silence_probe(corpus, segs, generated, n_takes: int, hand_ids) -> tuple[dict, list]:
    """Generate for n_takes validation takes' speech with 6 s of silence spliced in (the take's own example); hand
    speed in the silence (outside the speech mask) and in speech, as sampled and, when retimed, after it."""
    import dataclasses

    from gesture_core.audio import compute_features

    if n_takes == 0:
        return {"skipped": "not asked for (--probe-takes 0)"}, []
    if corpus.wave is None:
        return {"skipped": "the corpus has no wave.npy (prepared before waveforms were stored); re-prepare it"}, []
    takes, seen = [], set()
    for t, _, ex in segs:
        if id(t) not in seen and len(takes) < n_takes:
            seen.add(id(t))
            takes.append((t, ex))
    per, traces, pooled = [], [], {}
    for k, (t, (c, d)) in enumerate(takes):
        wave = np.asarray(corpus.wave[t["wave_start"] : t["wave_end"]])
        energy = np.asarray(corpus.audio["energy"][t["audio_start"] : t["audio_end"]])
        probe, (g0, g1) = probe_audio(wave, energy)
        feats = compute_features(probe)
        feats = dataclasses.replace(feats, wave=probe)
        speech = metrics.speech_mask(feats.energy)
        silence = np.zeros(len(speech), bool)
        silence[g0:g1] = True
        silence &= ~speech
        sampled, retimed = _as_sampled(generated(feats, corpus.motion_of(t, c, d), 50000 + k))
        row = {"take": t["name"], "style": t["style"], "silence_s": float(silence.sum() / metrics.FPS)}
        speeds = {}
        for name, m in (("model", sampled), ("model, retimed", retimed)):
            if m is None:
                continue
            v = metrics.hand_speed(m.world()[1][: len(speech)], hand_ids)
            speeds[name] = v
            row[name] = {"speech": float(v[speech].mean()), "silence": float(v[silence].mean()),
                         "ratio": float(v[silence].mean() / v[speech].mean())}
            acc = pooled.setdefault(name, [0.0, 0, 0.0, 0])
            acc[:] = [acc[0] + v[speech].sum(), acc[1] + speech.sum(), acc[2] + v[silence].sum(), acc[3] + silence.sum()]
        per.append(row)
        if k < 2:
            traces.append({"take": t["name"], "style": t["style"], "energy": feats.energy[:, 0], "gap": (g0, g1),
                           "speech": speech, **speeds})
    out = {"n_probes": len(per), "silence_s": PROBE_SILENCE_S, "per_probe": per}
    for name, (ss, sn, qs, qn) in pooled.items():
        out[name] = {"speech": ss / sn, "silence": qs / qn, "ratio": (qs / qn) / (ss / sn)}
    return out, traces


def _unseen(corpus, segs, generated, n: int, seconds: float, hand_ids) -> dict:
    """Generate one validation segment's speech with each unseen example (one seed for all, so only the style
    changes); Spearman and log-log slope of generated against example hand speed."""
    from training.unseen_styles import unseen_examples

    if n == 0:
        return {"skipped": "not asked for (--unseen-examples 0)"}
    t0, (a, b), _ = segs[0]
    audio = corpus.audio_of(t0, a, b)
    takes = list({id(t): t for t, _, _ in segs}.values())
    examples = unseen_examples([corpus.motion_of(t, 0, corpus.length(t)) for t in takes], n, seconds)
    rows = []
    for ex in examples:
        sampled, retimed = _as_sampled(generated(audio, ex.motion, 70000))
        row = {"name": ex.name, "family": ex.family,
               "example": float(metrics.hand_speed(ex.motion.world()[1], hand_ids).mean()),
               "model": float(metrics.hand_speed(sampled.world()[1], hand_ids).mean())}
        if retimed is not None:
            row["model, retimed"] = float(metrics.hand_speed(retimed.world()[1], hand_ids).mean())
        rows.append(row)

    def fit(sel, key="model") -> dict:
        x, y = [r["example"] for r in sel], [r[key] for r in sel]
        slope, icpt = metrics.loglog_slope(x, y)
        return {"n": len(sel), "spearman": metrics.spearman(x, y), "slope": slope, "intercept": icpt,
                "example_span": float(max(x) / min(x)) if x else None}

    out = {"audio": f"{t0['name']} [{a}, {b})", "example_seconds": seconds, "examples": rows, "model": fit(rows),
           "per_family": {f: fit([r for r in rows if r["family"] == f]) for f in sorted({r["family"] for r in rows})}}
    if rows and "model, retimed" in rows[0]:
        out["model, retimed"] = fit(rows, "model, retimed")
    return out


def _targets(report: dict) -> list[dict]:
    """Each target with its measured value (the network as sampled), its threshold and whether it passes (None:
    not measured)."""
    rows, gt = report["rows"], report["rows"]["ground truth"]
    sampled = rows[report["as_sampled_row"]]
    probe, unseen, d = report["silence_probe"], report["unseen_examples"], report["beat_gain_not_retimed"]
    fit = unseen.get("model", {})
    z = d["mean"] / d["se"] if d["se"] and np.isfinite(d["se"]) and d["se"] > 0 else None

    def target(name, value, threshold, ok):
        value = None if value is None or not np.isfinite(value) else float(value)
        return {"target": name, "value": value, "threshold": threshold, "pass": None if value is None else bool(ok(value))}

    return [
        target("(a) rest in pauses: model's pause/speech hand-speed ratio over ground truth's",
               report["rest_in_silence"]["model_over_ground_truth"], "within 1.3x", lambda v: 1 / 1.3 <= v <= 1.3),
        target("(b) silence probe: hand speed in the silence over in speech", probe.get("model", {}).get("ratio"),
               "<= 0.5", lambda v: v <= 0.5),
        target("(c) unseen examples: Spearman, generated vs example hand speed", fit.get("spearman"), ">= 0.8",
               lambda v: v >= 0.8),
        target("(c) unseen examples: log-log slope", fit.get("slope"), ">= 0.5", lambda v: v >= 0.5),
        target("(d) beat gain over shuffled audio, not retimed (standard errors)", z, ">= 3", lambda v: v >= 3),
        target("style accuracy over ground truth's", _ratio(sampled["style_accuracy"], gt["style_accuracy"]),
               ">= 0.8", lambda v: v >= 0.8),
        target("FGD over the floor", _ratio(sampled["fgd"], report["fgd_floor_valid_vs_train"]), "<= 1.2",
               lambda v: v <= 1.2),
        target("jitter over ground truth's", _ratio(sampled["jitter"], gt["jitter"]), "<= 1.5", lambda v: v <= 1.5),
    ]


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


def _write(report: dict, per_clip: list, labels: list, out: Path, hand_ids: list[int], traces=()) -> None:
    cols = [("fgd", "FGD"), ("beat_alignment", "beat align."), ("style_accuracy", "style acc. (example)"),
            ("style_accuracy_vs_take", "style acc. (take)"), ("stroke_ends_per_s", "stroke ends /s"),
            ("jitter", "jitter cm/s^3"),
            ("foot_sliding", "foot slide cm/s")]
    lines = ["# Evaluation report", "",
             f"Checkpoint `{report['checkpoint']}` on `{report['data']}`: {report['n_clips']} validation clips of "
             f"{report['seconds_per_clip']:.0f} s, sampler {report['sampler']} ({report['steps'] or 'default'} steps"
             f"{', stopping at t = ' + str(report['end_t']) if report.get('end_t') else ''}"
             f"{', stroke ends retimed onto the speech by up to ' + str(report['retime']) + ' s' if report.get('retime') else ''}"
             f"{', smoothed by a Gaussian of sd ' + str(report['smooth']) + ' frames' if report.get('smooth') else ''}), "
             f"guidance {report['guidance']} (style), style temperature "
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
              "", "![onsets over hand speed](onsets_hand_speed.png)", "", *_user_lines(report), "",
              *_target_lines(report["targets"])]
    (out / "report.md").write_text("\n".join(lines))
    (out / "report.json").write_text(json.dumps(report, indent=1))
    _plots(report, per_clip, out, hand_ids)
    _user_plots(report, traces, out)


def _f(v, fmt=".3f") -> str:
    return "n/a" if v is None or not np.isfinite(v) else format(v, fmt)


def _user_lines(report: dict) -> list[str]:
    """The 'what a user sees' section: rest in pauses, the silence probe, unseen examples, beat gain as sampled."""
    rest, probe, un, d = (report[k] for k in ("rest_in_silence", "silence_probe", "unseen_examples",
                                              "beat_gain_not_retimed"))
    lines = ["## What a user sees", "",
             f"Measured on the network's output as sampled (row '{report['as_sampled_row']}'); 'model, retimed' rows "
             "show the retiming post-process on top and count toward no target. Speech: frames whose RMS exceeds "
             f"{metrics.SPEECH_REL:.0%} of the clip's 95th-percentile RMS, widened by {metrics.SPEECH_WIDEN_S} s each "
             f"side; a long pause: at least {metrics.LONG_PAUSE_S} s of non-speech between speech. Hand speed: mean "
             "speed of the hands and forearms (cm/s).", "",
             f"### (a) Rest in pauses ({rest['n_clips']} test clip(s) with a long pause, {rest['pause_s']:.1f} s of "
             "pause)", ""]
    if rest["n_clips"] == 0:
        lines += [f"n/a: no test clip's speech pauses for {metrics.LONG_PAUSE_S} s or more.", ""]
    else:
        lines += ["| condition | hand speed in speech | in long pauses | pause / speech |", "| --- | --- | --- | --- |"]
        lines += [f"| {k} | {_f(r['speech'], '.2f')} | {_f(r['pause'], '.2f')} | {_f(r['ratio'])} |"
                  for k, r in rest["rows"].items()]
        lines += ["", f"Model's ratio over ground truth's: {_f(rest['model_over_ground_truth'], '.2f')}x", ""]
    lines += [f"### (b) Silence probe ({PROBE_SILENCE_S:.0f} s of silence spliced between two sentences of a held-out take)", ""]
    if "skipped" in probe:
        lines += [f"skipped: {probe['skipped']}", ""]
    else:
        names = [k for k in ("model", "model, retimed") if k in probe]
        lines += ["| take | " + " | ".join(f"{k}: speech / silence (cm/s), ratio" for k in names) + " |",
                  "| --- | " + " | ".join("---" for _ in names) + " |"]
        for r in probe["per_probe"] + [{"take": "**pooled**", **{k: probe[k] for k in names}}]:
            lines.append(f"| {r['take']} | " + " | ".join(
                f"{r[k]['speech']:.2f} / {r[k]['silence']:.2f}, {r[k]['ratio']:.3f}" for k in names) + " |")
        gt = rest["rows"].get("ground truth", {}).get("ratio") if rest["n_clips"] else None
        lines += ["", f"Ground truth's pause / speech ratio in (a), for reference: {_f(gt)}",
                  "", "![silence probe](silence_probe.png)", ""]
    lines += ["### (c) Following an unseen example", ""]
    if "skipped" in un:
        lines += [f"skipped: {un['skipped']}", ""]
    else:
        fits = [("model (all)", un["model"])] + [(f"model ({k})", v) for k, v in un["per_family"].items()]
        if "model, retimed" in un:
            fits.append(("model, retimed (all)", un["model, retimed"]))
        lines += [f"{un['model']['n']} examples of {un['example_seconds']:.0f} s (stretched/scaled ground truth and "
                  f"the arm-led generator, spanning {_f(un['model']['example_span'], '.0f')}x in hand speed), each "
                  f"generated on {un['audio']} with one seed.", "",
                  "| examples | n | Spearman | log-log slope |", "| --- | --- | --- | --- |"]
        lines += [f"| {k} | {v['n']} | {_f(v['spearman'])} | {_f(v['slope'])} |" for k, v in fits]
        lines += ["", "![generated vs example hand speed](unseen_examples.png)", ""]
    z = d["mean"] / d["se"] if d["se"] and np.isfinite(d["se"]) and d["se"] > 0 else float("nan")
    lines += ["### (d) Beat alignment as sampled", "",
              f"{report['as_sampled_row']} minus shuffled audio{', not retimed' if report.get('retime') else ''} "
              f"(paired over clips): {d['mean']:+.3f} +- {d['se']:.3f}, {_f(z, '+.1f')} se", ""]
    return lines


def _target_lines(targets: list[dict]) -> list[str]:
    lines = ["## Targets (the network as sampled)", "", "| target | measured | threshold | result |",
             "| --- | --- | --- | --- |"]
    for t in targets:
        verdict = "n/a" if t["pass"] is None else "PASS" if t["pass"] else "FAIL"
        lines.append(f"| {t['target']} | {_f(t['value'])} | {t['threshold']} | {verdict} |")
    return lines + [""]


def _user_plots(report: dict, traces: list, out: Path) -> None:
    """silence_probe.png (hand speed over time with the speech's energy) and unseen_examples.png (log axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if traces:
        fig, axes = plt.subplots(len(traces), 1, figsize=(10, 2.6 * len(traces)), squeeze=False)
        for ax, tr in zip(axes[:, 0], traces):
            t = np.arange(len(tr["energy"])) / metrics.FPS
            ax.axvspan(tr["gap"][0] / metrics.FPS, tr["gap"][1] / metrics.FPS, color="0.9", label="spliced silence")
            for name, color, label in (("model", "tab:blue", "as sampled"), ("model, retimed", "tab:orange", "retimed")):
                if name in tr:
                    ax.plot(t, tr[name], lw=1, color=color, label=f"hand speed, {label}")
            ax.set_ylabel("cm/s")
            ax2 = ax.twinx()
            ax2.plot(t, tr["energy"], lw=0.6, color="tab:green", alpha=0.7)
            ax2.set_ylabel("log RMS", color="tab:green")
            ax.set_title(f"silence probe: {tr['take']} ({tr['style']}); green = speech energy", fontsize=9)
            ax.legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("seconds")
        fig.tight_layout()
        fig.savefig(out / "silence_probe.png", dpi=110)
        plt.close(fig)
    un = report["unseen_examples"]
    if "skipped" not in un and un["examples"]:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        for fam, marker in (("stretched", "o"), ("arm-led", "s")):
            pts = [(r["example"], r["model"]) for r in un["examples"] if r["family"] == fam]
            if pts:
                ax.scatter(*zip(*pts), marker=marker, s=18, label=fam)
        x = np.array([r["example"] for r in un["examples"]])
        fit = un["model"]
        if np.isfinite(fit["slope"]):
            xs = np.geomspace(x.min(), x.max(), 20)
            ax.plot(xs, np.exp(fit["intercept"]) * xs ** fit["slope"], "k-", lw=1, label=f"fit, slope {fit['slope']:.2f}")
        ax.plot([x.min(), x.max()], [x.min(), x.max()], "k:", lw=0.8, label="generated = example")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("example hand speed (cm/s)")
        ax.set_ylabel("generated hand speed, as sampled (cm/s)")
        ax.set_title(f"unseen examples: Spearman {_f(fit['spearman'], '.2f')}", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "unseen_examples.png", dpi=110)
        plt.close(fig)


def _samples_line(row: dict) -> list[str]:
    accs = row.get("style_accuracy_per_sample")
    if not accs:
        return []
    return [f"- Model style accuracy over {len(accs)} samples per clip: {np.mean(accs):.3f} (per sample: "
            f"{', '.join(f'{a:.3f}' for a in accs)}; sd {np.std(accs, ddof=1):.3f}); the table's other model "
            "metrics are from the first sample"]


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
    from gesture_core.cli import UsageError, add_option_flags, options_from

    ap = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True, help="prepared corpus folder (or a dataset folder to prepare)")
    ap.add_argument("--out", required=True, help="report folder")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each test segment")
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--seeds", type=int, default=3, help="samples per clip for the diversity score")
    add_option_flags(ap)  # --sampler --steps ... as gesture generate's
    ap.add_argument("--fgd-steps", type=int, default=1500)
    ap.add_argument("--style-samples", type=int, default=1,
                    help="samples per clip for the model's style accuracy (its seed-to-seed spread is large)")
    ap.add_argument("--probe-takes", type=int, default=PROBE_TAKES,
                    help="validation takes given the silence probe (one generation each, ~14 s; 0 = skip)")
    ap.add_argument("--unseen-examples", type=int, default=UNSEEN_EXAMPLES,
                    help="unseen style examples (one generation each of a --seconds segment; 0 = skip)")
    ap.add_argument("--example-seconds", type=float, default=EXAMPLE_FRAMES / 60,
                    help="length of each unseen style example")
    args = ap.parse_args(argv)
    try:
        options = options_from({o.name: getattr(args, o.name) for o in OPTIONS})
        report = evaluate(args.checkpoint, args.data, args.out, args.seconds, args.max_clips, args.seeds,
                          fgd_steps=args.fgd_steps, style_samples=args.style_samples, options=options,
                          probe_takes=args.probe_takes, unseen_examples=args.unseen_examples,
                          example_seconds=args.example_seconds)
    except (GestureError, UsageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "report.md").read_text())
    print(f"style accuracy ratio {report['style_accuracy_ratio']}")
    failed = [t["target"] for t in report["targets"] if t["pass"] is False]
    print(f"targets: {sum(t['pass'] is True for t in report['targets'])} pass, {len(failed)} fail")
    return 0


if __name__ == "__main__":
    sys.exit(main())
