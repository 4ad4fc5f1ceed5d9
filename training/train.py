"""Train the gesture model on a prepared corpus: ``python -m training.train --config FILE [key=value ...]``.

Readable top to bottom, nanoGPT style: config -> data -> model -> loop -> checkpoints. Multi-GPU /
multi-node through ``torchrun`` (DDP; NCCL on GPUs, gloo on CPU). ``--resume`` continues from the
newest checkpoint of the run folder exactly: every step reseeds torch from (seed, step, rank) and
the data stream is a pure function of (seed, step), so the restored weights, optimizer, scheduler
and EMA reproduce the uninterrupted run's losses (RNG states are saved as well, for inspection).

Run folder (``out``): ``ckpt_NNNNNNN.safetensors/.json`` generation checkpoints (EMA weights, stats,
skeleton, label embeddings; gesture_core.checkpoint format), ``ckpt_NNNNNNN.train.safetensors/.json``
training state (raw weights, EMA, optimizer tensors; JSON for the rest; never pickle),
``ckpt_NNNNNNN.config.json`` the run config, ``latest.json`` (written last, atomically: the newest
complete checkpoint), ``final.safetensors/.json``, ``log.csv`` and TensorBoard events under ``tb/``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from gesture_core.errors import ConfigError, GestureError

DEFAULTS: dict = {
    "data": "data/prepared",  # prepared corpus (python -m training.prepare_zeggs)
    "out": "runs/train",  # run folder
    "model": {"preset": "fast"},  # ModelConfig preset + field overrides (incl. style_dropout, seed_prob, diffusion)
    "steps": 10000,
    "batch_size": 32,  # global batch (split over DDP ranks)
    "lr": 1e-4,
    "lr_final_ratio": 0.1,  # exponential decay: lr(step) = lr * ratio ** (step / steps)
    "warmup_steps": 0,  # linear LR warm-up before the decay
    "weight_decay": 0.0,
    "betas": [0.9, 0.999],  # RAdam's; its variance rectification warms up over ~2 / (1 - beta2) steps
    "grad_clip": 1.0,
    "ema_decay": 0.999,
    "style_min": 256,
    "style_max": 512,
    "audio_context": 30,  # audio frames either side of the window (matches gesture_core.generate)
    "window_stride": 0,  # slot stride of the window sampler; 0 = window // 4
    "normalize_audio": True,
    "loss": {},  # training.losses.LossWeights overrides
    "seed": 0,
    "device": "auto",  # auto | cpu | cuda
    "amp": "none",  # none | bf16: autocast the forward pass to bfloat16 on CUDA (GPUs since Ampere); CPUs train in float32
    "threads": 0,  # torch CPU threads, 0 = leave torch's default
    "num_workers": 0,  # data-loader processes; with CUDA their batches come in pinned memory
    "ast_weights": "",  # pretrained AudioSet AST (HF layout: model.safetensors or a snapshot folder), loaded before step 0
    "ast_frozen_steps": 0,  # keep those AST weights frozen for this many steps
    "log_every": 10,
    "eval_every": 500,
    "eval_batches": 4,
    "ckpt_every": 500,
    "keep_checkpoints": 3,
    "label_windows": 16,  # style windows per label for the stored mean label embeddings
    "checkpoint_dtype": "float32",  # generation checkpoints' weights: float32 | float16 (training state stays float32)
    "sampling": {},  # what the checkpoints recommend, generation's defaults: guidance scales and end_t (check_sampling)
    "max_minutes": 0,  # stop (and checkpoint) after this many minutes; 0 = no limit
    "stop_after": 0,  # stop (and checkpoint) at this step without changing the schedule; 0 = run to `steps`
    "progress": True,
}


# ----------------------------------------------------------------------------------------- config


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_override(cfg: dict, key: str, value) -> None:
    """Set a dotted key (``loss.kl=0.01``, ``model.d_model=256``); unknown top-level keys are errors.

    Keys under ``model`` and ``loss`` are checked when ModelConfig / LossWeights are built.
    """
    parts = key.split(".")
    if parts[0] not in DEFAULTS:
        raise ConfigError(f"unknown config key {key!r}; known: {', '.join(sorted(DEFAULTS))}")
    node = cfg
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            raise ConfigError(f"config key {key!r}: {p!r} is not a section")
        node = node[p]
    if len(parts) == 1 and isinstance(DEFAULTS[key], dict) and not isinstance(value, dict):
        raise ConfigError(f"config key {key!r} is a section; set {key}.FIELD=VALUE instead")
    node[parts[-1]] = value


def load_config(path, overrides=()) -> dict:
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        try:
            user = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{path}: cannot read config: {e}") from None
        for k, v in user.items():
            if k.startswith("_"):  # comments
                continue
            apply_override(cfg, k, copy.deepcopy(v))
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r} must look like key=value")
        k, v = ov.split("=", 1)
        apply_override(cfg, k.strip(), _parse_value(v))
    for k in ("steps", "batch_size"):
        if not isinstance(cfg[k], int) or cfg[k] < 1:
            raise ConfigError(f"{k} must be a positive integer, got {cfg[k]!r}")
    return cfg


def data_root_joint(mcfg, cfg: dict):
    """mcfg with the root joint of the prepared corpus' features (index.json; older corpora: ZeroEGGS's Spine2), so
    the checkpoint reads style examples as the model saw its data; a contradicting model.root_joint is an error."""
    from gesture_core.features import ZEGGS_ROOT_JOINT
    from training.dataset import load_index

    root = load_index(cfg["data"]).get("root_joint", ZEGGS_ROOT_JOINT)
    asked = cfg["model"].get("root_joint")
    if asked is not None and asked != root:
        raise ConfigError(f"model.root_joint = {asked!r}, but the features in {cfg['data']} are rooted at {root!r} "
                          "(prepare the corpus with --root-joint to change it)")
    return dataclasses.replace(mcfg, root_joint=root)


def build_model_config(cfg: dict):
    from gesture_core.models.gesture_model import ModelConfig

    spec = dict(cfg["model"])
    preset = spec.pop("preset", "fast")
    base = ModelConfig.preset(preset).to_dict()
    base.update(spec)
    return ModelConfig.from_dict(base)


# ----------------------------------------------------------------------------------- small pieces


class TrainStep(nn.Module):
    """One diffusion training forward pass (GestureModel.forward_train) and the targets the loss compares; a module
    so DDP sees (and syncs) every parameter use."""

    def __init__(self, model, audio_context: int, audio_kinds):
        super().__init__()
        self.model = model
        self.c = audio_context
        self.kinds = tuple(audio_kinds)

    def forward(self, batch: dict) -> dict:
        x0 = batch["motion"]
        out = self.model.forward_train({"x0": x0, "audio": {k: batch[k] for k in self.kinds}, "style": batch["style"],
                                        "seed_mask": batch["seed_mask"]}, audio_context=self.c)
        extra = {"prior_nll": out["prior_nll"]} if "prior_nll" in out else {}
        terms = {"x0_hat": out["x0_hat"], "mu": out["mu"], "logvar": out["logvar"], **extra}
        if self.model.cfg.prediction != "eps":
            # the DiT outputs x0: the diffusion term is MSE on x0 (eps-MSE would weight it by the SNR, up to 1e4),
            # and x0_hat is bounded at every t, so the reconstruction terms apply everywhere
            return {"eps_hat": out["x0_hat"], "eps": x0, "abar": torch.ones_like(out["recon_weight"]), **terms}
        return {"eps_hat": out["eps_hat"], "eps": out["eps"], "abar": out["recon_weight"], **terms}


class EMA:
    """Exponential moving average of the weights (floating tensors; buffers copied)."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.is_floating_point():
                s.lerp_(v.detach(), 1.0 - self.decay)
            else:
                s.copy_(v)

    def copy_to(self, model: nn.Module) -> None:
        model.load_state_dict(self.shadow)


