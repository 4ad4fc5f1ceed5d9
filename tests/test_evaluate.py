"""End to end: synthetic corpus -> prepare -> a (random) tiny checkpoint -> evaluation report."""

import json

import numpy as np
import pytest
import torch

from gesture_core.errors import ConfigError


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    from training.prepare_zeggs import prepare
    from training.synth import build_corpus

    root = tmp_path_factory.mktemp("eval")
    build_corpus(root / "corpus", minutes=1.0, seed=3, styles=["Speech", "Still"], take_seconds=(8.0, 11.0))
    prepare(root / "corpus", root / "prepared", log=lambda *a: None)
    return root / "prepared"


def _tiny_checkpoint(path, prepared, **config):
    from gesture_core.checkpoint import save_checkpoint
    from gesture_core.features import FeatureStats
    from gesture_core.models.gesture_model import GestureModel, ModelConfig
    from gesture_core.skeleton import zeggs, zeggs_labels

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", **config)
    model = GestureModel(cfg)
    stats = FeatureStats.from_arrays(dict(np.load(prepared / "stats.npz")))
    labels = zeggs_labels()
    return save_checkpoint(path, model, cfg, stats, zeggs(), labels, torch.zeros(len(labels), cfg.d_style))


@pytest.mark.slow
def test_report_has_every_row_metric_and_plot(prepared, tmp_path):
    from training.evaluate import evaluate

    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", prepared)
    report = evaluate(ckpt, prepared, tmp_path / "report", seconds=3.0, max_clips=2, seeds=2, steps=2,
                      fgd_steps=20, log=lambda *a: None)
    for name in ("report.md", "report.json", "per_style_accuracy.png", "onsets_hand_speed.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    assert set(report["rows"]) == {
        "ground truth",
        "ground truth, other audio",
        "model",
        "shuffled audio",
        "shuffled style",
    }
    gt, chance = report["rows"]["ground truth"], report["rows"]["ground truth, other audio"]
    assert chance["jitter"] == gt["jitter"] and chance["fgd"] == gt["fgd"]  # same motion, other clip's onsets
    for row in report["rows"].values():
        assert np.isfinite([row["fgd"], row["beat_alignment"], row["jitter"], row["foot_sliding"]]).all()
        assert 0.0 <= row["style_accuracy"] <= 1.0
    # ground truth measured against itself: the FGD floor is the GT row's FGD, and beats align with speech
    assert abs(gt["fgd"] - report["fgd_floor_valid_vs_train"]) < 1e-9
    assert gt["beat_alignment"] > 0.1
    assert report["rows"]["model"]["diversity"] is not None
    for gain in (report["beat_gain_over_shuffled_audio"], report["beat_gain_over_other_audio_gt"]):
        assert np.isfinite(gain["mean"]) and gain["se"] >= 0
    model, shuffled = report["rows"]["model"], report["rows"]["shuffled audio"]
    paired = np.subtract(model["beat_alignment_per_clip"], shuffled["beat_alignment_per_clip"]).mean()
    assert abs(report["beat_gain_over_shuffled_audio"]["mean"] - paired) < 1e-12
    # stroke ends per second: ground truth's are the detector's on the real motion, in both of its rows
    from training import metrics
    from training.evaluate import Corpus, _joint_ids, _segments

    corpus = Corpus(prepared, json.loads((prepared / "index.json").read_text()))
    hand = _joint_ids(corpus.skeleton, metrics.HAND_JOINTS)
    rates = [len(metrics.kinematic_beats(corpus.positions(t, a, b), hand)) / 3.0 for t, (a, b), _ in _segments(corpus, 3.0, 2)]
    assert gt["stroke_ends_per_s"] == chance["stroke_ends_per_s"] == pytest.approx(np.mean(rates))
    assert json.loads((tmp_path / "report" / "report.json").read_text())["n_clips"] == 2
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| shuffled style |" in md and "| ground truth, other audio |" in md and "FGD floor" in md
    assert "stroke ends /s" in md and "Drawn stroke ends" not in md


