"""training.train with the tiny preset: a few steps, overfitting one batch, checkpoint + exact resume, config errors, DDP."""

from __future__ import annotations

import csv
import json
import math
import os
import socket
import time
from pathlib import Path

import pytest
import torch
from test_prepare import make_fake_dataset

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "training" / "configs" / "tiny_test.json"


@pytest.fixture(scope="module")
def prepared_dir(tmp_path_factory):
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path_factory.mktemp("zeggs_src_tr"))
    out = tmp_path_factory.mktemp("prep_tr") / "prepared"
    prepare(src, out, log=lambda *a: None)
    return out


def _cfg(prepared_dir, out, *overrides):
    from training.train import load_config

    return load_config(TINY, [f"data={json.dumps(str(prepared_dir))}", f"out={json.dumps(str(out))}", *overrides])


def test_few_steps_checkpoint_loadable(prepared_dir, tmp_path):
    from gesture_core.checkpoint import load_checkpoint
    from training.train import train

    summary = train(_cfg(prepared_dir, tmp_path / "run"))
    assert summary["step"] == 6 and len(summary["losses"]) == 6
    assert all(torch.isfinite(torch.tensor(summary["losses"])))
    run = tmp_path / "run"
    for name in ("final.safetensors", "final.json", "ckpt_0000003.safetensors", "ckpt_0000003.config.json",
                 "ckpt_0000003.train.safetensors", "ckpt_0000003.train.json", "ckpt_0000006.json", "latest.json"):
        assert (run / name).is_file(), name
    assert json.loads((run / "latest.json").read_text()) == {"prefix": "ckpt_0000006", "step": 6}
    loaded = load_checkpoint(run / "final.safetensors")
    assert loaded.stats.mean.shape == (1131,)
    assert loaded.config.root_joint == "Hips"  # the corpus' root: style examples are read with it
    assert sorted(loaded.labels) == ["Happy", "Neutral", "Sad"]  # the train split's styles
    assert loaded.label_embedding("Happy").shape == (loaded.config.d_style,)
    assert set(loaded.audio_stats) == {"mel", "energy", "raw"}
    info = loaded.training_info
    assert info["steps"] == 6 and info["seed"] == 0 and "command" in info
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert list((run / "tb").iterdir())  # TensorBoard event file


def test_generation_from_checkpoint(prepared_dir, tmp_path):
    """The trained checkpoint drives gesture_core.generate end to end."""
    import numpy as np

    from gesture_core.generate import StyleSpec, generate
    from training.train import train

    train(_cfg(prepared_dir, tmp_path / "run", "steps=2", "ckpt_every=100"))
    wave = np.sin(np.arange(16000) / 16000 * 2 * np.pi * 200).astype(np.float32) * 0.1
    m = generate(wave, style=StyleSpec.from_label("Happy"), checkpoint=tmp_path / "run" / "final.safetensors",
                 steps=2, sampler="ddim")
    assert m.n_frames == 60 and m.skeleton.n_joints == 75


def test_pose_basis_is_fitted_saved_and_resumed(prepared_dir, tmp_path):
    """latent_dim > 0: training fits the basis on the train split; the checkpoint carries it (half-precision
    weights included) and --resume continues with the same basis, not a refit."""
    from gesture_core.checkpoint import load_checkpoint
    from training.train import train

    ov = ("model.latent_dim=8", 'model.prediction="x0"', 'checkpoint_dtype="float16"')
    train(_cfg(prepared_dir, tmp_path / "run", *ov, "stop_after=3"))
    first = load_checkpoint(tmp_path / "run" / "final.safetensors").model.dit
    assert torch.allclose(first.basis.T @ first.basis, torch.eye(8), atol=1e-2)  # float16-rounded, orthonormal
    assert first.basis.dtype == torch.float32 and first.basis_scale.item() > 0
    psd = first.basis_psd  # temporal spectra fitted from windows of the model's length: not flat
    assert psd.shape == (8, first.basis_psd.shape[1]) and bool((psd[:, 0] > psd[:, -1]).all())
    train(_cfg(prepared_dir, tmp_path / "run", *ov), resume=True)
    resumed = load_checkpoint(tmp_path / "run" / "final.safetensors")
    assert resumed.training_info["steps"] == 6
    assert torch.equal(resumed.model.dit.basis, first.basis)
    assert json.loads((tmp_path / "run" / "final.json").read_text())["weights_dtype"] == "float16"