def lr_lambda_for(cfg: dict):
    steps, warm, ratio = cfg["steps"], cfg["warmup_steps"], cfg["lr_final_ratio"]

    def f(step: int) -> float:
        warm_f = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        return warm_f * ratio ** (min(step, steps) / steps)

    return f


def check_device(cfg: dict, local_rank: int = 0) -> tuple[str, bool]:
    """(device type, bf16 autocast) from the config's device and amp, or ConfigError naming the key before any work."""
    dev_type = cfg["device"]
    if dev_type == "auto":
        dev_type = "cuda" if torch.cuda.is_available() else "cpu"
    if dev_type not in ("cpu", "cuda"):
        raise ConfigError(f"device = {cfg['device']!r}: expected 'auto', 'cpu' or 'cuda'")
    if dev_type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device = 'cuda', but this torch ({torch.__version__}, CUDA build {torch.version.cuda}) sees "
                              "no CUDA GPU; set device=cpu (or auto)")
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f"LOCAL_RANK {local_rank}, but only {torch.cuda.device_count()} GPU(s) are visible")
    if cfg["amp"] not in ("none", "bf16"):
        raise ConfigError(f"amp = {cfg['amp']!r}: expected 'none' or 'bf16'")
    amp = cfg["amp"] == "bf16" and dev_type == "cuda"  # CPUs without bfloat16 units emulate it, many times slower
    if amp and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"amp = 'bf16', but {torch.cuda.get_device_name(local_rank)} has no bfloat16 support; set amp=none")
    return dev_type, amp


