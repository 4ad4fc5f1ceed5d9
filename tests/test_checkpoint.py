"""Checkpoints: safetensors + JSON round trip, and a clear CheckpointError for every way a checkpoint can be broken."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from gesture_core.checkpoint import DEFAULT_CHECKPOINT, FORMAT_VERSION, json_path_for, load_checkpoint, save_checkpoint
from gesture_core.errors import CheckpointError, ConfigError
from gesture_core.features import FeatureStats
from gesture_core.models.gesture_model import GestureModel, ModelConfig
from gesture_core.skeleton import zeggs, zeggs_labels

N_LABELS = 3


def make_tiny(path, seed: int = 0, edit=None, sampling=None, **cfg_overrides):
    """A tiny-preset model with random (not zero-initialised) weights saved through save_checkpoint (sampling: its
    recommended guidance scales).

    adaLN-Zero starts the DiT's output layers at zero, which would make every prediction 0 and hide
    differences between conditions, so every parameter gets a small random perturbation; edit(model), if
    given, then changes what a test needs before the model is saved.
    """
    torch.manual_seed(seed)
    cfg = ModelConfig.preset("tiny", **cfg_overrides)
    model = GestureModel(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        if edit is not None:
            edit(model)
    rng = np.random.default_rng(seed)
    stats = FeatureStats(rng.normal(0, 1, cfg.pose_dim), rng.uniform(0.5, 2.0, cfg.pose_dim))
    labels = zeggs_labels()[:N_LABELS]
    emb = torch.randn(N_LABELS, cfg.d_style)
    return save_checkpoint(
        path, model, cfg, stats, zeggs(), labels, emb, training_info={"preset": "tiny", "steps": 0, "note": "random"},
        sampling=sampling,
    ), model, stats, emb


def test_round_trip(tmp_path):
    path, model, stats, emb = make_tiny(tmp_path / "m.safetensors")
    assert path.is_file() and json_path_for(path).is_file()
    loaded = load_checkpoint(path)
    ref = model.state_dict()
    got = loaded.model.state_dict()
    assert set(ref) == set(got)
    for k in ref:
        assert torch.equal(ref[k], got[k]), k
    np.testing.assert_array_equal(loaded.stats.mean, stats.mean)
    np.testing.assert_array_equal(loaded.stats.std, stats.std)
    assert loaded.labels == zeggs_labels()[:N_LABELS]
    assert torch.equal(loaded.label_embeddings, emb)
    assert torch.equal(loaded.label_embedding(loaded.labels[1]), emb[1])
    assert loaded.config.to_dict() == model.cfg.to_dict()
    assert loaded.skeleton.same_topology(zeggs())
    np.testing.assert_allclose(loaded.skeleton.offsets, zeggs().offsets)
    assert loaded.training_info["note"] == "random"
    assert loaded.preset == "tiny"
    assert loaded.n_parameters == sum(p.numel() for p in model.parameters())
    assert not loaded.model.training
    meta = json.loads(json_path_for(path).read_text())
    assert meta["format_version"] == FORMAT_VERSION


def test_half_precision_weights_load_as_float32(tmp_path):
    """weights_dtype=float16 halves the file; the loaded model is float32 and equal to the rounded weights."""
    path, model, stats, emb = make_tiny(tmp_path / "full.safetensors")
    half = save_checkpoint(tmp_path / "half.safetensors", model, model.cfg, stats, zeggs(), zeggs_labels()[:N_LABELS],
                           emb, weights_dtype="float16")
    assert half.stat().st_size < 0.6 * path.stat().st_size
    loaded = load_checkpoint(half)
    assert json.loads(json_path_for(half).read_text())["weights_dtype"] == "float16"
    for k, ref in model.state_dict().items():
        got = loaded.model.state_dict()[k]
        assert got.dtype == ref.dtype, k
        assert torch.equal(got, ref.half().to(ref.dtype)), k
    assert torch.equal(loaded.label_embeddings, emb)  # embeddings and stats are kept at full precision
    np.testing.assert_array_equal(loaded.stats.std, stats.std)
    with pytest.raises(ValueError, match="weights_dtype"):
        save_checkpoint(tmp_path / "bad.safetensors", model, model.cfg, stats, weights_dtype="bfloat8")


def test_loading_never_unpickles(tmp_path, monkeypatch):
    path, *_ = make_tiny(tmp_path / "m.safetensors")

    def boom(*a, **k):
        raise AssertionError("checkpoint loading must not unpickle")

    monkeypatch.setattr(torch, "load", boom)
    monkeypatch.setattr(pickle, "load", boom)
    monkeypatch.setattr(pickle, "loads", boom)
    assert load_checkpoint(path).n_parameters > 0


def _edit_tensors(path, fn):
    from safetensors.torch import load_file, save_file

    t = load_file(str(path))
    fn(t)
    save_file(t, str(path))


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.safetensors")


def test_default_checkpoint_absent_says_so():
    if DEFAULT_CHECKPOINT.is_file():
        pytest.skip("the bundled model exists")
    with pytest.raises(CheckpointError, match="bundled model has not been trained"):
        load_checkpoint(None)


def test_missing_json(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    json_path_for(path).unlink()
    with pytest.raises(CheckpointError, match="JSON missing"):
        load_checkpoint(path)


def test_wrong_format_version(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    jp = json_path_for(path)
    meta = json.loads(jp.read_text())
    meta["format_version"] = 999
    jp.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format version 999"):
        load_checkpoint(path)


def test_corrupt_json_and_weights(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    json_path_for(path).write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)
    path2, *_ = make_tiny(tmp_path / "n.safetensors")
    path2.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(path2)


def test_missing_tensor(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    _edit_tensors(path, lambda t: t.pop(next(k for k in t if k.startswith("model.dit."))))
    with pytest.raises(CheckpointError, match="missing tensors"):
        load_checkpoint(path)


def test_extra_tensor(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    _edit_tensors(path, lambda t: t.__setitem__("model.dit.surplus", torch.zeros(2)))
    with pytest.raises(CheckpointError, match="unexpected tensors"):
        load_checkpoint(path)
    path2, *_ = make_tiny(tmp_path / "n.safetensors")
    _edit_tensors(path2, lambda t: t.__setitem__("stray", torch.zeros(2)))
    with pytest.raises(CheckpointError, match="unexpected tensors"):
        load_checkpoint(path2)


def test_shape_mismatch(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    jp = json_path_for(path)
    meta = json.loads(jp.read_text())
    meta["config"]["hidden"] = 32  # the weights were made for hidden 64
    jp.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(path)


def test_bad_config_key(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    jp = json_path_for(path)
    meta = json.loads(jp.read_text())
    meta["config"]["no_such_key"] = 1
    jp.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="no_such_key"):
        load_checkpoint(path)


def test_recommended_guidance_is_stored_and_checked(tmp_path):
    """A checkpoint's recommended guidance scale comes back from its JSON, a given scale wins over it, and a JSON
    recommending what the model cannot do (or nonsense) is refused naming the file and the key."""
    path, *_ = make_tiny(tmp_path / "b.safetensors", sampling={"guidance": 1.5})
    loaded = load_checkpoint(path)
    assert loaded.sampling == {"guidance": 1.5}
    assert loaded.guidance() == 1.5 and loaded.guidance(1) == 1.0 and loaded.guidance(None) == 1.5
    plain, *_ = make_tiny(tmp_path / "p.safetensors")
    assert load_checkpoint(plain).guidance() == 1.0
    with pytest.raises(ConfigError, match="beat_guidance = 2.0: this guidance was removed"):
        make_tiny(tmp_path / "x.safetensors", sampling={"beat_guidance": 2.0})
    assert not (tmp_path / "x.safetensors").exists()
    # older JSON naming a removed guidance scale at 1 (off) still loads
    old, *_ = make_tiny(tmp_path / "o.safetensors", sampling={"guidance": 1.5, "audio_guidance": 1.0, "beat_guidance": 1})
    assert load_checkpoint(old).sampling == {"guidance": 1.5}
    meta = json.loads(json_path_for(plain).read_text())
    # the timestep the chain stops at travels the same way (any model), as an int; given values win
    stop, *_ = make_tiny(tmp_path / "e.safetensors", sampling={"end_t": 40.0, "guidance": 1.5})
    loaded = load_checkpoint(stop)
    assert loaded.sampling == {"end_t": 40, "guidance": 1.5} and type(loaded.sampling["end_t"]) is int
    assert loaded.end_t() == 40 and loaded.end_t(0) == 0 and load_checkpoint(plain).end_t() == 0
    # ... and so does the retiming shift (s), as a float
    late, *_ = make_tiny(tmp_path / "r.safetensors", sampling={"retime": 0.25})
    assert load_checkpoint(late).retime() == 0.25 and load_checkpoint(late).retime(0) == 0
    assert load_checkpoint(plain).retime() == 0.0
    # ... and the output smoothing's sd (frames), as a float
    soft, *_ = make_tiny(tmp_path / "s.safetensors", sampling={"smooth": 2})
    assert load_checkpoint(soft).smooth() == 2.0 and load_checkpoint(soft).smooth(0) == 0
    assert load_checkpoint(plain).smooth() == 0.0
    for bad, needle in (({"beat_guidance": 2.0}, "sampling.beat_guidance = 2.0: this guidance was removed"),
                        ({"audio_guidance": 3}, "sampling.audio_guidance = 3"),
                        ({"end_t": -1}, "sampling.end_t must be a whole timestep in [0, 999]"),
                        ({"end_t": 1000}, "[0, 999], got 1000"), ({"end_t": 2.5}, "got 2.5"), ({"end_t": "40"}, "got '40'"),
                        ({"guidance": -1}, "sampling.guidance must be a finite number >= 0"), ({"guidance": "2"}, "number"),
                        ({"guidance": float("inf")}, "finite"),
                        ({"retime": 0.6}, "sampling.retime must be a number of seconds from 0 (off) to 0.5, got 0.6"),
                        ({"retime": -0.1}, "got -0.1"), ({"retime": "0.2"}, "got '0.2'"),
                        ({"smooth": 11}, "sampling.smooth must be a number of frames in [0, 10], got 11"),
                        ({"smooth": -1}, "got -1"), ({"smooth": True}, "got True"),
                        ({"style_guidance": 2}, "unknown sampling key 'style_guidance'"), ([2.0], "must be an object")):
        json_path_for(plain).write_text(json.dumps({**meta, "sampling": bad}))
        with pytest.raises(CheckpointError, match="p.json") as ei:
            load_checkpoint(plain)
        assert needle in str(ei.value), (bad, str(ei.value))


def test_label_embeddings_must_match_labels(tmp_path):
    path, *_ = make_tiny(tmp_path / "m.safetensors")
    _edit_tensors(path, lambda t: t.__setitem__("labels.embeddings", t["labels.embeddings"][:1].clone()))
    with pytest.raises(CheckpointError, match="label embeddings"):
        load_checkpoint(path)


def test_checkpoint_from_before_a_config_key_existed_loads_as_written(tmp_path):
    """A key missing from a stored config (written before it existed) gets the value that rebuilds the saved
    network, not today's default: such a checkpoint loads and predicts exactly as before."""
    old = dict(style_to_dit=False, output_floor=0.0, latent_dim=0)
    path, model, _, _ = make_tiny(tmp_path / "old.safetensors", **old)
    meta = json.loads(json_path_for(path).read_text())
    for key in ModelConfig.ADDED_KEYS:
        meta["config"].pop(key)
    json_path_for(path).write_text(json.dumps(meta))
    loaded = load_checkpoint(path)
    assert loaded.config.style_to_dit is False and loaded.config.output_floor == 0.0
    cfg = loaded.config
    g = torch.Generator().manual_seed(0)
    x, c = torch.randn(1, cfg.window, cfg.pose_dim, generator=g), torch.randn(1, cfg.window, cfg.c_dim, generator=g)
    with torch.no_grad():
        want = model.eval().denoise(x, torch.tensor([300]), c)
        assert torch.equal(loaded.model.eval().denoise(x, torch.tensor([300]), c), want)


