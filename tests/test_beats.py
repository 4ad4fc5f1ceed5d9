"""Beat events (ModelConfig.beat_events): channels, drawing, the head's training, and the denoiser following them."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gesture_core.diffusion import GaussianDiffusion
from gesture_core.errors import ConfigError
from gesture_core.models import GestureModel, ModelConfig
from gesture_core.models.beats import (
    BEAT_CHANNELS,
    BEAT_WIDTHS,
    BeatHead,
    beat_channels,
    onset_features,
    sample_beats,
)


def test_beat_channels_are_bumps_at_the_events():
    ev = torch.zeros(1, 80)
    ev[0, [20, 60, 63]] = 1.0
    ch = beat_channels(ev)
    assert ch.shape == (1, 80, BEAT_CHANNELS)
    for k, sd in enumerate(BEAT_WIDTHS):
        assert ch[0, 20, k] == pytest.approx(1.0)
        assert ch[0, 20 + round(sd), k] == pytest.approx(float(torch.exp(torch.tensor(-0.5 * (round(sd) / sd) ** 2))), abs=1e-5)
        assert ch[0, 40, k] < 1e-3  # far from every event
    assert ch.max() <= 1.0  # two events 3 frames apart read as one strong one, not a double bump


def test_sample_beats_gives_one_event_per_confident_peak_and_weak_peaks_by_their_mass():
    p = torch.zeros(1, 200)
    p[0, 48:53] = torch.tensor([0.1, 0.2, 0.4, 0.2, 0.1])  # confident (mass 1), spread over 5 frames
    p[0, 150] = 0.3  # weak
    p[0, 100:103] = 0.05  # a flat top: must not give 3 neighbouring events
    hits_weak, hits_flat = 0, 0
    for s in range(400):
        ev = sample_beats(p, torch.Generator().manual_seed(s))
        assert ev[0, 50] == 1 and ev[0, 40:60].sum() == 1  # always, at its most likely frame, once
        assert ev[0, 100:103].sum() <= 1
        hits_weak += int(ev[0, 150])
        hits_flat += int(ev[0, 100:103].sum())
        assert ev.sum() == ev[0, 50] + ev[0, 150] + ev[0, 100:103].sum()  # nowhere else
    assert 0.23 < hits_weak / 400 < 0.37  # mass 0.3
    assert 0.09 < hits_flat / 400 < 0.21  # mass 0.15
    assert sample_beats(torch.zeros(2, 50)).sum() == 0
    a = sample_beats(torch.full((1, 300), 0.02), torch.Generator().manual_seed(1))
    assert torch.equal(a, sample_beats(torch.full((1, 300), 0.02), torch.Generator().manual_seed(1)))  # seeded


def _clicks(n, w, g, rate=0.03):
    """(n, w) 0/1 clicks at least 12 frames apart."""
    raw = (torch.rand(n, w, generator=g) < rate).float()
    keep = torch.zeros_like(raw)
    last = torch.full((n,), -100)
    for f in range(w):
        ok = (raw[:, f] > 0) & (f - last >= 12)
        keep[ok, f] = 1.0
        last = torch.where(ok, torch.full_like(last, f), last)
    return keep


def test_onset_features_mark_where_the_sound_rises():
    mel = torch.zeros(1, 40, 80)
    mel[0, 20:, :] = 2.0  # a loud sound starts at frame 20
    f = onset_features(mel)
    assert f.shape == (1, 40, 3)
    assert f[0, 19, 0] == 0 and f[0, 25, 0] == 2.0  # loudness
    assert f[0, 20, 1] == 2.0 and f[0, 20, 2] == 2.0  # change and flux at the onset
    assert f[0, [10, 30], 1:].abs().sum() == 0  # nothing changes elsewhere
    quiet = onset_features(mel.flip(1))  # the sound ending: loudness falls, no flux
    assert quiet[0, 20, 1] == -2.0 and quiet[0, 20, 2] == 0


def test_beat_head_learns_when_strokes_end_from_the_speech():
    """Trained by cross-entropy on stroke ends that fall 3 frames before each onset of a syllable-like sound
    (and on nothing else), the events drawn from the head's probabilities on new clips are those stroke ends."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    n, w = 256, 96
    onsets = _clicks(n, w, g)
    env = F.conv1d(onsets[:, None], torch.ones(1, 1, 8), padding=7)[:, 0, :w]  # 8-frame sounds from each onset
    mel = env[..., None] * (1 + 0.2 * torch.rand(n, w, 80, generator=g)) + 0.1 * torch.randn(n, w, 80, generator=g)
    beats = torch.roll(onsets, -3, dims=1)
    beats[:, -3:] = 0
    head = BeatHead()
    x = onset_features(mel)
    with torch.no_grad():
        p0 = torch.sigmoid(head(x)).mean()
    assert p0 == pytest.approx(1 / 60, rel=0.3)  # starts at the typical rate
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(400):
        idx = torch.randint(0, 200, (32,), generator=g)
        loss = F.binary_cross_entropy_with_logits(head(x[idx]), beats[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        ev = sample_beats(torch.sigmoid(head(x[200:])), torch.Generator().manual_seed(0))
    truth = beats[200:]
    near = F.max_pool1d(truth[:, None], 3, stride=1, padding=1)[:, 0]  # within +-1 frame
    precision = float((ev * near).sum() / ev.sum())
    recall = float((F.max_pool1d(ev[:, None], 3, stride=1, padding=1)[:, 0] * truth).sum() / truth.sum())
    assert precision > 0.9 and recall > 0.9, (precision, recall)


def test_beat_head_draws_each_style_at_its_own_rate():
    """Two styles over the same kind of speech, one stroking at every onset and one at every third: given each
    style's embedding, the head's expected number of events per clip follows that style's rate."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    n, w, d_style = 256, 96, 4
    onsets = _clicks(n, w, g)
    env = F.conv1d(onsets[:, None], torch.ones(1, 1, 8), padding=7)[:, 0, :w]
    mel = env[..., None] + 0.1 * torch.randn(n, w, 80, generator=g)
    lively = torch.arange(n) % 2 == 0
    keep = lively[:, None] | (torch.cumsum(onsets, 1) % 3 == 1)  # the quiet style keeps every third onset
    beats = onsets * keep
    style = torch.where(lively[:, None], torch.tensor([1.0, 0, 0, 0]), torch.tensor([0, 1.0, 0, 0]))
    style = style + 0.05 * torch.randn(n, d_style, generator=g)
    head = BeatHead(d_style=d_style)
    x = onset_features(mel)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(400):
        idx = torch.randint(0, 200, (32,), generator=g)
        loss = F.binary_cross_entropy_with_logits(head(x[idx], style[idx]), beats[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = torch.sigmoid(head(x[200:], style[200:]))
        swapped = torch.sigmoid(head(x[200:], style[200:].roll(1, dims=0)))  # each clip in the other style
    held = slice(200, None)
    for rows in (lively[held], ~lively[held]):
        expected, true = float(p[rows].sum(1).mean()), float(beats[held][rows].sum(1).mean())
        assert expected == pytest.approx(true, rel=0.25), (expected, true)
    ratio = float(p[lively[held]].sum() / swapped[lively[held]].sum())
    assert ratio > 2.0, ratio  # the same speech, read in the quiet style, gives fewer strokes
    with pytest.raises(ValueError, match="style"):
        head(x[:2])
    with pytest.raises(ValueError, match="style"):
        BeatHead()(x[:2], style[:2])


def test_beat_events_config_batches_and_old_checkpoints():
    cfg = ModelConfig.preset("tiny", beat_events=True)
    assert cfg.c_dim == ModelConfig.preset("tiny").c_dim + BEAT_CHANNELS and cfg.base_c_dim == cfg.c_dim - BEAT_CHANNELS
    assert ModelConfig.from_checkpoint_dict({k: v for k, v in cfg.to_dict().items() if k != "beat_events"}).beat_events is False
    torch.manual_seed(0)
    m = GestureModel(cfg)
    g = torch.Generator().manual_seed(0)
    b, w = 2, cfg.window
    batch = {"x0": torch.randn(b, w, cfg.pose_dim, generator=g), "style": torch.randn(b, 40, cfg.pose_dim, generator=g),
             "audio": {"mel": torch.randn(b, w, 80, generator=g), "energy": torch.randn(b, w, 1, generator=g)}}
    with pytest.raises(ConfigError, match="beats"):
        m.forward_train(batch)
    beats = torch.zeros(b, w)
    beats[:, 10] = 1
    batch["t"], batch["noise"] = torch.tensor([100, 800]), torch.randn(b, w, cfg.pose_dim, generator=g)
    torch.manual_seed(1)
    out = m.forward_train({**batch, "beats": beats, "style_drop": torch.tensor([True, False])})
    assert out["beat_logits"].shape == (b, w) and torch.equal(out["beats"], beats)
    torch.manual_seed(1)  # with t and noise given, the style sample is forward_train's first draw
    e = m.encode_style(batch["style"])[0]
    # from the speech and the style example's embedding, even where the DiT's style was dropped
    assert torch.equal(out["beat_logits"], m.beat_logits(batch["audio"], e))
    head_grads = torch.autograd.grad(out["beat_logits"].sum(), list(m.parameters()), allow_unused=True)
    used = {name for (name, _), gr in zip(m.named_parameters(), head_grads) if gr is not None}
    assert used and all(name.startswith("beat_head.") for name in used)  # it cannot shape the rest
    assert out["c"].shape == (b, w, cfg.c_dim) and torch.equal(out["c"][..., cfg.base_c_dim :], beat_channels(beats))
    # the style the prior reads is the style embedding, not the beat channels behind it
    assert torch.equal(m.style_of(out["c"]), out["c"][..., cfg.d_cond : cfg.d_cond + cfg.d_style].mean(1))


def test_the_denoiser_draws_its_strokes_at_the_events_it_is_given():
    """Trained on motion whose one moving direction strokes at its beats, the model sampled from noise with new
    events strokes at those events (and not at others): the timing comes from the beat channels."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = ModelConfig.preset("tiny", beat_events=True, beta_end=0.02, dropout=0.0, style_dropout=0.0, seed_prob=0.0)
    m = GestureModel(cfg)
    n, w = 512, cfg.window
    beats = _clicks(n, w, g, rate=0.05)
    stroke = torch.exp(-0.5 * ((torch.arange(13.0) - 6) / 2.0) ** 2).view(1, 1, -1)
    bump = F.conv1d(beats[:, None], stroke, padding=6)[:, 0]  # (n, w) a stroke around each beat
    direction = torch.randn(cfg.pose_dim, generator=g)
    direction = direction / direction.norm()
    x0 = 3.0 * bump[..., None] * direction + 0.05 * torch.randn(n, w, cfg.pose_dim, generator=g)
    audio = {"mel": torch.zeros(n, w, 80), "energy": torch.zeros(n, w, 1), "raw": torch.zeros(n, w, 267)}
    style = torch.zeros(n, 16, cfg.pose_dim)
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    for _ in range(250):
        idx = torch.randint(0, 448, (32,), generator=g)
        out = m.forward_train({"x0": x0[idx], "style": style[idx], "beats": beats[idx],
                               "audio": {k: v[idx] for k, v in audio.items()}})
        loss = F.mse_loss(out["x0_hat"], out["x0"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    diffusion = GaussianDiffusion(cfg.diffusion_steps, cfg.beta_start, cfg.beta_end, cfg.schedule)
    test = slice(448, 464)
    with torch.no_grad():
        a = m.encode_audio({k: v[test] for k, v in audio.items()})
        c = m.condition(a, m.encode_style(style[test], sample=False)[0])
        c = m.with_beats(c, beat_channels(beats[test]))
        x = diffusion.sample(m.make_model_fn(c), (16, w, cfg.pose_dim), sampler="ddim", steps=20,
                             generator=torch.Generator().manual_seed(3))
    drawn = x @ direction
    r_own = torch.corrcoef(torch.stack([drawn.flatten(), bump[test].flatten()]))[0, 1]
    r_other = torch.corrcoef(torch.stack([drawn.flatten(), bump[464:480].flatten()]))[0, 1]
    assert r_own > 0.7 and abs(r_other) < 0.2, (r_own, r_other)
