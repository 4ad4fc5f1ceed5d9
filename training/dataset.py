"""Training windows over a prepared corpus (``training.prepare_zeggs``), memory-mapped.

Sampling is a pure function of (seed, stream position p): position p of the endless sample stream
maps to window ``perm_e[p % n]`` of epoch ``e = p // n`` (a seeded permutation per epoch) and every
random choice for that item (start jitter, seed drop, style window) comes from
``default_rng([seed, p])``. So a resumed run only needs the step to reproduce the exact batches,
and DDP ranks take disjoint slices of the same global batch.

An item (``GestureWindows[p]``) is a dict of float32 tensors:

- ``motion``    (W, D) normalised pose features of the target window. The first ``seed_frames``
  frames are the seed (the previous frames the model continues from), ``seed_mask`` (W, 1) is 1
  on them (0 everywhere when the seed is dropped, so the model also learns to start cold).
- ``mel`` / ``energy`` / ``raw`` (W + 2C, dim) audio features of the window plus C
  (``audio_context``) frames each side, silence past the ends of the take (as generation pads a
  clip), normalised with the corpus' audio stats (``normalize_audio``); ``fbank``
  (fbank_length(W + 2C), 128) the pretrained AST's input for the same frames, cut from the take's
  waveform by ``gesture_core.audio.fbank_window`` exactly as generation cuts it.
- ``style``     (L, D) normalised features of a window from the same take, L random in
  [style_min, style_max] (paper Sec. 4.2), the same L for every item of one global batch (drawn
  from the batch number) so batches stack without padding; a take shorter than L gives its whole
  length and ``collate`` crops the batch to its shortest style window (documented simplification
  instead of padding + mask, since the style encoder takes no mask).
- ``label`` (int64) style label index, ``take`` (int64) take index, ``start`` (int64) first frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from gesture_core import audio as gaudio
from gesture_core.errors import DatasetError

AUDIO_KINDS = ("mel", "energy", "raw")


def check_audio_kinds(root, kinds) -> None:
    """DatasetError naming the missing file when the corpus cannot feed every audio input a model reads
    (``ModelConfig.audio_kinds``); corpora listing no ``audio_kinds`` were prepared with AUDIO_KINDS only."""
    root = Path(root)
    have = load_index(root).get("audio_kinds", AUDIO_KINDS)
    for kind in kinds:
        path = root / ("wave.npy" if kind == "fbank" else f"{kind}.npy")
        if kind not in have or not path.is_file():
            raise DatasetError(path, f"the model reads the audio input {kind!r}, which this corpus was prepared without "
                               "(prepare it again with python -m training.prepare_zeggs)")


def load_index(root) -> dict:
    path = Path(root) / "index.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(path, "not a prepared corpus (run python -m training.prepare_zeggs first)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(path, f"unreadable index: {e}") from None


def load_stats(root):
    """FeatureStats of a prepared corpus (training split incl. mirrored takes)."""
    from gesture_core.features import FeatureStats

    with np.load(Path(root) / "stats.npz", allow_pickle=False) as z:
        return FeatureStats.from_arrays({k: z[k] for k in z.files})


def load_audio_stats(root) -> dict:
    """{kind: FeatureStats} of the audio features of a prepared corpus."""
    from gesture_core.features import FeatureStats

    with np.load(Path(root) / "audio_stats.npz", allow_pickle=False) as z:
        kinds = sorted({k.rsplit(".", 1)[0] for k in z.files})
        return {k: FeatureStats(z[f"{k}.mean"], z[f"{k}.std"]) for k in kinds}


class GestureWindows(Dataset):
    """Windows of one split of a prepared corpus; see the module docstring for the item layout."""

    def __init__(self, root, split: str = "train", window: int = 120, seed_frames: int = 10,
                 style_min: int = 256, style_max: int = 512, audio_context: int = 0, stride: int | None = None,
                 seed_drop: float = 0.1, batch_size: int = 32, seed: int = 0, audio_kinds=AUDIO_KINDS, stats=None,
                 normalize_audio: bool = True):
        self.root = Path(root)
        self.index = load_index(self.root)
        self.stats = stats if stats is not None else load_stats(self.root)
        self.window, self.seed_frames = int(window), int(seed_frames)
        self.style_min, self.style_max = int(style_min), int(style_max)
        self.audio_context, self.seed_drop = int(audio_context), float(seed_drop)
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.audio_kinds = tuple(audio_kinds)
        if not 0 <= self.seed_frames < self.window:
            raise ValueError(f"seed_frames must be in [0, window), got {seed_frames} for window {window}")
        if not 1 <= self.style_min <= self.style_max:
            raise ValueError(f"need 1 <= style_min <= style_max, got {style_min}, {style_max}")
        self.stride = int(stride) if stride else max(1, self.window // 4)
        self.motion = np.load(self.root / "motion.npy", mmap_mode="r")
        check_audio_kinds(self.root, self.audio_kinds)
        self.audio = {k: np.load(self.root / f"{k}.npy", mmap_mode="r") for k in self.audio_kinds if k != "fbank"}
        self.wave = np.load(self.root / "wave.npy", mmap_mode="r") if "fbank" in self.audio_kinds else None
        self.audio_stats = load_audio_stats(self.root) if normalize_audio else {}
        self._silence = {k: gaudio.silence(k, a.shape[1]) for k, a in self.audio.items()}
        self.mean = np.asarray(self.stats.mean, dtype=np.float32)
        self.std = np.asarray(self.stats.std, dtype=np.float32)
        self.takes = [t for t in self.index["takes"] if t["split"] == split and t["end"] - t["start"] >= self.window]
        if not self.takes:
            raise DatasetError(self.root / "index.json", f"no {split} take is at least {window} frames long")
        # (take number, first start) of every window slot; a slot's start is jittered within the stride
        slots = []
        for ti, t in enumerate(self.takes):
            last = t["end"] - self.window
            for s in range(t["start"], last + 1, self.stride):
                slots.append((ti, s, min(self.stride, last - s + 1)))
        self.slots = np.array(slots, dtype=np.int64)
        self._perm_cache: dict[int, np.ndarray] = {}

    @property
    def n_slots(self) -> int:
        return len(self.slots)

    def __len__(self) -> int:
        return len(self.slots)

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perm_cache:
            if len(self._perm_cache) > 4:
                self._perm_cache.clear()
            self._perm_cache[epoch] = np.random.default_rng([self.seed, 1, epoch]).permutation(len(self.slots))
        return self._perm_cache[epoch]

    def _norm(self, x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(((np.asarray(x, dtype=np.float32) - self.mean) / self.std).astype(np.float32))

    def style_length(self, p: int) -> int:
        """Style window length shared by the global batch that stream position p belongs to."""
        rng = np.random.default_rng([self.seed, 2, p // self.batch_size])
        return int(rng.integers(self.style_min, self.style_max + 1))

    def __getitem__(self, p: int) -> dict:
        p = int(p)
        n = len(self.slots)
        ti, s0, span = self.slots[self._perm(p // n)[p % n]]
        take = self.takes[ti]
        rng = np.random.default_rng([self.seed, 3, p])
        s = int(s0 + rng.integers(0, span))
        w = self.window
        item = {"motion": self._norm(self.motion[s : s + w])}
        mask = torch.zeros(w, 1)
        if self.seed_frames and rng.random() >= self.seed_drop:
            mask[: self.seed_frames] = 1.0
        item["seed_mask"] = mask
        # audio rows of this take line up with its motion rows frame for frame
        a0 = take["audio_start"] + (s - take["start"])
        c = self.audio_context
        lo, hi = max(a0 - c, take["audio_start"]), min(a0 + w + c, take["audio_end"])
        for k, arr in self.audio.items():
            win = np.broadcast_to(self._silence[k], (w + 2 * c, arr.shape[1])).copy()
            win[lo - (a0 - c) : hi - (a0 - c)] = arr[lo:hi]
            st = self.audio_stats.get(k)
            if st is not None:
                win = (win - np.asarray(st.mean, np.float32)) / np.asarray(st.std, np.float32)
            item[k] = torch.from_numpy(np.ascontiguousarray(win, dtype=np.float32))
        if self.wave is not None:
            f0 = s - take["start"]
            wave = self.wave[take["wave_start"] : take["wave_end"]]
            item["fbank"] = torch.from_numpy(gaudio.fbank_window(wave, f0 - c, f0 + w + c))
        n_take = take["end"] - take["start"]
        length = min(self.style_length(p), n_take)
        st = take["start"] + int(rng.integers(0, n_take - length + 1))
        item["style"] = self._norm(self.motion[st : st + length])
        item["label"] = torch.tensor(take["label"], dtype=torch.int64)
        item["take"] = torch.tensor(ti, dtype=torch.int64)
        item["start"] = torch.tensor(s, dtype=torch.int64)
        return item


def collate(items: list[dict]) -> dict:
    """Stack items; style windows are cropped to the batch's shortest one (normally all equal)."""
    length = min(it["style"].shape[0] for it in items)
    out = {}
    for k in items[0]:
        if k == "style":
            out[k] = torch.stack([it[k][:length] for it in items])
        else:
            out[k] = torch.stack([it[k] for it in items])
    return out


class StreamBatchSampler(Sampler):
    """Yields this rank's share of global batch k = start_step, start_step+1, ... as stream positions.

    Global batch k covers positions [k*B, (k+1)*B); rank r of R takes every R-th of them, so the
    union over ranks is the same batch whatever the world size, and resuming only needs k.
    """

    def __init__(self, global_batch: int, start_step: int = 0, total_steps: int | None = None, rank: int = 0, world: int = 1):
        if global_batch % world:
            raise ValueError(f"batch size {global_batch} is not divisible by the world size {world}")
        self.b, self.start, self.total, self.rank, self.world = global_batch, start_step, total_steps, rank, world

    def __iter__(self):
        k = self.start
        while self.total is None or k < self.total:
            base = k * self.b
            yield [base + i for i in range(self.rank, self.b, self.world)]
            k += 1

    def __len__(self):
        return max(0, (self.total or 0) - self.start)