def check_ast_options(cfg: dict, mcfg, resume: bool = False) -> int:
    """The steps the pretrained AST stays frozen; ConfigError (CheckpointError naming the path) when ast_weights /
    ast_frozen_steps cannot apply, before the model is built."""
    frozen = cfg["ast_frozen_steps"]
    if isinstance(frozen, bool) or not isinstance(frozen, int) or frozen < 0:
        raise ConfigError(f"ast_frozen_steps must be an integer >= 0, got {frozen!r}")
    if not isinstance(cfg["ast_weights"], str):
        raise ConfigError(f"ast_weights must be a path (a model.safetensors file or a snapshot folder), got {cfg['ast_weights']!r}")
    if cfg["ast_weights"] and not mcfg.ast_pretrained:
        raise ConfigError("ast_weights is set, but the model has its own small AST (model.ast_pretrained is false; "
                          "the 'paper' preset has the pretrained layout)")
    if frozen and not cfg["ast_weights"]:
        raise ConfigError("ast_frozen_steps > 0 needs ast_weights: there are no pretrained weights to keep")
    if cfg["ast_weights"] and not resume:
        from gesture_core.models.ast import find_hf_ast_file

        find_hf_ast_file(cfg["ast_weights"])  # a wrong path fails now, not after building a 200M-parameter model
    return frozen


def throughput(steps: int, seconds: float, batch_size: int, device) -> dict:
    """steps/s and samples/s over the last log interval, and the peak GPU memory so far (GiB) on CUDA."""
    rate = steps / seconds if seconds > 0 else 0.0
    out = {"steps_per_s": rate, "samples_per_s": rate * batch_size}
    if device.type == "cuda":
        out["gpu_peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------- training state I/O


def save_train_state(prefix: Path, step: int, model, ema: EMA, opt, sched, cfg: dict, extra: dict) -> None:
    """PREFIX.train.safetensors (tensors) + PREFIX.train.json (everything else); both atomic."""
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v.detach().cpu().contiguous().clone() for k, v in ema.shadow.items()})
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for name, val in st.items():
            tensors[f"opt.{pid}.{name}"] = torch.as_tensor(val).detach().cpu().contiguous().clone()
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    np_state = np.random.get_state()
    meta = {
        "step": step,
        "config": cfg,
        "opt_param_groups": osd["param_groups"],
        "opt_state_keys": {str(pid): sorted(st) for pid, st in osd["state"].items()},
        "scheduler": sched.state_dict(),
        "rng_numpy": [np_state[0], np_state[1].tolist(), *[int(x) if isinstance(x, (int, np.integer)) else float(x) for x in np_state[2:]]],
        "rng_python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "sampler_position": step * cfg["batch_size"],
        **extra,
    }
    tmp_w = prefix.with_name(prefix.name + ".train.safetensors.tmp")
    save_file(tensors, str(tmp_w))
    os.replace(tmp_w, prefix.with_name(prefix.name + ".train.safetensors"))
    _atomic_write_text(prefix.with_name(prefix.name + ".train.json"), json.dumps(meta, indent=1))