def test_priors_are_trained_and_logged(prepared_dir, tmp_path):
    """style_prior, speech_envelope: the loop adds the prior's likelihood term (logged as 'prior') and the
    priors leave their zero init; the checkpoint rebuilds a model that has them."""
    from gesture_core.checkpoint import load_checkpoint
    from training.train import train

    ov = ("model.latent_dim=8", 'model.prediction="x0_wiener"', "model.style_prior=true",
          "model.speech_envelope=true", "lr=0.01")
    train(_cfg(prepared_dir, tmp_path / "run", *ov, "steps=4", "log_every=1"))
    rows = list(csv.DictReader((tmp_path / "run" / "log.csv").open()))
    assert rows and all(math.isfinite(float(r["prior"])) for r in rows)
    loaded = load_checkpoint(tmp_path / "run" / "final.safetensors")
    assert loaded.config.style_prior and loaded.model.dit.prior.weight.abs().sum() > 0
    assert loaded.config.speech_envelope and loaded.model.dit.prior_envelope_head.weight.abs().sum() > 0
    from gesture_core.generate import StyleSpec, generate

    wave = (0.1 * torch.sin(torch.arange(16000) / 16000 * 2 * math.pi * 200)).numpy()
    motion = generate(wave, style=StyleSpec.from_label("Happy"), checkpoint=loaded, steps=2)  # samples with them
    assert motion.n_frames == 60 and math.isfinite(float(abs(motion.rotations).max()))