def test_style_accuracy_can_average_several_samples_per_clip(prepared, tmp_path):
    from training.evaluate import evaluate

    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", prepared)
    kw = dict(seconds=3.0, max_clips=2, seeds=1, steps=2, fgd_steps=20, log=lambda *a: None, probe_takes=0,
              unseen_examples=0)
    one = evaluate(ckpt, prepared, tmp_path / "one", **kw)
    three = evaluate(ckpt, prepared, tmp_path / "three", style_samples=3, **kw)
    row = three["rows"]["model"]
    accs = row["style_accuracy_per_sample"]
    assert len(accs) == 3 and all(0.0 <= a <= 1.0 for a in accs)
    # the first sample is the one-sample evaluation's, the reported accuracy the mean of all
    assert accs[0] == row["style_accuracy_first_sample"] == one["rows"]["model"]["style_accuracy"]
    assert abs(row["style_accuracy"] - np.mean(accs)) < 1e-12
    if three["style_accuracy_ratio"] is not None:
        gt = three["rows"]["ground truth"]["style_accuracy"]
        assert abs(three["style_accuracy_ratio"] * gt - np.mean(accs)) < 1e-12
    assert row["beat_alignment"] == one["rows"]["model"]["beat_alignment"]  # other metrics: the first sample
    assert "over 3 samples per clip" in (tmp_path / "three" / "report.md").read_text()
    with pytest.raises(ConfigError, match="style_samples"):
        evaluate(ckpt, prepared, tmp_path / "bad", style_samples=0, **kw)


def test_style_temperature_and_end_t_reach_every_generation_and_the_report(prepared, tmp_path, monkeypatch):
    """--temperature is the style posterior's and --end-t the chain's end, as in gesture generate: every clip is
    generated with them, and the report says which were used."""
    import gesture_core.generate as gen
    from training.evaluate import evaluate, main

    seen, ends = [], []
    real = gen.generate_result

    def spy(*args, **kwargs):
        seen.append(kwargs["options"].temperature)  # evaluate hands generation its options, resolved for the model
        ends.append(kwargs["options"].end_t)
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "generate_result", spy)
    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", prepared)
    report = evaluate(ckpt, prepared, tmp_path / "t0", seconds=3.0, max_clips=2, seeds=1, steps=2, fgd_steps=20,
                      log=lambda *a: None, temperature=0.0)
    assert seen and set(seen) == {0.0} and report["temperature"] == 0.0
    assert "style temperature 0.0" in (tmp_path / "t0" / "report.md").read_text()
    seen.clear()
    assert main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "t5"), "--seconds", "3",
                 "--max-clips", "2", "--seeds", "1", "--steps", "2", "--fgd-steps", "20", "--temperature", "0.5",
                 "--probe-takes", "0", "--unseen-examples", "0"]) == 0
    assert set(seen) == {0.5} and set(ends) == {0}  # the checkpoint recommends no end: the whole chain
    report = json.loads((tmp_path / "t5" / "report.json").read_text())
    assert report["end_t"] == 0 and "stopping at" not in (tmp_path / "t5" / "report.md").read_text()
    ends.clear()
    assert main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "e30"), "--seconds", "3",
                 "--max-clips", "2", "--seeds", "1", "--steps", "2", "--fgd-steps", "20", "--end-t", "30",
                 "--probe-takes", "0", "--unseen-examples", "0"]) == 0
    assert ends and set(ends) == {30}
    assert json.loads((tmp_path / "e30" / "report.json").read_text())["end_t"] == 30
    assert "sampler dpmpp (2 steps, stopping at t = 30)" in (tmp_path / "e30" / "report.md").read_text()
    # the removed beat guidance is no option any more: a usage error, exit code 2
    with pytest.raises(SystemExit) as ei:
        main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "b2"), "--beat-guidance", "2"])
    assert ei.value.code == 2


class _Takes:
    """The two things _segments reads from a Corpus."""

    def __init__(self, lengths):
        self.takes = [{"name": f"t{i}", "split": "valid", "mirrored": False, "start": 0, "end": n}
                      for i, n in enumerate(lengths)]
        self.takes.append({"name": "train", "split": "train", "mirrored": False, "start": 0, "end": 5000})

    def length(self, take):
        return take["end"] - take["start"]