def read_latest(out: Path) -> Path:
    """The checkpoint prefix that OUT/latest.json names; ConfigError / CheckpointError naming the file otherwise."""
    from gesture_core.errors import CheckpointError

    latest = out / "latest.json"
    if not latest.is_file():
        raise ConfigError(f"--resume: {latest} not found (no checkpoint in this run folder yet)")
    try:
        name = json.loads(latest.read_text())["prefix"]
    except (OSError, ValueError, KeyError, TypeError) as e:  # ValueError: bad JSON or bytes
        raise CheckpointError(latest, f"cannot read the newest checkpoint's name ({type(e).__name__}: {e})") from None
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise CheckpointError(latest, f"'prefix' must name a checkpoint in the run folder, got {name!r}")
    for suffix in (".train.json", ".train.safetensors"):
        if not (out / (name + suffix)).is_file():
            raise CheckpointError(latest, f"names checkpoint {name!r}, but {name + suffix} is not in the run folder")
    return out / name


def load_train_state(prefix: Path, model, ema: EMA, opt, sched) -> dict:
    """Restore what save_train_state wrote; CheckpointError naming the file that is unreadable or does not fit."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from gesture_core.errors import CheckpointError

    wpath = prefix.with_name(prefix.name + ".train.safetensors")
    jpath = prefix.with_name(prefix.name + ".train.json")
    try:
        meta = json.loads(jpath.read_text())
        if not isinstance(meta, dict):
            raise ValueError(f"expected a JSON object, got {type(meta).__name__}")
    except (OSError, ValueError) as e:
        raise CheckpointError(jpath, f"cannot read training state: {e}") from None
    try:
        tensors = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(wpath, f"cannot read training state: {e}") from None
    try:
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        for k in ema.shadow:
            ema.shadow[k].copy_(tensors[f"ema.{k}"])
        state = {int(pid): {name: tensors[f"opt.{pid}.{name}"] for name in names}
                 for pid, names in meta["opt_state_keys"].items()}
        opt.load_state_dict({"state": state, "param_groups": meta["opt_param_groups"]})
        sched.load_state_dict(meta["scheduler"])
        torch.set_rng_state(tensors["rng.torch"])
        if "rng.cuda" in tensors and torch.cuda.is_available():
            torch.cuda.set_rng_state(tensors["rng.cuda"])
        n = meta["rng_numpy"]
        np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), *n[2:]))
        p = meta["rng_python"]
        random.setstate((p[0], tuple(p[1]), p[2]))
        int(meta["step"])  # train() reads it next
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as e:
        detail = " ".join(f"{type(e).__name__}: {e}".split())  # load_state_dict lists every key, over many lines
        raise CheckpointError(prefix.with_name(prefix.name + ".train.*"), "training state does not fit this run's "
                              f"model and config ({detail[:300]})") from None
    return meta


# ------------------------------------------------------------------------------ label embeddings


@torch.no_grad()
def label_embeddings(model, ds, n_per_label: int, device, seed: int = 0) -> tuple[list[str], torch.Tensor]:
    """Mean style embedding at the posterior mean per label over n style windows of its training takes (labels with
    data only)."""
    rng = np.random.default_rng([seed, 99])
    labels_all = ds.index["labels"]
    names, embs = [], []
    length = min(ds.style_max, max(ds.style_min, (ds.style_min + ds.style_max) // 2))
    for li, name in enumerate(labels_all):
        takes = [t for t in ds.index["takes"] if t["label"] == li and t["split"] == "train"]
        if not takes:
            continue
        windows = []
        for _ in range(n_per_label):
            t = takes[int(rng.integers(len(takes)))]
            n = t["end"] - t["start"]
            L = min(length, n)
            s = t["start"] + int(rng.integers(0, n - L + 1))
            windows.append(ds._norm(ds.motion[s : s + L]))
        L = min(w.shape[0] for w in windows)
        x = torch.stack([w[:L] for w in windows]).to(device)
        e, _, _ = model.encode_style(x, sample=False)
        names.append(name)
        embs.append(e.mean(0).float().cpu())
    return names, torch.stack(embs)


# ---------------------------------------------------------------------------------- pose basis


def fit_pose_basis(model, ds, max_windows: int = 1000, seed: int = 0) -> float | None:
    """Fit the DiT's pose basis and its temporal spectra (ModelConfig.latent_dim > 0) on training windows of
    the model's window length; returns the share of variance kept. A pure function of (data, seed), so every
    DDP rank fits the same basis. 1000 windows: with band_prior the lowest band has one coefficient per window
    for a covariance across 160 directions."""
    if not model.cfg.latent_dim:
        return None
    w = model.cfg.window
    per_take = [np.arange(t["start"], t["end"] - w + 1, w // 2) for t in ds.takes]
    starts = np.concatenate(per_take)
    takes = np.concatenate([np.full(len(s), i) for i, s in enumerate(per_take)])  # each window's take
    if len(starts) > max_windows:
        keep = np.sort(np.random.default_rng([seed, 7]).choice(len(starts), max_windows, replace=False))
        starts, takes = starts[keep], takes[keep]
    return model.fit_basis(torch.stack([ds._norm(ds.motion[s : s + w]) for s in starts]), torch.from_numpy(takes))


# ------------------------------------------------------------------------------------------- main


def train(cfg: dict, resume: bool = False, command: list[str] | None = None) -> dict:
    """Run (or continue) training; returns a summary dict (final losses, paths, timings)."""
    from gesture_core.checkpoint import check_sampling, save_checkpoint
    from gesture_core.models.ast import load_pretrained_ast
    from gesture_core.models.gesture_model import GestureModel
    from gesture_core.skeleton import Skeleton
    from training.dataset import (
        GestureWindows,
        StreamBatchSampler,
        check_audio_kinds,
        collate,
        load_audio_stats,
        load_stats,
    )
    from training.losses import LossWeights, ReconLoss, total_loss

    # --- distributed setup (torchrun sets RANK / WORLD_SIZE / LOCAL_RANK)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    ddp = world > 1
    dev_type, amp = check_device(cfg, local_rank)
    if dev_type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
        torch.backends.cuda.matmul.allow_tf32 = True  # float32 matmuls on tensor cores: the usual training choice
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True  # fixed window shapes: let cuDNN pick its fastest convolutions
    else:
        device = torch.device("cpu")
    if ddp and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev_type == "cuda" else "gloo")
    master = rank == 0
    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    if cfg["batch_size"] % world:
        raise ConfigError(f"batch_size {cfg['batch_size']} is not divisible by the {world} processes")

    out = Path(cfg["out"])
    if master:
        out.mkdir(parents=True, exist_ok=True)

    # --- model, diffusion, data
    mcfg = data_root_joint(build_model_config(cfg), cfg)
    check_sampling(cfg["sampling"], mcfg)  # a bad key fails now, not at the first checkpoint
    kinds = mcfg.audio_kinds
    check_audio_kinds(cfg["data"], kinds)  # a corpus without the model's inputs fails before any work
    frozen_steps = check_ast_options(cfg, mcfg, resume)
    weights = LossWeights.from_dict(cfg["loss"])
    torch.manual_seed(cfg["seed"])
    model = GestureModel(mcfg).to(device)
    if cfg["ast_weights"] and not resume:  # a resumed run has them, trained, in its state
        loaded_from = load_pretrained_ast(model.audio_encoder.freq_stream, cfg["ast_weights"])
        if master:
            print(f"pretrained AST: {loaded_from}")
    stats = load_stats(cfg["data"])
    audio_stats = load_audio_stats(cfg["data"]) if cfg["normalize_audio"] else {}
    ds_args = dict(window=int(mcfg.window), seed_frames=int(mcfg.seed_frames), style_min=cfg["style_min"],
                   style_max=cfg["style_max"], audio_context=cfg["audio_context"], stride=cfg["window_stride"] or None,
                   seed_drop=1.0 - float(mcfg.seed_prob), batch_size=cfg["batch_size"], seed=cfg["seed"], audio_kinds=kinds,
                   stats=stats, normalize_audio=cfg["normalize_audio"])
    ds = GestureWindows(cfg["data"], "train", **ds_args)
    skeleton = Skeleton.from_dict(ds.index["skeleton"])
    try:
        val_ds = GestureWindows(cfg["data"], "valid", **ds_args)
    except GestureError:
        val_ds = None
    kept = fit_pose_basis(model, ds, seed=cfg["seed"])  # before EMA / DDP copy the buffers (resume reloads it)
    if master and cfg["amp"] == "bf16" and not amp:
        print("amp = 'bf16' applies on CUDA only: this run trains in float32 on the CPU")
    if master and kept is not None:
        print(f"pose basis: {mcfg.latent_dim} directions keep {100 * kept:.2f}% of the variance")
    recon = ReconLoss(stats, skeleton, weights, root_joint=mcfg.root_joint)
    step_module = TrainStep(model, cfg["audio_context"], kinds)

    def wrap():
        """DDP over the parameters that train now (built again when the AST thaws)."""
        if not ddp:
            return step_module
        return nn.parallel.DistributedDataParallel(step_module, device_ids=[local_rank] if dev_type == "cuda" else None)

    opt = torch.optim.RAdam(model.parameters(), lr=cfg["lr"], betas=tuple(cfg["betas"]), weight_decay=cfg["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda_for(cfg))
    ema = EMA(model, cfg["ema_decay"])

    step = 0
    if resume:
        prefix = read_latest(out)
        meta = load_train_state(prefix, model, ema, opt, sched)
        step = int(meta["step"])
        if master:
            print(f"resumed from {prefix.name} at step {step}")
    frozen = step < frozen_steps
    model.audio_encoder.freq_stream.requires_grad_(not frozen)
    runner = wrap()

    # --- logging (rank 0): CSV (rows past the resumed step dropped), TensorBoard, tqdm
    writer = csv_rows = None
    csv_path = out / "log.csv"
    if master:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=step if resume else None)
        csv_rows = []
        if resume and csv_path.is_file():
            with csv_path.open() as f:
                csv_rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]

    def write_csv():
        if not csv_rows:
            return
        keys = list(dict.fromkeys(k for r in csv_rows for k in r))
        tmp = csv_path.with_name(csv_path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=keys)
            wr.writeheader()
            wr.writerows(csv_rows)
        os.replace(tmp, csv_path)

    def checkpoint(name: str, final: bool = False):
        """Generation checkpoint (EMA weights + label embeddings) + training state + config; then latest.json."""
        if not master:
            return
        ema_model = GestureModel(mcfg).to(device)
        ema.copy_to(ema_model)
        ema_model.eval()
        labels, embs = label_embeddings(ema_model, ds, cfg["label_windows"], device, cfg["seed"]) if cfg["label_windows"] > 0 else ([], None)
        info = {"command": command or sys.argv, "seed": cfg["seed"], "steps": step, "total_steps": cfg["steps"],
                "preset": cfg["model"].get("preset"), "batch_size": cfg["batch_size"], "world_size": world,
                "device": dev_type, "amp": cfg["amp"], "ast_weights": cfg["ast_weights"] or None,
                "data": str(cfg["data"]), "data_source": ds.index.get("source"), "ema_decay": cfg["ema_decay"],
                "elapsed_s": round(elapsed + time.time() - t_start, 1), "last_losses": last_logs}
        save_checkpoint(out / f"{name}.safetensors", ema_model, mcfg, stats, skeleton=skeleton, labels=labels,
                        label_embeddings=embs, audio_stats=audio_stats, training_info=info,
                        weights_dtype=cfg["checkpoint_dtype"], sampling=cfg["sampling"])
        _atomic_write_text(out / f"{name}.config.json", json.dumps(cfg, indent=1))
        save_train_state(out / name, step, model, ema, opt, sched, cfg, {"elapsed_s": info["elapsed_s"]})
        _atomic_write_text(out / "latest.json", json.dumps({"prefix": name, "step": step}))
        write_csv()
        if not final and cfg["keep_checkpoints"] > 0:
            old = sorted(out.glob("ckpt_*.config.json"))[: -cfg["keep_checkpoints"]]
            for c in old:
                stem = c.name[: -len(".config.json")]
                for suffix in (".safetensors", ".json", ".config.json", ".train.safetensors", ".train.json"):
                    (out / f"{stem}{suffix}").unlink(missing_ok=True)

    def step_loss(module, batch: dict):
        """(loss, logs) of one batch: the forward pass autocast to bfloat16 with amp, the loss in float32."""
        with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=amp):
            o = module(batch)
        o = {k: v.float() for k, v in o.items()}
        return total_loss(o["eps_hat"], o["eps"], o["x0_hat"], batch["motion"], o["abar"], 1.0 - batch["seed_mask"][..., 0],
                          recon, o["mu"], o["logvar"], step, o.get("prior_nll"))

    @torch.no_grad()
    def evaluate() -> float | None:
        if val_ds is None:
            return None
        runner.eval()
        cpu_state = torch.get_rng_state()
        torch.manual_seed(12345)
        vals = []
        for k in range(cfg["eval_batches"]):
            items = [val_ds[k * cfg["batch_size"] + i] for i in range(rank, cfg["batch_size"], world)]
            loss, _ = step_loss(step_module, to_device(collate(items), device))
            vals.append(float(loss))
        torch.set_rng_state(cpu_state)
        runner.train()
        return float(np.mean(vals))

    # --- the loop
    sampler = StreamBatchSampler(cfg["batch_size"], start_step=step, total_steps=cfg["steps"], rank=rank, world=world)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate, num_workers=cfg["num_workers"],
                                         pin_memory=dev_type == "cuda", persistent_workers=cfg["num_workers"] > 0,
                                         prefetch_factor=4 if cfg["num_workers"] > 0 else None)
    elapsed = float(meta.get("elapsed_s", 0.0)) if resume else 0.0
    t_start = time.time()
    last_logs: dict = {}
    losses: list[float] = []
    step_times: list[float] = []
    bar = None
    if master and cfg["progress"]:
        from tqdm import tqdm

        bar = tqdm(total=cfg["steps"], initial=step, desc="train", dynamic_ncols=True)
    runner.train()
    t_prev = t_log = time.time()
    step_log = step
    for batch in loader:
        if step >= cfg["steps"]:
            break
        if frozen and step >= frozen_steps:  # the pretrained AST thaws
            frozen = False
            model.audio_encoder.freq_stream.requires_grad_(True)
            del runner
            runner = wrap()
            runner.train()
            if master:
                print(f"step {step}: the pretrained AST trains from now on")
        # reseed from (seed, step, rank): the timesteps, noise and dropout of a step never depend on history
        torch.manual_seed((cfg["seed"] * 1_000_003 + step) * 64 + rank)
        batch = to_device(batch, device)
        loss, logs = step_loss(runner, batch)
        if not math.isfinite(logs["total"]):
            raise FloatingPointError(f"loss became {logs['total']} at step {step}: {logs}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg["grad_clip"]) if cfg["grad_clip"] > 0 else None
        opt.step()
        sched.step()
        ema.update(model)
        step += 1
        now = time.time()
        step_times.append(now - t_prev)
        t_prev = now
        losses.append(logs["total"])
        logs["lr"] = opt.param_groups[0]["lr"]
        if gnorm is not None:
            logs["grad_norm"] = float(gnorm)
        last_logs = logs
        if master:
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{logs['total']:.4f}", noise=f"{logs['noise']:.4f}")
            if step % cfg["log_every"] == 0 or step == cfg["steps"]:
                speed = throughput(step - step_log, now - t_log, cfg["batch_size"], device)
                step_log, t_log = step, now
                for k, v in {**logs, **speed}.items():
                    writer.add_scalar(f"train/{k}", v, step)
                csv_rows.append({"step": step, "time_s": round(elapsed + now - t_start, 2),
                                 "step_s": round(step_times[-1], 4), **{k: f"{v:.6g}" for k, v in logs.items()},
                                 **{k: f"{v:.4g}" for k, v in speed.items()}})
                line = (f"step {step}/{cfg['steps']}: loss {logs['total']:.4f}, {speed['steps_per_s']:.2f} steps/s, "
                        f"{speed['samples_per_s']:.1f} samples/s")
                if "gpu_peak_gib" in speed:
                    line += f", peak GPU memory {speed['gpu_peak_gib']:.2f} GiB"
                (bar.write if bar is not None else print)(line)
        if cfg["eval_every"] and step % cfg["eval_every"] == 0:
            vl = evaluate()
            if master and vl is not None:
                writer.add_scalar("valid/total", vl, step)
                csv_rows.append({"step": step, "valid_total": f"{vl:.6g}"})
        out_of_time = bool(cfg["max_minutes"] and (elapsed + now - t_start) > 60 * cfg["max_minutes"])
        out_of_time = out_of_time or bool(cfg["stop_after"] and step >= cfg["stop_after"])
        if ddp:
            flag = torch.tensor([1.0 if out_of_time else 0.0], device=device)
            dist.all_reduce(flag)
            out_of_time = bool(flag.item() > 0)
        if step % cfg["ckpt_every"] == 0 and step < cfg["steps"] and not out_of_time:
            checkpoint(f"ckpt_{step:07d}")
        if out_of_time:
            if master:
                print(f"stopping at step {step} (max_minutes={cfg['max_minutes']}, stop_after={cfg['stop_after']})")
            break
    if bar is not None:
        bar.close()
    checkpoint(f"ckpt_{step:07d}", final=False)
    if master:
        import shutil

        for suffix in (".safetensors", ".json"):
            shutil.copyfile(out / f"ckpt_{step:07d}{suffix}", out / f"final{suffix}.tmp")
            os.replace(out / f"final{suffix}.tmp", out / f"final{suffix}")
        writer.flush()
        writer.close()
    if ddp:
        dist.barrier()
    timed = step_times[1:] or step_times
    return {"step": step, "losses": losses, "final": str(out / "final.safetensors"),
            "step_time_s": float(np.median(timed)) if timed else None,
            "param_sums": [float(p.detach().double().sum()) for p in model.parameters()]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="JSON config (see training/configs/)")
    ap.add_argument("--resume", action="store_true", help="continue from the newest checkpoint of the run folder")
    ap.add_argument("overrides", nargs="*", help="key=value (dotted for sections: loss.kl=0.01, model.depth=2)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        summary = train(cfg, resume=args.resume, command=[sys.executable, "-m", "training.train", *(argv or sys.argv[1:])])
    except GestureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        st = summary["step_time_s"]
        print(f"done: {summary['step']} steps, final loss {summary['losses'][-1] if summary['losses'] else float('nan'):.4f}, "
              f"median step {st:.3f} s, checkpoint {summary['final']}" if st else f"done: {summary['step']} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