def test_loss_decreases_on_repeated_batch(prepared_dir):
    from gesture_core.models.gesture_model import GestureModel, ModelConfig
    from gesture_core.skeleton import zeggs
    from training.dataset import GestureWindows, collate, load_stats
    from training.losses import LossWeights, ReconLoss, total_loss
    from training.train import TrainStep

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", dropout=0.0, style_dropout=0.0)
    model = GestureModel(cfg)
    stats = load_stats(prepared_dir)
    ds = GestureWindows(prepared_dir, window=cfg.window, seed_frames=cfg.seed_frames, style_min=32, style_max=32,
                        audio_context=30, batch_size=8)
    batch = collate([ds[i] for i in range(8)])
    step = TrainStep(model, 30, ("mel", "energy", "raw"))
    recon = ReconLoss(stats, zeggs(), LossWeights())
    # Adam, not the loop's RAdam: RAdam's first steps are deliberately tiny (variance rectification)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        torch.manual_seed(1)  # same t and noise every step: only the weights change
        o = step(batch)
        loss, _ = total_loss(o["eps_hat"], o["eps"], o["x0_hat"], batch["motion"], o["abar"],
                             1 - batch["seed_mask"][..., 0], recon, o["mu"], o["logvar"], step=0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < 0.92 * losses[0], losses


def test_resume_is_exact(prepared_dir, tmp_path):
    from training.train import train

    straight = train(_cfg(prepared_dir, tmp_path / "a"))["losses"]
    first = train(_cfg(prepared_dir, tmp_path / "b", "stop_after=3"))
    assert first["step"] == 3
    second = train(_cfg(prepared_dir, tmp_path / "b"), resume=True)
    assert second["step"] == 6
    assert first["losses"] + second["losses"] == straight
    rows = list(csv.DictReader((tmp_path / "b" / "log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]


def test_unknown_config_keys(tmp_path):
    from gesture_core.errors import ConfigError
    from training.train import build_model_config, load_config, main

    with pytest.raises(ConfigError, match="'bogus'"):
        load_config(TINY, ["bogus=1"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"steps": 3, "lerning_rate": 1e-4}))
    with pytest.raises(ConfigError, match="'lerning_rate'"):
        load_config(bad)
    with pytest.raises(ConfigError, match="'widthh'"):
        build_model_config(load_config(TINY, ["model.widthh=3"]))
    with pytest.raises(ConfigError, match="'klx'"):
        from training.losses import LossWeights

        LossWeights.from_dict(load_config(TINY, ["loss.klx=3"])["loss"])
    # a removed loss term is read at its off value and refused, naming it, at any other
    assert LossWeights.from_dict({"hold": 0.0, "hold_before": 6, "beat": 1.0}) == LossWeights()
    with pytest.raises(ConfigError, match="loss.hold = 2.0: this switch was removed"):
        LossWeights.from_dict({"hold": 2.0})
    with pytest.raises(ConfigError, match="ModelConfig.beat_events = True"):
        build_model_config(load_config(TINY, ["model.beat_events=true"]))
    assert main(["--config", str(TINY), "nope=2"]) == 2


def test_model_takes_the_root_joint_of_its_corpus(prepared_dir, tmp_path):
    """The model's root joint comes from the prepared corpus (a corpus from before it was recorded: ZeroEGGS's
    Spine2); a model.root_joint that contradicts the corpus is refused, naming both."""
    from gesture_core.errors import ConfigError
    from training.train import build_model_config, data_root_joint

    cfg = _cfg(prepared_dir, tmp_path / "r")
    assert data_root_joint(build_model_config(cfg), cfg).root_joint == "Hips"
    old = tmp_path / "old"
    old.mkdir()
    index = json.loads((prepared_dir / "index.json").read_text())
    del index["root_joint"]
    (old / "index.json").write_text(json.dumps(index))
    cfg = _cfg(old, tmp_path / "r")
    assert data_root_joint(build_model_config(cfg), cfg).root_joint == "Spine2"
    cfg = _cfg(prepared_dir, tmp_path / "r", 'model.root_joint="Spine2"')
    with pytest.raises(ConfigError, match="root_joint = 'Spine2'.*rooted at 'Hips'"):
        data_root_joint(build_model_config(cfg), cfg)


def test_every_shipped_config_parses_and_builds_its_model():
    """Each file in training/configs loads, its model config and loss weights build, and the model is built (on the
    meta device: shapes only); the bundled config builds the bundled checkpoint's architecture."""
    from gesture_core.checkpoint import DEFAULT_CHECKPOINT
    from gesture_core.models.gesture_model import GestureModel, ModelConfig
    from training.losses import LossWeights
    from training.train import build_model_config, load_config

    names = sorted(p.name for p in (REPO / "training" / "configs").glob("*.json"))
    assert {"tiny_test.json", "bundled_fast.json", "paper_gpu.json"} <= set(names) and len(names) >= 5
    built = {}
    for name in names:
        cfg = load_config(REPO / "training" / "configs" / name)
        mcfg = build_model_config(cfg)
        LossWeights.from_dict(cfg["loss"])
        with torch.device("meta"):
            built[name] = GestureModel(mcfg).state_dict()
        assert built[name], name
    bundled = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["config"]
    want = ModelConfig.from_checkpoint_dict(bundled)
    got = build_model_config(load_config(REPO / "training" / "configs" / "bundled_fast.json"))
    assert {k: v for k, v in got.to_dict().items() if k != "pose_dim"} == \
        {k: v for k, v in want.to_dict().items() if k != "pose_dim"}
    assert {k: v.shape for k, v in built["bundled_fast.json"].items()} == \
        {k: v.shape for k, v in GestureModel(want).state_dict().items()}
    assert load_config(REPO / "training" / "configs" / "paper_gpu.json")["batch_size"] == 32


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg: dict, result_dir: str):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from training.train import train

    summary = train(cfg)
    Path(result_dir, f"rank{rank}.json").write_text(json.dumps(summary["param_sums"]))
    dist.destroy_process_group()


def test_ddp_two_cpu_ranks_stay_in_sync(prepared_dir, tmp_path):
    import torch.multiprocessing as mp

    cfg = _cfg(prepared_dir, tmp_path / "ddp", "steps=3", "ckpt_every=100", "label_windows=1")
    t0 = time.time()
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, join=True)
    a = json.loads((tmp_path / "rank0.json").read_text())
    b = json.loads((tmp_path / "rank1.json").read_text())
    assert a == b  # bit-identical parameters on both ranks
    assert (tmp_path / "ddp" / "final.safetensors").is_file()
    print(f"DDP test took {time.time() - t0:.1f} s")


def test_pose_basis_band_axes_are_fitted_around_each_take(prepared_dir):
    """band_axes 'take': fit_pose_basis gives the fit each window's take, so on the lowest band's axes the windows'
    spread around their take's mean is uncorrelated between axes; with 'pooled' it is not."""
    from gesture_core.models.gesture_model import GestureModel, ModelConfig
    from gesture_core.models.prior import dct_matrix
    from training.dataset import GestureWindows
    from training.train import fit_pose_basis

    offdiag = {}
    for kind in ("take", "pooled"):
        cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, band_prior=True, band_axes=kind)
        model = GestureModel(cfg)
        ds = GestureWindows(prepared_dir, window=cfg.window, seed_frames=cfg.seed_frames, style_min=32, style_max=32,
                            audio_context=30, batch_size=8)
        fit_pose_basis(model, ds, max_windows=10**6)
        dit, w = model.dit, cfg.window
        spread = []
        for t in ds.takes:
            x = torch.stack([ds._norm(ds.motion[s : s + w]) for s in range(t["start"], t["end"] - w + 1, w // 2)])
            dc = dct_matrix(w, torch.float64)[0] @ x.double() @ dit.basis.double()  # (windows, k)
            spread.append(dc - dc.mean(0))
        a = torch.cat(spread) @ dit.band_rot[0].double()
        cov = a.T @ a
        offdiag[kind] = float((cov - torch.diag(cov.diag())).abs().max() / cov.diag().max())
    assert offdiag["take"] < 1e-4 < 0.01 < offdiag["pooled"], offdiag


# ------------------------------------------------------------------------------ the paper's pretrained AST


def _paper_cfg(prepared_dir, out, snapshot, *overrides):
    from test_configs import PAPER_SMALL, SMALL_RUN

    from training.train import load_config

    return load_config(REPO / "training" / "configs" / "paper_gpu.json",
                       [f"data={json.dumps(str(prepared_dir))}", f"out={json.dumps(str(out))}", *SMALL_RUN, *PAPER_SMALL,
                        f"ast_weights={json.dumps(str(snapshot))}", "stop_after=0", *overrides])  # fmt: skip


def _ast_tensors(state: dict, prefix: str) -> dict:
    """Our AST's tensors in a model state dict, by our names."""
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def test_pretrained_ast_loads_exactly_stays_frozen_then_trains(prepared_dir, tmp_path):
    """ast_weights (a snapshot folder) is loaded before step 0: every AST tensor is the file's; ast_frozen_steps keeps
    them so (raw weights and EMA) for those steps; after them they train."""
    from test_configs import make_hf_snapshot

    from gesture_core.checkpoint import load_checkpoint
    from gesture_core.models.ast import AudioSpectrogramTransformer, load_hf_ast_weights
    from training.train import train

    snap = tmp_path / "snap"
    make_hf_snapshot(snap, seed=3)
    ref = AudioSpectrogramTransformer(mel_bins=128, max_frames=64, hidden=32, depth=2, heads=2)
    load_hf_ast_weights(ref, snap / "model.safetensors")
    want = ref.state_dict()
    lr = ("warmup_steps=0", "lr=0.5")  # RAdam starts with plain gradient steps: at 1e-4 too small to change a float32
    train(_paper_cfg(prepared_dir, tmp_path / "run", snap, "steps=2", "ast_frozen_steps=2", *lr))
    from safetensors.torch import load_file

    raw = _ast_tensors(load_file(str(tmp_path / "run" / "ckpt_0000002.train.safetensors")), "model.audio_encoder.freq_stream.")
    ema = _ast_tensors(load_checkpoint(tmp_path / "run" / "final.safetensors").model.state_dict(), "audio_encoder.freq_stream.")
    assert set(raw) == set(want)
    assert all(torch.equal(raw[k], want[k]) and torch.equal(ema[k], want[k]) for k in want)
    out = train(_paper_cfg(prepared_dir, tmp_path / "run", snap, "steps=3", "ast_frozen_steps=2", *lr), resume=True)
    assert out["step"] == 3
    raw = _ast_tensors(load_file(str(tmp_path / "run" / "ckpt_0000003.train.safetensors")), "model.audio_encoder.freq_stream.")
    assert sum(not torch.equal(raw[k], want[k]) for k in want) > len(want) // 2  # thawed: the AST trains


@pytest.mark.parametrize("case, needle", [
    ("missing", r"nowhere.*AST weights not found"),
    ("no file in folder", r"empty.*no model\.safetensors"),
    ("config mismatch", r"config\.json.*hidden_size is 48, the model's AST has 32"),
    ("missing tensor", r"model\.safetensors.*missing AST key 'encoder\.layer\.1\.output\.dense\.weight'"),
    ("own AST", r"ast_weights is set, but the model has its own small AST"),
    ("frozen without weights", r"ast_frozen_steps > 0 needs ast_weights"),
    ("no wave in corpus", r"wave\.npy.*'fbank'"),
    ("cuda", r"device = 'cuda', but this torch"),
    ("amp", r"amp = 'fp8'"),
])  # fmt: skip
def test_paper_setup_errors_name_the_file_or_key_before_any_step(prepared_dir, tmp_path, case, needle):
    """A missing or wrong AST weights file, a config asking for CUDA without it, a corpus without the inputs the
    model reads: one GestureError naming the file or key, and no step runs (no log, no checkpoint)."""
    import shutil

    from safetensors.torch import load_file, save_file
    from test_configs import make_hf_snapshot

    from gesture_core.errors import GestureError
    from training.train import train

    if case == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    snap, data, extra = tmp_path / "snap", prepared_dir, []
    make_hf_snapshot(snap)
    if case == "missing":
        snap = tmp_path / "nowhere"
    elif case == "no file in folder":
        snap = tmp_path / "empty"
        snap.mkdir()
    elif case == "config mismatch":
        (snap / "config.json").write_text(json.dumps({**json.loads((snap / "config.json").read_text()), "hidden_size": 48}))
    elif case == "missing tensor":
        sd = load_file(str(snap / "model.safetensors"))
        save_file({k: v for k, v in sd.items() if "layer.1.output.dense.weight" not in k}, str(snap / "model.safetensors"))
    elif case == "own AST":
        extra = ["model.ast_pretrained=false", "model.ast_mel_bins=80", "model.ast_patch=[16,4]", "model.ast_stride=[16,4]",
                 "ast_frozen_steps=0"]  # fmt: skip
    elif case == "frozen without weights":
        extra = ['ast_weights=""', "ast_frozen_steps=5"]
    elif case == "no wave in corpus":
        data = tmp_path / "old_corpus"
        shutil.copytree(prepared_dir, data)
        (data / "wave.npy").unlink()
    elif case == "cuda":
        extra = ['device="cuda"']
    elif case == "amp":
        extra = ['amp="fp8"']
    cfg = _paper_cfg(data, tmp_path / "run", snap, *extra)
    with pytest.raises(GestureError, match=needle):
        train(cfg)
    assert not (tmp_path / "run" / "log.csv").exists() and not list((tmp_path / "run").glob("ckpt_*"))


def test_paper_checkpoint_generates_from_the_cli(prepared_dir, tmp_path):
    """A paper-layout checkpoint (pretrained AST on the fbank) runs through `gesture generate`, which feeds it the
    fbank of the file, and gives what generate() gives for the same waveform."""
    import numpy as np
    import soundfile as sf
    from test_configs import make_hf_snapshot

    from gesture_core.bvh import read_bvh
    from gesture_core.cli import main as cli_main
    from gesture_core.generate import StyleSpec, generate
    from training.train import train

    make_hf_snapshot(tmp_path / "snap")
    train(_paper_cfg(prepared_dir, tmp_path / "run", tmp_path / "snap", "steps=1", "ast_frozen_steps=0"))
    ckpt = tmp_path / "run" / "final.safetensors"
    wave = (0.2 * np.sin(np.arange(24000) / 16000 * 2 * np.pi * 150) * (np.arange(24000) % 4000 < 2000)).astype(np.float32)
    sf.write(tmp_path / "a.wav", wave, 16000)
    args = ["generate", "--audio", str(tmp_path / "a.wav"), "--label", "Happy", "--checkpoint", str(ckpt), "--steps", "3",
            "--out", str(tmp_path / "a.bvh"), "--quiet"]  # fmt: skip
    assert cli_main(args) == 0
    got = read_bvh(tmp_path / "a.bvh")
    want = generate(wave, StyleSpec(label="Happy"), checkpoint=ckpt, steps=3)
    assert got.n_frames == want.n_frames == 90
    np.testing.assert_allclose(got.world()[1], want.world()[1], atol=0.05)  # BVH text rounding


def test_ddp_ranks_stay_in_sync_when_the_ast_thaws(prepared_dir, tmp_path):
    """The DDP wrapper is rebuilt when the frozen AST starts to train; both ranks keep bit-identical weights."""
    import torch.multiprocessing as mp
    from test_configs import make_hf_snapshot

    make_hf_snapshot(tmp_path / "snap")
    cfg = _paper_cfg(prepared_dir, tmp_path / "ddp", tmp_path / "snap", "steps=3", "ast_frozen_steps=1", 'amp="none"',
                     "eval_every=0")
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, join=True)
    assert json.loads((tmp_path / "rank0.json").read_text()) == json.loads((tmp_path / "rank1.json").read_text())
