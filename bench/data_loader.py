"""Training data throughput: samples/s the data loader makes for a config's windows, with 0..N workers.

Run: .venv/bin/python bench/data_loader.py [--config training/configs/paper_gpu.json] [--workers 0 1 2]

A GPU step must never wait for data, so the loader's samples/s (per worker) is set beside what a GPU consumes
(batch_size x steps/s from the training log). The corpus is made here: random features of the prepared layout
(index.json, motion.npy, audio features, wave.npy) for 10 takes of 60 s, so the timing covers the real work of an
item (window cut, normalisation, the pretrained AST's fbank from the waveform) without a dataset on disk.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def make_corpus(root: Path, takes: int = 10, seconds: float = 60.0) -> None:
    """A prepared corpus of random values in the layout training.prepare_zeggs writes."""
    from gesture_core.features import FeatureStats
    from gesture_core.skeleton import zeggs
    from training.prepare_zeggs import CORPUS_KINDS

    rng = np.random.default_rng(0)
    n, samples = int(seconds * 60), int(seconds * 16000)
    dims = {"mel": 80, "energy": 1, "raw": 267}
    index_takes = [{"name": f"{i:03d}_Neutral_0", "style": "Neutral", "label": 0, "split": "train", "mirrored": False,
                    "start": i * n, "end": (i + 1) * n, "audio_start": i * n, "audio_end": (i + 1) * n,
                    "wave_start": i * samples, "wave_end": (i + 1) * samples} for i in range(takes)]  # fmt: skip
    np.save(root / "motion.npy", rng.standard_normal((takes * n, 1131), dtype=np.float32))
    for k, d in dims.items():
        np.save(root / f"{k}.npy", rng.standard_normal((takes * n, d), dtype=np.float32))
    np.save(root / "wave.npy", 0.1 * rng.standard_normal(takes * samples, dtype=np.float32))
    stats = FeatureStats(np.zeros(1131, np.float32), np.ones(1131, np.float32))
    np.savez(root / "stats.npz", **stats.to_arrays())
    np.savez(root / "audio_stats.npz", **{f"{k}.{s}": np.full(d, float(s == "std"), np.float32)
                                          for k, d in dims.items() for s in ("mean", "std")})  # fmt: skip
    index = {"format_version": 2, "fps": 60, "labels": ["Neutral"], "skeleton": zeggs().to_dict(), "root_joint": "Hips",
             "audio_kinds": list(CORPUS_KINDS), "takes": index_takes}  # fmt: skip
    (root / "index.json").write_text(json.dumps(index))


def samples_per_second(cfg: dict, workers: int, batches: int) -> float:
    import torch

    from training.dataset import GestureWindows, StreamBatchSampler, collate
    from training.train import build_model_config

    mcfg = build_model_config(cfg)
    ds = GestureWindows(cfg["data"], "train", window=mcfg.window, seed_frames=mcfg.seed_frames, style_min=cfg["style_min"],
                        style_max=cfg["style_max"], audio_context=cfg["audio_context"], batch_size=cfg["batch_size"],
                        audio_kinds=mcfg.audio_kinds)  # fmt: skip
    sampler = StreamBatchSampler(cfg["batch_size"], total_steps=batches + 2)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=collate, num_workers=workers,
                                         prefetch_factor=4 if workers else None)  # fmt: skip
    it = iter(loader)
    next(it), next(it)  # workers started, first batches out
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * cfg["batch_size"] / (time.perf_counter() - t0)


def main() -> int:
    import torch

    from training.train import build_model_config, load_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(REPO / "training" / "configs" / "paper_gpu.json"))
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--batches", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        make_corpus(Path(tmp))
        cfg = load_config(args.config, [f"data={json.dumps(tmp)}"])
        kinds = build_model_config(cfg).audio_kinds
        print(f"{Path(args.config).name}: batch {cfg['batch_size']}, style windows {cfg['style_min']}-{cfg['style_max']} "
              f"frames, audio inputs {', '.join(kinds)}")
        print(f"{'workers':>7} {'samples/s':>10} {'batches/s':>10}")
        base = None
        for w in args.workers:
            rate = samples_per_second(cfg, w, args.batches)
            base = base or rate
            print(f"{w:>7} {rate:>10.1f} {rate / cfg['batch_size']:>10.2f}   ({rate / base:.2f}x the main process alone)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