@pytest.mark.slow
def test_retiming_is_evaluated_beside_the_samples_as_they_were_drawn(prepared, tmp_path):
    """With retiming on, the table keeps the network's own timing in view: the 'not retimed' rows are exactly the
    samples a run without retiming scores, and the report says how far stroke ends were moved."""
    from training.evaluate import evaluate, main

    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", prepared)
    kw = dict(seconds=3.0, max_clips=2, seeds=1, steps=2, fgd_steps=20, log=lambda *a: None)
    plain = evaluate(ckpt, prepared, tmp_path / "plain", **kw)
    assert plain["retime"] == 0.0 and "model, not retimed" not in plain["rows"]
    assert plain["beat_gain_not_retimed"] == plain["beat_gain_over_shuffled_audio"]  # unretimed: the model row as sampled
    rt = evaluate(ckpt, prepared, tmp_path / "rt", retime=0.25, **kw)
    assert list(rt["rows"]) == ["ground truth", "ground truth, other audio", "model", "shuffled audio", "shuffled style",
                                "model, not retimed", "shuffled audio, not retimed"]
    for drawn, key in (("model", "model, not retimed"), ("shuffled audio", "shuffled audio, not retimed")):
        for metric in ("jitter", "beat_alignment", "fgd", "stroke_ends_per_s"):
            assert rt["rows"][key][metric] == pytest.approx(plain["rows"][drawn][metric], rel=1e-6), (key, metric)
    assert rt["retime"] == 0.25 and np.isfinite(rt["beat_gain_not_retimed"]["mean"])
    assert rt["beat_gain_not_retimed"] == pytest.approx(plain["beat_gain_not_retimed"])  # the same samples, as drawn
    # what a user sees is measured as sampled: the retimed motion only gets rows of its own
    assert rt["as_sampled_row"] == "model, not retimed" and plain["as_sampled_row"] == "model"
    assert rt["silence_probe"]["model"] == pytest.approx(plain["silence_probe"]["model"])
    assert "model, retimed" in rt["silence_probe"] and "model, retimed" not in plain["silence_probe"]
    assert rt["unseen_examples"]["model"] == pytest.approx(plain["unseen_examples"]["model"], nan_ok=True)
    assert "model, retimed" in rt["unseen_examples"] and "model, retimed" in rt["rest_in_silence"]["rows"]
    md = (tmp_path / "rt" / "report.md").read_text()
    assert "stroke ends retimed onto the speech by up to 0.25 s" in md and "| model, not retimed |" in md
    assert "model, not retimed minus shuffled audio, not retimed" in md

    def png_height(path):  # the IHDR chunk: width and height as big-endian ints from byte 16
        return int.from_bytes(path.read_bytes()[20:24], "big")

    # the onsets plot shows the sample before and after the warp: three panels instead of two
    assert png_height(tmp_path / "rt" / "onsets_hand_speed.png") > 1.3 * png_height(tmp_path / "plain" / "onsets_hand_speed.png")
    assert main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "bad"), "--seconds", "3",
                 "--max-clips", "2", "--seeds", "1", "--steps", "2", "--fgd-steps", "20", "--retime", "0.7"]) == 2


def test_segments_use_whole_takes_and_examples_never_overlap_their_segment():
    from gesture_core.generate import MIN_STYLE_FRAMES
    from training.evaluate import EXAMPLE_FRAMES, _other_take, _segments

    corpus = _Takes([2000, 730, 1000, 400])  # 4, 1, 2 segments of 480 frames; the last take is too short
    segs = _segments(corpus, 8.0, None)
    assert [t["name"] for t, _, _ in segs] == ["t0", "t1", "t2", "t0", "t2", "t0", "t0"]  # round-robin
    for t, (a, b), (c, d) in segs:
        assert b - a == 480 and b <= t["end"]
        assert d <= a or c >= b, "example overlaps the segment it stands for"
        assert MIN_STYLE_FRAMES <= d - c <= EXAMPLE_FRAMES and 0 <= c and d <= t["end"]
    assert segs[1][2] == (480, 730)  # a 12 s take: the rest after its one segment, not a window inside it
    assert all(segs[_other_take(segs, i)][0] is not segs[i][0] for i in range(len(segs)))
    assert [t["name"] for t, _, _ in _segments(corpus, 8.0, 2)] == ["t0", "t1"]
    with pytest.raises(Exception, match="2 validation takes"):
        _segments(_Takes([2000]), 8.0, None)


def test_silence_probe_audio_has_six_seconds_of_zeros_between_two_sentences(rng):
    from gesture_core.audio import compute_features
    from training.evaluate import probe_audio

    t = np.arange(10 * 16000) / 16000
    wave = (0.3 * np.sin(2 * np.pi * 3 * t) ** 2 * rng.standard_normal(len(t))).astype(np.float32)  # syllables
    wave[int(3.8 * 16000) : int(4.1 * 16000)] = 0.001  # a quiet spot near 4 s: the first cut goes there
    energy = compute_features(wave).energy
    probe, (g0, g1) = probe_audio(wave, energy)
    assert g1 - g0 == 360 and 3.8 * 60 <= g0 <= 4.1 * 60
    s0 = int(round(g0 * 16000 / 60))
    assert np.all(probe[s0 : s0 + 6 * 16000] == 0.0) and probe[s0 - 1] != 0.0
    assert np.array_equal(probe[:s0], wave[:s0])  # sentence A, then B goes on where A stopped
    b = probe[s0 + 6 * 16000 :]
    assert np.array_equal(b, wave[s0 : s0 + len(b)]) and 3.5 * 16000 <= len(b) <= 4.5 * 16000
    feats = compute_features(probe)
    from training import metrics

    speech = metrics.speech_mask(feats.energy)
    assert not speech[g0 + 10 : g1 - 10].any() and speech[: g0].mean() > 0.5 and speech[g1:].mean() > 0.5


