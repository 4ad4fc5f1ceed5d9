"""training.dataset windows over a prepared fake corpus."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_prepare import make_fake_dataset


@pytest.fixture(scope="module")
def prepared_dir(tmp_path_factory):
    from training.prepare_zeggs import prepare

    src = make_fake_dataset(tmp_path_factory.mktemp("zeggs_src_ds"))
    out = tmp_path_factory.mktemp("prep_ds") / "prepared"
    prepare(src, out, log=lambda *a: None)
    return out


def _ds(root, **kw):
    from training.dataset import GestureWindows

    args = dict(window=64, seed_frames=8, style_min=40, style_max=90, audio_context=30, batch_size=4, seed=3)
    args.update(kw)
    return GestureWindows(root, "train", **args)


def test_window_shapes(prepared_dir):
    ds = _ds(prepared_dir)
    it = ds[0]
    assert it["motion"].shape == (64, 1131) and it["motion"].dtype == torch.float32
    assert it["seed_mask"].shape == (64, 1)
    assert it["mel"].shape == (64 + 60, 80) and it["energy"].shape == (124, 1) and it["raw"].shape == (124, 267)
    assert 40 <= it["style"].shape[0] <= 90 and it["style"].shape[1] == 1131
    assert it["label"].dtype == torch.int64
    for v in it.values():
        assert torch.isfinite(v).all()


def test_motion_is_normalised_take_window(prepared_dir):
    ds = _ds(prepared_dir)
    raw = np.load(prepared_dir / "motion.npy", mmap_mode="r")
    it = ds[5]
    s = int(it["start"])
    take = ds.takes[int(it["take"])]
    assert take["start"] <= s and s + 64 <= take["end"]
    np.testing.assert_allclose(it["motion"].numpy(), (raw[s : s + 64] - ds.mean) / ds.std, rtol=1e-5, atol=1e-5)
    assert take["label"] == int(it["label"]) and take["split"] == "train"


def test_style_window_from_same_take(prepared_dir):
    ds = _ds(prepared_dir)
    raw = np.load(prepared_dir / "motion.npy", mmap_mode="r")
    norm = (raw - ds.mean) / ds.std
    for p in range(12):
        it = ds[p]
        take = ds.takes[int(it["take"])]
        st = it["style"].numpy()
        seg = norm[take["start"] : take["end"]]
        # locate the style window inside its take
        d = np.abs(seg[: len(seg) - len(st) + 1, None, :8] - st[None, :1, :8]).sum((1, 2))
        k = int(np.argmin(d))
        np.testing.assert_allclose(seg[k : k + len(st)], st, atol=1e-4)


def test_deterministic_and_seeded(prepared_dir):
    a, b, c = _ds(prepared_dir), _ds(prepared_dir), _ds(prepared_dir, seed=4)
    for p in (0, 7, len(a) + 3):
        x, y = a[p], b[p]
        for k in x:
            assert torch.equal(x[k], y[k]), k
    assert any(not torch.equal(a[p]["motion"], c[p]["motion"]) for p in range(6))


def test_collate_and_batch_style_length(prepared_dir):
    from training.dataset import StreamBatchSampler, collate

    ds = _ds(prepared_dir)
    sampler = StreamBatchSampler(4, start_step=2, total_steps=4)
    batches = list(sampler)
    assert batches == [[8, 9, 10, 11], [12, 13, 14, 15]]
    batch = collate([ds[p] for p in batches[0]])
    assert batch["motion"].shape == (4, 64, 1131) and batch["style"].shape[0] == 4
    assert batch["label"].shape == (4,)
    # one style length per global batch; ranks split the batch disjointly
    r0 = StreamBatchSampler(4, 0, 1, rank=0, world=2)
    r1 = StreamBatchSampler(4, 0, 1, rank=1, world=2)
    assert sorted(next(iter(r0)) + next(iter(r1))) == [0, 1, 2, 3]
    assert len({ds[p]["style"].shape[0] for p in range(4)}) == 1


def test_seed_mask_and_audio_padding(prepared_dir):
    ds = _ds(prepared_dir, seed_drop=0.0, stride=1)
    it = ds[0]
    assert it["seed_mask"][:8].eq(1).all() and it["seed_mask"][8:].eq(0).all()
    # a window at the very start of a take has 30 frames of (normalised) silence before it
    p = next(p for p in range(len(ds)) if int(ds[p]["start"]) == ds.takes[int(ds[p]["take"])]["start"])
    mel = ds[p]["mel"]
    assert torch.allclose(mel[0], mel[29]) and not torch.allclose(mel[29], mel[30])
    dropped = _ds(prepared_dir, seed_drop=1.0)[0]
    assert dropped["seed_mask"].eq(0).all()


def test_too_short_split_is_an_error(prepared_dir):
    from gesture_core.errors import DatasetError

    with pytest.raises(DatasetError, match="at least 100000 frames"):
        _ds(prepared_dir, window=100000)


def test_fbank_windows_are_what_generation_feeds_the_ast(prepared_dir):
    """A model with the pretrained AST reads 'fbank': the dataset cuts it from the take's stored waveform for the
    window and its context exactly as generation cuts it from the take's audio file (silence past the take's start)."""
    from gesture_core.generate import _AudioSource
    from training.prepare_zeggs import find_layout

    ds = _ds(prepared_dir, audio_kinds=("energy", "mel", "fbank"))
    _, clean = find_layout(ds.index["source"])
    checked = 0
    for p in range(0, 40, 3):
        it = ds[p]
        take = ds.takes[int(it["take"])]
        f0 = int(it["start"]) - take["start"]
        if f0 + 64 + 30 > take["end"] - take["start"]:
            continue  # the file holds a few samples past the take's last frame, the corpus cuts them
        src = _AudioSource(clean / take["source_wav"], ("fbank",))
        want = src.window(f0 - 30, f0 + 64 + 30)["fbank"]
        assert it["fbank"].shape == want.shape == (207, 128)
        np.testing.assert_allclose(it["fbank"].numpy(), want, atol=1e-5)
        checked += 1
    assert checked >= 5
    assert "fbank" not in _ds(prepared_dir)[0]  # read only by models that need it


def test_evaluation_clips_carry_their_waveform_for_the_fbank(prepared_dir):
    """training.evaluate hands generation AudioFeatures of a segment; with the corpus' waveform beside them a
    pretrained-AST model gets the fbank of exactly that segment of the take's audio."""
    import json

    from gesture_core.audio import fbank_window, load_audio
    from gesture_core.generate import _AudioSource
    from training.evaluate import Corpus
    from training.prepare_zeggs import find_layout

    index = json.loads((prepared_dir / "index.json").read_text())
    corpus = Corpus(prepared_dir, index)
    take = next(t for t in index["takes"] if not t["mirrored"])
    feats = corpus.audio_of(take, 30, 150)
    assert feats.n_frames == 120 and len(feats.wave) == 120 * 16000 // 60
    _, clean = find_layout(index["source"])
    whole = load_audio(clean / take["source_wav"])
    got = _AudioSource(feats, ("mel", "fbank")).window(-10, 130)["fbank"]
    want = fbank_window(whole[30 * 16000 // 60 : 150 * 16000 // 60], -10, 130)  # the segment alone, silence around
    np.testing.assert_allclose(got, want, atol=1e-6)
