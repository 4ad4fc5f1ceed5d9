"""End to end: synthetic corpus -> prepare -> a (random) tiny checkpoint -> evaluation report."""

import json

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    from training.prepare_zeggs import prepare
    from training.synth import build_corpus

    root = tmp_path_factory.mktemp("eval")
    build_corpus(root / "corpus", minutes=1.0, seed=3, styles=["Speech", "Still"], take_seconds=(8.0, 11.0))
    prepare(root / "corpus", root / "prepared", log=lambda *a: None)
    return root / "prepared"


def _tiny_checkpoint(path, prepared):
    from gesture_core.checkpoint import save_checkpoint
    from gesture_core.features import FeatureStats
    from gesture_core.models.gesture_model import GestureModel, ModelConfig
    from gesture_core.skeleton import zeggs, zeggs_labels

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny")
    model = GestureModel(cfg)
    stats = FeatureStats.from_arrays(dict(np.load(prepared / "stats.npz")))
    labels = zeggs_labels()
    return save_checkpoint(path, model, cfg, stats, zeggs(), labels, torch.zeros(len(labels), cfg.d_style))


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
    assert json.loads((tmp_path / "report" / "report.json").read_text())["n_clips"] == 2
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| shuffled style |" in md and "| ground truth, other audio |" in md and "FGD floor" in md