def test_rest_in_pauses_pools_frames_and_compares_with_ground_truth():
    from gesture_core.audio import ENERGY_FLOOR
    from training.evaluate import _rest_in_silence

    rms = np.full(600, 0.1)
    rms[200:400] = ENERGY_FLOOR  # a 3.3 s pause between speech
    with_pause, without = np.log(rms)[:, None], np.full((600, 1), np.log(0.1))
    mask = np.ones(600, bool)
    mask[200:400] = False

    def moving(pause_speed):  # 30 cm/s in speech, pause_speed in the pause
        return np.cumsum(np.where(mask, 0.5, pause_speed / 60.0))[:, None, None] * np.array([[[1.0, 0, 0]]])

    out = _rest_in_silence([with_pause, without], {"ground truth": [moving(6.0), moving(0.0)],
                                                    "model": [moving(12.0), moving(30.0)]}, [0])
    assert out["n_clips"] == 1 and out["pause_s"] == pytest.approx((200 - 18) / 60)  # the clip without a pause: out
    assert out["rows"]["ground truth"]["ratio"] == pytest.approx(0.2, abs=0.01)
    assert out["rows"]["model"]["ratio"] == pytest.approx(0.4, abs=0.02)
    assert out["model_over_ground_truth"] == pytest.approx(2.0, abs=0.1)
    none = _rest_in_silence([without], {"ground truth": [moving(0.0)], "model": [moving(0.0)]}, [0])
    assert none["n_clips"] == 0 and none["model_over_ground_truth"] is None


def test_report_has_what_a_user_sees_and_the_targets(prepared, tmp_path):
    from training.evaluate import main

    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", prepared)
    assert main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "r"), "--seconds", "3",
                 "--max-clips", "2", "--seeds", "1", "--steps", "2", "--fgd-steps", "20", "--probe-takes", "1",
                 "--unseen-examples", "4", "--example-seconds", "2"]) == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert set(report["rows"]) == {"ground truth", "ground truth, other audio", "model", "shuffled audio",
                                   "shuffled style"}  # the table's rows are unchanged
    rest = report["rest_in_silence"]
    assert set(rest) == {"n_clips", "pause_s", "rows", "model_over_ground_truth"} and set(rest["rows"]) == {
        "ground truth", "model"}
    probe = report["silence_probe"]
    assert probe["n_probes"] == 1 and probe["silence_s"] == 6.0 and 5.5 <= probe["per_probe"][0]["silence_s"] <= 6.0
    assert set(probe["model"]) == {"speech", "silence", "ratio"} and probe["model"]["speech"] > 0
    un = report["unseen_examples"]
    assert len(un["examples"]) == 4 and {r["family"] for r in un["examples"]} == {"stretched", "arm-led"}
    assert all(r["example"] > 0 and r["model"] > 0 for r in un["examples"]) and un["example_seconds"] == 2.0
    assert set(un["model"]) == {"n", "spearman", "slope", "intercept", "example_span"}
    assert set(report["beat_gain_not_retimed"]) == {"mean", "se"}
    targets = report["targets"]
    assert [t["target"][:3] for t in targets[:5]] == ["(a)", "(b)", "(c)", "(c)", "(d)"] and len(targets) == 8
    for t in targets:
        assert set(t) == {"target", "value", "threshold", "pass"} and t["pass"] in (True, False, None)
        assert (t["pass"] is None) == (t["value"] is None)
    assert targets[1]["value"] == pytest.approx(probe["model"]["ratio"])
    md = (tmp_path / "r" / "report.md").read_text()
    for text in ("## What a user sees", "### (a) Rest in pauses", "### (b) Silence probe", "### (c) Following an unseen",
                 "### (d) Beat alignment as sampled", "## Targets", "| (b) silence probe"):
        assert text in md, text
    assert ("PASS" in md or "FAIL" in md) and ("n/a" in md if rest["n_clips"] == 0 else True)
    for name in ("silence_probe.png", "unseen_examples.png"):
        assert (tmp_path / "r" / name).stat().st_size > 0
    assert main(["--checkpoint", str(ckpt), "--data", str(prepared), "--out", str(tmp_path / "bad"),
                 "--probe-takes", "-1"]) == 2