@pytest.mark.parametrize("key, on", [("speech_prior", True), ("beat_events", True), ("audio_dropout", 0.15)])
def test_checkpoint_naming_a_removed_switch_loads_when_off_and_is_refused_when_on(tmp_path, key, on):
    """A checkpoint written while the switch existed names it in its config: off, it loads and predicts as saved;
    on (the network it needs is gone), loading fails naming the JSON file and the field."""
    path, model, _, _ = make_tiny(tmp_path / "old.safetensors")
    meta = json.loads(json_path_for(path).read_text())
    off = {"speech_prior": False, "beat_events": False, "audio_dropout": 0.0, "sigma_data": 0.5}
    json_path_for(path).write_text(json.dumps({**meta, "config": {**meta["config"], **off}}))
    loaded = load_checkpoint(path)
    cfg = loaded.config
    g = torch.Generator().manual_seed(0)
    x, c = torch.randn(1, cfg.window, cfg.pose_dim, generator=g), torch.randn(1, cfg.window, cfg.c_dim, generator=g)
    with torch.no_grad():
        assert torch.equal(loaded.model.eval().denoise(x, torch.tensor([300]), c),
                           model.eval().denoise(x, torch.tensor([300]), c))
    json_path_for(path).write_text(json.dumps({**meta, "config": {**meta["config"], key: on}}))
    with pytest.raises(CheckpointError, match="old.json") as ei:
        load_checkpoint(path)
    assert f"ModelConfig.{key} = {on!r}: this switch was removed" in str(ei.value)


def _edit_json(path, fn):
    jp = json_path_for(path)
    meta = json.loads(jp.read_text())
    fn(meta)
    jp.write_text(json.dumps(meta))


@pytest.mark.parametrize("case, needle", [
    ("deep json", "nested too deeply"),
    ("huge config", "shape"),
    ("stats shape", "pose normalisation: mean"),
    ("stats std", "std has values <= 0"),
    ("label shape", "label embeddings"),
    ("nan weight", "NaN or infinite"),
    ("audio stats shape", "mel audio normalisation"),
])  # fmt: skip
def test_broken_checkpoints_are_refused_at_load_naming_the_file(tmp_path, capsys, case, needle):
    """Each is found when the checkpoint loads (so also by `gesture info`), with exit 2 and one line naming the file;
    a config asking for a huge model is refused from the shapes alone, before anything that size is allocated."""
    import resource

    from gesture_core.cli import main

    path, *_ = make_tiny(tmp_path / "m.safetensors")
    if case == "deep json":
        jp = json_path_for(path)
        jp.write_text(jp.read_text()[:-1] + ', "x": ' + "[" * 100000 + "]" * 100000 + "}")
    elif case == "huge config":
        _edit_json(path, lambda m: m["config"].update(hidden=2**17, heads=2, frame_dim=2**17))  # ~100 GB of weights
    elif case == "stats shape":
        _edit_tensors(path, lambda t: t.update({"stats.mean": t["stats.mean"][:100]}))
    elif case == "stats std":
        _edit_tensors(path, lambda t: t["stats.std"].__setitem__(5, 0.0))
    elif case == "label shape":
        _edit_tensors(path, lambda t: t.update({"labels.embeddings": t["labels.embeddings"][:, :3].contiguous()}))
    elif case == "nan weight":
        _edit_tensors(path, lambda t: next(v for k, v in t.items() if k.startswith("model.") and v.is_floating_point())
                      .view(-1).__setitem__(0, float("nan")))
    elif case == "audio stats shape":  # the log-mel's normalisation of 7 bands, not 80

        def add_mel(t):
            t["audio_stats.mel.mean"], t["audio_stats.mel.std"] = torch.zeros(7), torch.ones(7)

        _edit_tensors(path, add_mel)
        _edit_json(path, lambda m: m.update(audio_stats=["mel"]))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(CheckpointError, match=needle) as exc:
        load_checkpoint(path)
    assert str(path.name) in str(exc.value) or json_path_for(path).name in str(exc.value)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 2**20  # < 1 GiB (kB units)
    assert main(["info", "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle.split()[0] in err


def test_loading_builds_the_model_without_random_init_or_torch_dynamo(tmp_path):
    """A load builds the model twice (shapes on the meta device, then the real one) without initialising weights it
    then replaces: in a fresh process torch._dynamo stays unimported (importing it cost seconds of every CLI run),
    the loaded weights are the saved ones, and torch.nn.init works as before afterwards."""
    import subprocess
    import sys

    path, model, *_ = make_tiny(tmp_path / "m.safetensors")
    code = ("import sys, torch\nfrom gesture_core.checkpoint import load_checkpoint\n"
            f"m = load_checkpoint({str(path)!r})\n"
            "w = torch.empty(3, 3)\ntorch.nn.init.ones_(w)\n"
            "print('torch._dynamo' in sys.modules, bool((w == 1).all()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]
    loaded = load_checkpoint(path)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[k], v.float() if v.is_floating_point() else v)
