"""Model components: shapes, gradient flow to every parameter, adaLN-Zero identity, config, presets."""

from __future__ import annotations

import pytest
import torch

from gesture_core.errors import ConfigError
from gesture_core.models import (
    AudioSpectrogramTransformer,
    GestureModel,
    ModelConfig,
    TimeDomainStream,
    kl_divergence,
)
from gesture_core.models.dit import DiTBlock
from gesture_core.models.layers import blocked
from gesture_core.models.style_encoder import StyleEncoder


def _audio(b, t, fbank_frames=None, g=None):
    d = {"mel": torch.randn(b, t, 80, generator=g), "energy": torch.randn(b, t, 1, generator=g),
         "raw": torch.randn(b, t, 267, generator=g)}  # fmt: skip
    if fbank_frames:
        d["fbank"] = torch.randn(b, fbank_frames, 128, generator=g)
    return d


def _batch(cfg, b=2, t=None, ts=40):
    t = t or cfg.window
    g = torch.Generator().manual_seed(0)
    return {"x0": torch.randn(b, t, cfg.pose_dim, generator=g), "audio": _audio(b, t, g=g),
            "style": torch.randn(b, ts, cfg.pose_dim, generator=g)}  # fmt: skip


@pytest.fixture
def tiny():
    torch.manual_seed(0)
    return GestureModel(ModelConfig.preset("tiny"))


def test_component_shapes(tiny):
    cfg = tiny.cfg
    b, t = 2, 37  # not a multiple of the patch or the window
    a = tiny.encode_audio(_audio(b, t))
    assert a.shape == (b, t, cfg.d_audio)
    e, mu, logvar = tiny.encode_style(torch.randn(b, 300, cfg.pose_dim))  # longer than the attention block
    assert e.shape == mu.shape == logvar.shape == (b, cfg.d_style)
    c = tiny.condition(a, e)
    assert c.shape == (b, t, cfg.c_dim)
    assert tiny.condition(a, None).shape == (b, t, cfg.c_dim)
    eps = tiny.denoise(torch.randn(b, t, cfg.pose_dim), torch.tensor([3, 900]), c)
    assert eps.shape == (b, t, cfg.pose_dim)
    seed_mask = torch.zeros(b, t, 1)
    seed_mask[:, :8] = 1
    eps2 = tiny.denoise(torch.randn(b, t, cfg.pose_dim), torch.tensor([3, 900]), c, torch.randn(b, t, cfg.pose_dim), seed_mask)
    assert eps2.shape == (b, t, cfg.pose_dim)


def test_forward_train_outputs(tiny):
    out = tiny.forward_train(_batch(tiny.cfg))
    b, t, p = 2, tiny.cfg.window, tiny.cfg.pose_dim
    for k in ("eps_hat", "eps", "x_t", "x0_hat", "x0"):
        assert out[k].shape == (b, t, p), k
    assert out["t"].shape == (b,) and out["mu"].shape == (b, tiny.cfg.d_style)
    assert out["recon_weight"].shape == (b,) and (out["recon_weight"] <= 1).all()
    # the (eps_hat, x0_hat) pair explains x_t (the well-conditioned direction of the conversion)
    assert torch.allclose(tiny.diffusion.q_sample(out["x0_hat"], out["t"], out["eps_hat"]), out["x_t"], atol=1e-4)


def test_time_stream_window_is_exact():
    """Frame t's output depends on exactly frames t-N//2..t+N//2 (N = audio_window)."""
    for n in (9, 13, 15):
        net = TimeDomainStream(5, 4, window=n, channels=(4, 4, 4, 4), dropout=0.0).eval()
        x = torch.randn(1, 40, 5, requires_grad=True)
        net(x)[0, 20].sum().backward()
        touched = (x.grad[0].abs().sum(-1) > 0).nonzero().flatten().tolist()
        assert touched == list(range(20 - n // 2, 20 + n // 2 + 1))


def test_ast_frame_features_long_input_linear():
    ast = AudioSpectrogramTransformer(mel_bins=80, max_frames=16, patch=(16, 4), stride=(16, 4), hidden=32, depth=1,
                                      heads=2).eval()  # fmt: skip
    for s in (5, 16, 17, 100):
        out = ast.frame_features(torch.randn(2, s, 80), s)
        assert out.shape == (2, s, 32) and torch.isfinite(out).all()
    assert ast.frame_features(torch.randn(1, 50, 80), 30).shape == (1, 30, 32)  # resampled to motion frames


def test_style_encoder_temperature_and_kl():
    enc = StyleEncoder(20, 8, hidden=16, depth=1, heads=2, dropout=0.0).eval()
    x = torch.randn(3, 64, 20)
    e0, mu, logvar = enc(x, sample=True, temperature=0.0)
    assert torch.allclose(e0, mu)
    e_mean, _, _ = enc(x, sample=False)
    assert torch.allclose(e_mean, mu)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    e1, _, _ = enc(x, temperature=1.0, generator=g1)
    e2, _, _ = enc(x, temperature=2.0, generator=g2)
    assert torch.allclose(e2 - mu, 2 * (e1 - mu), atol=1e-6)
    assert kl_divergence(torch.zeros(4, 8), torch.zeros(4, 8)).item() == 0.0
    mu_, lv_ = torch.randn(4, 8), torch.randn(4, 8)
    expect = 0.5 * (mu_**2 + lv_.exp() - 1 - lv_).sum(-1).mean()
    assert torch.allclose(kl_divergence(mu_, lv_), expect)


def test_adaln_zero_blocks_identity_at_init(tiny):
    blk = DiTBlock(32, 4)
    blk.adaLN_modulation[-1].weight.data.zero_()
    blk.adaLN_modulation[-1].bias.data.zero_()
    x, c = torch.randn(2, 7, 32), torch.randn(2, 7, 32)
    assert torch.equal(blk(x, c), x)
    for blk in tiny.dit.blocks:  # the model's own blocks are zero-initialised
        x, c = torch.randn(2, 5, tiny.cfg.hidden), torch.randn(2, 5, tiny.cfg.hidden)
        assert torch.equal(blk(x, c), x)
    c = torch.randn(1, 12, tiny.cfg.c_dim)
    out = tiny.dit(torch.randn(1, 12, tiny.cfg.pose_dim), torch.tensor([10]), c)
    assert torch.equal(out, torch.zeros_like(out))  # zero final layer (x0 or eps, whichever the DiT predicts)
    assert tiny.dit.c_embedder[-1].weight.abs().max() == 0  # the condition enters from zero as well


def test_gradients_reach_every_parameter(tiny):
    """Noise MSE + recon MAE on x0_hat + KL reaches all parameters of all four components and the null style.

    Zero-initialised layers (adaLN-Zero, final layer) block gradients to everything upstream at step 0 by design,
    so they are first given small random values, as any optimiser step would.
    """
    torch.manual_seed(1)
    for p in tiny.parameters():
        if p.detach().abs().max() == 0:
            p.data.normal_(0, 0.02)
    batch = _batch(tiny.cfg)
    batch["style_drop"] = torch.tensor([True, False])
    batch["seed_mask"] = tiny.default_seed_mask(2, tiny.cfg.window, "cpu") * 0 + 1  # seed channels in use
    batch["seed_mask"][:, tiny.cfg.seed_frames :] = 0
    batch["t"] = torch.tensor([10, 200])
    out = tiny.forward_train(batch)
    mse = (out["eps_hat"] - out["eps"]).pow(2).mean()
    recon = (out["recon_weight"][:, None, None] * (out["x0_hat"] - out["x0"]).abs()).mean()
    loss = mse + recon + 1e-3 * kl_divergence(out["mu"], out["logvar"])
    loss.backward()
    dead = [n for n, p in tiny.named_parameters() if p.grad is None or p.grad.abs().max() == 0]
    assert not dead, dead
    for comp in ("audio_encoder", "style_encoder", "fusion", "dit"):
        assert any(n.startswith(comp) for n, _ in tiny.named_parameters())


def test_style_drop_uses_null(tiny):
    tiny.eval()
    a = tiny.encode_audio(_audio(2, 16))
    e, _, _ = tiny.encode_style(torch.randn(2, 32, tiny.cfg.pose_dim), sample=False)
    dropped = tiny.drop_style(e, torch.tensor([True, False]))
    assert torch.equal(dropped[0], tiny.null_style) and torch.equal(dropped[1], e[1])
    assert torch.allclose(tiny.condition(a, dropped)[0], tiny.condition(a[:1], None)[0], atol=1e-6)


def test_cfg_model_fn_and_sampling_deterministic(tiny):
    tiny.eval()
    for p in tiny.dit.parameters():  # make the output depend on c
        if p.detach().abs().max() == 0:
            p.data.normal_(0, 0.02)
    cfg = tiny.cfg
    with torch.no_grad():
        a = tiny.encode_audio(_audio(1, cfg.window))
        e, _, _ = tiny.encode_style(torch.randn(1, 40, cfg.pose_dim), sample=False)
        c, cu = tiny.condition(a, e), tiny.condition(a, None)
        x, t = torch.randn(1, cfg.window, cfg.pose_dim), torch.tensor([100])
        fn = tiny.make_model_fn(c, cu, guidance_scale=2.5)
        expect = cu_eps = tiny.denoise(x, t, cu)
        expect = cu_eps + 2.5 * (tiny.denoise(x, t, c) - cu_eps)
        assert torch.allclose(fn(x, t), expect, atol=1e-5)
        shape = (1, cfg.window, cfg.pose_dim)
        s1 = tiny.diffusion.sample(fn, shape, "dpmpp", steps=5, generator=torch.Generator().manual_seed(4))
        s2 = tiny.diffusion.sample(fn, shape, "dpmpp", steps=5, generator=torch.Generator().manual_seed(4))
        assert torch.equal(s1, s2) and torch.isfinite(s1).all()


def test_learned_positions_and_max_frames():
    torch.manual_seed(0)
    m = GestureModel(ModelConfig.preset("tiny", pos_embed="learned", max_frames=64)).eval()
    c = torch.randn(1, 50, m.cfg.c_dim)
    assert m.denoise(torch.randn(1, 50, m.cfg.pose_dim), torch.tensor([5]), c).shape == (1, 50, m.cfg.pose_dim)
    with pytest.raises(ValueError, match="max_frames"):
        m.denoise(torch.randn(1, 80, m.cfg.pose_dim), torch.tensor([5]), torch.randn(1, 80, m.cfg.c_dim))


def test_blocked_attention_helper():
    x = torch.randn(2, 10, 3)
    xb, valid, nb = blocked(x, 4)
    assert xb.shape == (6, 4, 3) and nb == 3 and valid.sum() == 20
    assert torch.equal(xb.reshape(2, 12, 3)[:, :10], x)


def test_config_roundtrip_and_errors():
    for name in ("paper", "fast", "tiny"):
        cfg = ModelConfig.preset(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="bogus"):
        ModelConfig.from_dict({**ModelConfig.preset("tiny").to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="audio_input"):
        ModelConfig.preset("tiny", audio_input="wav")
    with pytest.raises(ConfigError, match="audio_window"):
        ModelConfig.preset("tiny", audio_window=8)
    with pytest.raises(ConfigError, match="preset"):
        ModelConfig.preset("huge")
    assert ModelConfig.preset("paper").hidden == 1024


def test_removed_switches_read_only_at_their_off_value():
    """Configs that name a removed switch build when it is off and are refused, naming it, when it is on."""
    base = ModelConfig.preset("tiny").to_dict()
    off = {"speech_prior": False, "beat_events": False, "audio_dropout": 0.0, "sigma_data": 0.5}
    assert ModelConfig.from_checkpoint_dict({**base, **off}) == ModelConfig.from_dict(base)
    for key, on in (("speech_prior", True), ("beat_events", True), ("audio_dropout", 0.15)):
        with pytest.raises(ConfigError, match=f"ModelConfig.{key} = {on!r}: this switch was removed"):
            ModelConfig.from_checkpoint_dict({**base, key: on})
    with pytest.raises(ConfigError, match="x0_skip"):
        ModelConfig.from_dict({**base, "prediction": "x0_skip"})


def test_class_defaults_are_the_bundled_model():
    """ModelConfig() is the shipped model: the bundled checkpoint's config and training/configs/bundled_fast.json."""
    import json
    from pathlib import Path

    from gesture_core.checkpoint import DEFAULT_CHECKPOINT

    bundled = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["config"]
    assert ModelConfig.from_checkpoint_dict(bundled) == ModelConfig() == ModelConfig.preset("fast")
    model = json.loads((Path(__file__).parents[1] / "training" / "configs" / "bundled_fast.json").read_text())["model"]
    defaults = ModelConfig().to_dict()
    assert model.pop("preset") == "fast" and all(defaults[k] == v for k, v in model.items())


def test_raw_audio_input_switch():
    torch.manual_seed(0)
    m = GestureModel(ModelConfig.preset("tiny", audio_input="raw"))
    audio = _audio(1, 20)
    a = m.encode_audio(audio)
    assert m.audio_encoder.time_stream.convs[0].in_channels == 267
    audio["raw"] = audio["raw"] * 2
    assert not torch.allclose(m.encode_audio(audio), a)


def test_fast_preset_size_and_forward():
    cfg = ModelConfig.preset("fast")
    m = GestureModel(cfg).eval()
    n_params = sum(p.numel() for p in m.parameters())
    assert n_params * 2 <= 30e6, n_params  # the bundled float16 safetensors <= 30 MB
    with torch.no_grad():
        out = m.forward_train(_batch(cfg, b=1))
    assert out["eps_hat"].shape == (1, cfg.window, cfg.pose_dim)


def test_paper_preset_builds_and_runs():
    """The paper sizes (pretrained-AST layout on a 128-bin fbank, DiT hidden 1024) at a short T."""
    cfg = ModelConfig.preset("paper", depth=2, ast_depth=2, style_depth=1, fusion_self_layers=1)
    m = GestureModel(cfg).eval()
    t = 24
    batch = _batch(cfg, b=1, t=t, ts=32)
    batch["audio"] = _audio(1, t, fbank_frames=40)
    with torch.no_grad():
        out = m.forward_train(batch)
    assert out["eps_hat"].shape == (1, t, cfg.pose_dim) and torch.isfinite(out["x0_hat"]).all()
    assert m.dit.hidden == 1024 and m.audio_encoder.freq_stream.n_freq * m.audio_encoder.freq_stream.n_time == 1212


@pytest.mark.parametrize("prediction", ["x0", "eps", "x0_wiener"])
def test_predict_returns_a_consistent_eps_and_x0_pair(prediction):
    torch.manual_seed(0)
    latent = 8 if prediction == "x0_wiener" else 0
    m = GestureModel(ModelConfig.preset("tiny", prediction=prediction, latent_dim=latent)).eval()
    if latent:
        m.dit.fit_basis(torch.randn(500, 8) @ torch.randn(8, m.cfg.pose_dim))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x_t, t = torch.randn(2, 16, m.cfg.pose_dim), torch.tensor([5, 400])
    c = torch.randn(2, 16, m.cfg.c_dim)
    eps, x0 = m.predict(x_t, t, c)
    raw = m.dit(x_t, t, c, None, None)
    if prediction == "x0_wiener":  # x0 = F + W_t(x_t)
        assert torch.allclose(x0, raw + m.dit.wiener(x_t, m.diffusion.alphas_cumprod[t]), atol=1e-5)
    else:
        assert torch.equal(x0 if prediction == "x0" else eps, raw)  # what the DiT outputs, untouched
    assert torch.allclose(m.diffusion.q_sample(x0, t, eps), x_t, atol=1e-4)  # the pair explains x_t
    assert torch.equal(m.denoise(x_t, t, c), eps)


def test_presets_choose_their_prediction():
    assert ModelConfig.preset("paper").prediction == "eps"  # the paper's eq. (3)-(4)
    fast = ModelConfig.preset("fast")
    assert fast.prediction == "x0_wiener" and fast.latent_dim == 160
    with pytest.raises(ConfigError, match="x0_wiener"):
        ModelConfig.preset("tiny", prediction="x0_wiener")  # needs a pose basis
    with pytest.raises(ConfigError, match="prediction"):
        ModelConfig.preset("tiny", prediction="v")


def test_pose_basis_projects_through_the_data_subspace():
    """latent_dim: fit_basis finds the data's principal subspace; the DiT reads and writes only within it."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", latent_dim=12, prediction="x0")
    m = GestureModel(cfg).eval()
    mix = torch.linalg.qr(torch.randn(cfg.pose_dim, 12))[0]  # a 12-dim subspace of the pose features
    data = torch.randn(3000, 12) @ mix.T
    kept = m.dit.fit_basis(data + 1e-3 * torch.randn_like(data))
    assert kept > 0.99
    b = m.dit.basis
    assert torch.allclose(b.T @ b, torch.eye(12), atol=1e-5)
    assert torch.allclose(b @ (b.T @ mix), mix, atol=1e-2)  # the span is the data's
    x = data[:32].reshape(2, 16, -1)
    assert torch.allclose(m.dit.from_latent(m.dit.to_latent(x)), x, atol=1e-2)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
        c = torch.randn(2, 16, cfg.c_dim)
        _, x0 = m.predict(torch.randn(2, 16, cfg.pose_dim), torch.tensor([5, 400]), c)
    assert torch.allclose(m.dit.from_latent(m.dit.to_latent(x0)), x0, atol=1e-4)  # x0_hat lies in the span
    with pytest.raises(ConfigError, match="latent_dim"):
        ModelConfig.preset("tiny", latent_dim=12, prediction="eps")
    with pytest.raises(ConfigError, match="latent_dim"):
        ModelConfig.preset("tiny", latent_dim=cfg.pose_dim + 1, prediction="x0")


def test_pose_basis_ignores_noise_outside_the_span():
    """Components of x_t orthogonal to the basis cannot change the prediction (they are projected away)."""
    torch.manual_seed(1)
    cfg = ModelConfig.preset("tiny", latent_dim=8, prediction="x0")
    m = GestureModel(cfg).eval()
    m.dit.fit_basis(torch.randn(2000, 8) @ torch.randn(8, cfg.pose_dim))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
        x_t, t, c = torch.randn(1, 16, cfg.pose_dim), torch.tensor([300]), torch.randn(1, 16, cfg.c_dim)
        n = torch.randn_like(x_t)
        n_out = n - m.dit.from_latent(m.dit.to_latent(n))
        assert torch.allclose(m.predict(x_t, t, c)[1], m.predict(x_t + n_out, t, c)[1], atol=1e-5)
        assert not torch.allclose(m.predict(x_t, t, c)[1], m.predict(x_t + n, t, c)[1], atol=1e-3)


def test_built_in_wiener_filter_is_the_linear_least_squares_denoiser():
    """With the network silent (adaLN-Zero init), x0_wiener is the linear least-squares denoiser in the pose basis:
    on smooth motion-like data it beats 'x_t / sqrt(ab)' and 'zero' at every noise level, the temporal spectra
    fitted from windows beat a per-frame filter, light noise passes and heavy noise shrinks to the mean."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02)
    m = GestureModel(cfg).eval()
    w = cfg.window
    g = torch.Generator().manual_seed(0)  # data independent of how many parameters the models drew
    mix = torch.linalg.qr(torch.randn(cfg.pose_dim, 8, generator=g))[0]
    kernel = torch.exp(-0.5 * (torch.arange(-12, 13.0) / 4) ** 2)  # smooth in time, like motion
    z = torch.nn.functional.conv1d(torch.randn(8 * 600, 1, w + 24, generator=g), kernel.view(1, 1, -1)).view(600, 8, w)
    x0 = (z.transpose(1, 2) * torch.logspace(0, -2, 8)) @ mix.T  # (600, W, P), direction stds 1 .. 0.01
    per_frame = GestureModel(cfg).eval()
    per_frame.dit.fit_basis(x0[:500].reshape(-1, cfg.pose_dim))  # frames only: flat spectra
    m.dit.fit_basis(x0[:500])  # windows: temporal spectra too
    test = x0[500:]
    c = torch.zeros(100, w, cfg.c_dim)
    for t_ in (5, 200, 500, 900):
        t = torch.full((100,), t_)
        x_t = m.diffusion.q_sample(test, t, torch.randn(test.shape, generator=g))
        with torch.no_grad():
            err = ((m.predict(x_t, t, c)[1] - test) ** 2).mean()
            err_frame = ((per_frame.predict(x_t, t, c)[1] - test) ** 2).mean()
        ab = float(m.diffusion.alphas_cumprod[t_])
        assert err < err_frame < min(((x_t / ab**0.5 - test) ** 2).mean(), (test**2).mean()), t_
    one = test[:1]
    light = m.dit.wiener(m.diffusion.q_sample(one, torch.tensor([0]), torch.zeros_like(one)), m.diffusion.alphas_cumprod[:1])
    assert torch.allclose(light, one, atol=0.05 * float(one.abs().max()))  # no noise, no shrinkage
    heavy = m.dit.wiener(torch.randn(one.shape, generator=g), m.diffusion.alphas_cumprod[-1:])
    assert heavy.pow(2).mean().sqrt() < 0.1 * test.pow(2).mean().sqrt()  # pure noise -> ~the mean (0)
    short = m.dit.wiener(torch.randn(2, w // 2 + 3, cfg.pose_dim), m.diffusion.alphas_cumprod[[10, 500]])
    assert short.shape == (2, w // 2 + 3, cfg.pose_dim)  # any window length (spectra resampled)


def _smooth_and_rough_windows(cfg, n=400, seed=0):
    """Windows whose rotations are smooth in time while the velocity features also carry frame-rate noise that
    is correlated with them, as finite-difference velocities are: one joint PCA mixes the two."""
    from gesture_core.features import feature_slices

    g = torch.Generator().manual_seed(seed)
    sl = feature_slices((cfg.pose_dim - 6) // 15)
    w = cfg.window
    kernel = torch.exp(-0.5 * (torch.arange(-12, 13.0) / 4) ** 2)
    s = torch.nn.functional.conv1d(torch.randn(n * 4, 1, w + 24, generator=g), kernel.view(1, 1, -1)).view(n, 4, w)
    s = s.transpose(1, 2) / s.std()  # (n, W, 4) smooth signals
    x = torch.zeros(n, w, cfg.pose_dim)
    rot, vel = sl["rot6d"], sl["vel"]
    x[..., rot.start : rot.start + 4] = s
    rough = torch.randn(n, w, 4, generator=g)
    x[..., vel.start : vel.start + 4] = 0.7 * s + 0.7 * rough
    return x, rot, vel


def test_block_basis_keeps_frame_rate_noise_out_of_the_rotations():
    """basis_fit='block': every direction lies in one feature group, so the Wiener estimate at light noise
    keeps the rotations smooth; a joint PCA shares directions between rotations and the rough velocity
    features, and the noise the filter must keep for the velocities lands in the rotations."""
    torch.manual_seed(0)
    errs = {}
    for fit in ("block", "joint"):
        cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, basis_fit=fit, beta_end=0.02)
        m = GestureModel(cfg).eval()
        x, rot, vel = _smooth_and_rough_windows(cfg)
        m.fit_basis(x[:350])
        owners = [[g for g in (rot, vel) if m.dit.basis[g, j].abs().sum() > 1e-6] for j in range(8)]
        if fit == "block":
            assert all(len(o) <= 1 for o in owners)
        else:
            assert any(len(o) == 2 for o in owners)
        test = x[350:]
        t = torch.full((len(test),), 20)
        x_t = m.diffusion.q_sample(test, t, torch.randn(test.shape, generator=torch.Generator().manual_seed(1)))
        est = m.dit.wiener(x_t, m.diffusion.alphas_cumprod[t].float())
        rough_rot = [torch.diff(v[..., rot.start : rot.start + 4], 3, dim=1).pow(2).mean() for v in (est, test)]
        errs[fit] = (rough_rot[0] / rough_rot[1]).item()
    assert errs["block"] < 3 and errs["joint"] > 30, errs  # measured: 1.8 and 240
    with pytest.raises(ConfigError, match="basis_fit"):
        ModelConfig.preset("tiny", basis_fit="pca")
    odd = GestureModel(ModelConfig.preset("tiny", pose_dim=100, latent_dim=4, prediction="x0"))
    with pytest.raises(ConfigError, match="pose_dim"):
        odd.fit_basis(torch.randn(4, odd.cfg.window, 100))


def test_output_filter_removes_frequencies_the_data_never_hold():
    """output_floor: the network's output keeps the frequencies the fitted spectra hold and loses the others,
    so even an untrained or wrong network cannot add frame-rate jitter to x0_hat."""
    from gesture_core.models.prior import dct_matrix

    torch.manual_seed(0)
    outs = {}
    for floor in (0.0, 1e-3):
        cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, output_floor=floor)
        m = GestureModel(cfg).eval()
        x, _, _ = _smooth_and_rough_windows(cfg)
        m.fit_basis(x)
        with torch.no_grad():
            torch.manual_seed(1)
            z = torch.randn(2, cfg.window, 8)
            for p in m.dit.parameters():  # a network that outputs something
                p.add_(0.05 * torch.randn_like(p))
            x0_hat = m.predict(
                torch.randn(2, cfg.window, cfg.pose_dim),
                torch.tensor([999, 999]),
                torch.randn(2, cfg.window, cfg.c_dim),
            )[1]  # the Wiener part is ~0 here
            outs[floor] = (m.dit.output_filter(z), z, m.dit.basis_psd.clone(), m.dit.to_latent(x0_hat))
    filtered, z, psd, model_out = outs[1e-3]
    assert torch.equal(outs[0.0][0], outs[0.0][1])  # floor 0: untouched
    d = dct_matrix(z.shape[1])
    coef_in, coef_out = (torch.einsum("jt,btk->bjk", d, v) for v in (z, filtered))
    empty, full = psd.T < 1e-5, psd.T > 0.1  # (W, k): where the data have (almost) no power / plenty
    assert empty.any() and full.any()
    assert coef_out[:, empty].abs().max() < 0.02 * coef_in[:, empty].abs().max()
    assert torch.allclose(coef_out[:, full], coef_in[:, full], rtol=0.02, atol=1e-4)
    # and the model's x0_hat goes through it: high frequencies gone with the floor, present without
    hf = {f: torch.einsum("jt,btk->bjk", d, outs[f][3])[:, empty].abs().max() for f in outs}
    assert hf[1e-3] < 0.05 * hf[0.0], hf
    with pytest.raises(ConfigError, match="output_floor"):
        ModelConfig.preset("tiny", output_floor=-1.0)


def test_kl_free_bits_leave_a_quiet_posterior_alone():
    """free_bits: dims whose KL is below the floor get no gradient; above it the KL is the plain one."""
    mu = torch.tensor([[0.1, 2.0], [-0.1, 2.2]], requires_grad=True)
    logvar = torch.tensor([[-0.1, -3.0], [0.05, -3.2]], requires_grad=True)
    plain = kl_divergence(mu, logvar)
    floored = kl_divergence(mu, logvar, free_bits=1.0)
    per_dim = 0.5 * (mu**2 + logvar.exp() - 1 - logvar).mean(0)
    assert per_dim[0] < 1.0 < per_dim[1]
    assert torch.allclose(floored, 1.0 + per_dim[1])
    floored.backward()
    assert mu.grad[:, 0].abs().max() == 0 and logvar.grad[:, 0].abs().max() == 0
    assert mu.grad[:, 1].abs().min() > 0
    assert torch.allclose(plain, per_dim.sum())


def test_style_reaches_the_dit_directly():
    """style_to_dit: the condition is [fusion output, e] per frame, so the denoiser sees the style embedding even
    where the fusion has not learnt to pass it on; the paper preset keeps the fusion output alone."""
    torch.manual_seed(0)
    m = GestureModel(ModelConfig.preset("tiny")).eval()
    cfg = m.cfg
    assert cfg.style_to_dit and cfg.c_dim == cfg.d_cond + cfg.d_style
    a = torch.randn(2, cfg.window, cfg.d_audio)
    e = torch.randn(2, cfg.d_style, requires_grad=True)
    c = m.condition(a, e)
    assert torch.equal(c[..., cfg.d_cond :], e[:, None].expand(-1, cfg.window, -1))
    assert torch.equal(m.condition(a, None)[0, :, cfg.d_cond :], m.null_style.expand(cfg.window, -1))
    with torch.no_grad():
        for p in m.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x0 = m.predict(torch.randn(2, cfg.window, cfg.pose_dim), torch.tensor([900, 900]),
                   torch.cat([c[..., : cfg.d_cond].detach(), c[..., cfg.d_cond :]], -1))[1]
    x0.pow(2).sum().backward()
    assert e.grad.abs().sum() > 0  # the fusion output is detached: this gradient came the direct way
    paper = ModelConfig.preset("paper")
    assert not paper.style_to_dit and paper.c_dim == paper.d_cond


def test_style_prior_gives_the_wiener_estimate_each_styles_posture_and_energy():
    """style_prior: the built-in estimate uses a prior conditioned on style. Zero-initialised it is the marginal
    filter; once it reads a style as 'still, hands raised', heavy noise maps to that posture instead of to
    motion of the average amplitude, and training reaches the prior through the loss."""
    from gesture_core.models.prior import PRIOR_RATE

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02, style_prior=True)
    m = GestureModel(cfg).eval()
    x, _, _ = _smooth_and_rough_windows(cfg)
    m.fit_basis(x)
    w, k = cfg.window, cfg.latent_dim
    e = torch.randn(3, cfg.d_style)
    c = m.condition(torch.randn(3, w, cfg.d_audio), e)
    assert torch.allclose(m.style_of(c), e)  # the style part of the condition, frame mean
    x_t = torch.randn(3, w, cfg.pose_dim)
    ab = m.diffusion.alphas_cumprod[[300, 500, 700]].float()
    assert torch.equal(m.dit.wiener(x_t, ab, e), m.dit.wiener(x_t, ab))  # zero init: the marginal prior
    # a prior that says: mean posture `pose` and (nearly) no motion around it
    pose = torch.zeros(k)
    pose[0] = 2.0
    with torch.no_grad():
        m.dit.prior.bias.zero_()
        m.dit.prior.bias[:k] = pose / m.dit.basis_scale / PRIOR_RATE
        m.dit.prior.bias[k:] = -3.0 / PRIOR_RATE  # every band's power x ~e^-2.4
    still = m.dit.wiener(x_t, ab, e)
    marginal = m.dit.wiener(x_t, ab)
    target = (pose @ m.dit.basis.T).expand_as(still)
    assert ((still - target) ** 2).mean() < 0.25 * ((marginal - target) ** 2).mean()
    assert torch.diff(still, dim=1).pow(2).mean() < 0.1 * torch.diff(marginal, dim=1).pow(2).mean()  # less motion
    _, gains, _ = m.dit.prior_terms(e, None, w // 2 + 3)
    assert gains.shape == (3, w // 2 + 3, k)  # any window length
    # gradient reaches the prior through x0_hat
    m.train()
    x0_hat = m.predict(x_t, torch.tensor([300, 500, 700]), c)[1]
    x0_hat.pow(2).sum().backward()
    assert m.dit.prior.weight.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match="style_prior"):
        ModelConfig.preset("tiny", style_prior=True)  # x0: there is no Wiener estimate to condition
    assert ModelConfig.preset("fast").style_prior and not ModelConfig.preset("paper").style_prior


def _fit_style_prior(dit, data, e, steps):
    """Maximum-likelihood fit of the style prior's head on windows data with their style embeddings e (Adam)."""
    opt = torch.optim.Adam(dit.prior.parameters(), lr=0.005)
    for _ in range(steps):
        loss = dit.prior_nll(data, e)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_style_prior_is_fitted_by_maximum_likelihood():
    """prior_nll: minimising it on windows of a quiet and a lively style (same motion, 0.1x and 1x amplitude)
    teaches the prior each style's power, so the Wiener estimate from heavy noise stays quiet for the quiet one."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02, style_prior=True)
    m = GestureModel(cfg)
    x, _, _ = _smooth_and_rough_windows(cfg, n=200)
    quiet, lively = 0.1 * x[:100], x[100:]
    m.fit_basis(torch.cat([quiet, lively]))
    styles = torch.randn(2, cfg.d_style)
    data = torch.cat([quiet[:16], lively[:16]])
    e = styles.repeat_interleave(16, 0)
    assert abs(float(m.dit.prior_nll(data, e).detach())) < 1e-6  # zero init: the marginal prior exactly
    _fit_style_prior(m.dit, data, e, steps=150)
    held_out = torch.cat([quiet[16:32], lively[16:32]])
    assert float(m.dit.prior_nll(held_out, e).detach()) < -0.5  # fits new windows of the same styles better than the marginal
    with torch.no_grad():
        gains = m.dit.prior_terms(styles, None, cfg.window)[1].mean((1, 2))
        assert gains[0] < -1.0 and gains[0] < gains[1] - 1.0
        ab = m.diffusion.alphas_cumprod[[600, 600]].float()
        est = m.dit.wiener(torch.randn(2, cfg.window, cfg.pose_dim), ab, styles)
        assert est[0].pow(2).mean() < 0.2 * est[1].pow(2).mean()


def _fit_prior(dit, params, x0, cond, g, steps=200):
    """Maximum-likelihood fit of the given prior parameters on training windows x0 with their conditions (Adam,
    batches of 32 drawn with generator g)."""
    opt = torch.optim.Adam(params, lr=3e-3)
    for _ in range(steps):
        idx = torch.randint(0, len(x0), (32,), generator=g)
        loss = dit.prior_nll(x0[idx], None, cond[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_speech_envelope_puts_the_motion_where_the_speech_has_accents():
    """speech_envelope: the prior's amplitude follows c_t in time. Fitted by maximum likelihood on windows that move
    in bursts where c_t marks speech accents and hold still between, the envelope is high in the bursts and low in
    the holds, the likelihood beats the stationary prior's, and the Wiener estimate with it denoises better; from
    noise, its estimate moves where the bursts are. Zero-initialised it is the stationary filter exactly."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02, speech_envelope=True)
    m = GestureModel(cfg)
    w, n = cfg.window * 4, 256
    g = torch.Generator().manual_seed(0)
    active = (torch.rand(n, w // 16, generator=g) < 0.4).float().repeat_interleave(16, 1)  # bursts of 16 frames
    smooth = torch.nn.functional.avg_pool1d(torch.randn(n, 8, w, generator=g), 5, 1, 2).transpose(1, 2) * 2
    direction = torch.linalg.qr(torch.randn(cfg.pose_dim, 8, generator=g))[0]
    x0 = ((0.15 + 1.5 * active)[..., None] * smooth) @ direction.T
    cond = torch.randn(n, w, cfg.c_dim, generator=g) * 0.1
    cond[..., 0] = active
    m.dit.fit_basis(x0)
    ab = m.diffusion.alphas_cumprod[[100]].float().expand(56)
    noisy = ab.sqrt().view(-1, 1, 1) * x0[200:] + (1 - ab).sqrt().view(-1, 1, 1) * torch.randn(56, w, cfg.pose_dim, generator=g)
    stationary = m.dit.wiener(noisy, ab)
    assert torch.allclose(m.dit.wiener(noisy, ab, None, cond[200:]), stationary, atol=1e-6)  # zero init
    assert abs(float(m.dit.prior_nll(x0[200:], None, cond[200:]).detach())) < 1e-6
    _fit_prior(m.dit, list(m.dit.prior_envelope_head.parameters()), x0[:200], cond[:200], g)
    with torch.no_grad():
        assert float(m.dit.prior_nll(x0[200:], None, cond[200:])) < -0.5  # held-out windows fit far better
        env = m.dit.prior_envelope(cond[200:], w)
        burst, hold = env[active[200:] > 0].mean(), env[active[200:] == 0].mean()
        assert burst > 0 > hold and burst - hold > 1.5  # true log ratio: log(1.65 / 0.15) = 2.4
        err = lambda est: float((est - x0[200:]).pow(2).mean())  # noqa: E731
        assert err(m.dit.wiener(noisy, ab, None, cond[200:])) < 0.8 * err(stationary)
        ab_heavy = m.diffusion.alphas_cumprod[[700]].float().expand(56)
        est = m.dit.wiener(torch.randn(56, w, cfg.pose_dim, generator=g), ab_heavy, None, cond[200:])
        moving = est.diff(dim=1).pow(2).sum(-1)
        assert moving[active[200:, 1:] > 0].mean() > 5 * moving[active[200:, 1:] == 0].mean()
    with pytest.raises(ConfigError, match="speech_envelope"):
        ModelConfig.preset("tiny", speech_envelope=True)  # x0: there is no Wiener estimate
    assert not ModelConfig.from_checkpoint_dict({k: v for k, v in cfg.to_dict().items()
                                                 if k != "speech_envelope"}).speech_envelope


def _two_speed_windows(n, w, seed):
    """Three features (n, W, 3): a slow signal, a fast one, and minus their sum (a joint that the other two keep
    still, as leg rotations keep a planted foot): the frame-level principal directions mix the slow and the fast
    signal, so they are uncorrelated frame by frame but not band by band."""
    g = torch.Generator().manual_seed(seed)
    kernel = torch.ones(15) / 15
    white = torch.randn(n, 1, w + 14, generator=g)
    slow = torch.nn.functional.conv1d(white, kernel.view(1, 1, -1))[:, 0]
    fast = torch.randn(n, w, generator=g)
    fast = fast - torch.nn.functional.conv1d(fast[:, None], kernel.view(1, 1, -1), padding="same")[:, 0]
    slow, fast = slow / slow.std(), fast / fast.std()
    return torch.stack([slow, fast, -(slow + fast)], dim=-1)


def test_band_prior_keeps_the_correlation_between_directions():
    """band_prior: the Wiener estimate is the least-squares one for a prior with the directions' covariance kept per
    band; it denoises held-out data better than the independent-directions prior, and it does not put slow motion
    into the fast-only feature; the fitted rotations travel in the state dict."""
    from gesture_core.models.dit import GestureDiT
    from gesture_core.models.prior import dct_matrix

    w = 64
    x = _two_speed_windows(600, w, seed=0)
    dits = {}
    for band in (False, True):
        torch.manual_seed(0)
        dits[band] = GestureDiT(pose_dim=3, cond_dim=4, hidden=16, depth=1, heads=2, patch=4, frame_dim=8, latent_dim=2, psd_frames=w,
                                band_prior=band).eval()
        dits[band].fit_basis(x[:500])
    test, ab = x[500:], torch.full((100,), 0.3)
    x_t = ab.sqrt().view(-1, 1, 1) * test + (1 - ab).sqrt().view(-1, 1, 1) * torch.randn(test.shape, generator=torch.Generator().manual_seed(1))
    err = {band: float(((d.wiener(x_t, ab) - test) ** 2).mean()) for band, d in dits.items()}
    assert err[True] < 0.9 * err[False], err
    low = dct_matrix(w)[:4]  # the lowest four DCT frequencies, where the fast feature has no power
    leak = {band: float((low @ d.wiener(x_t, ab)[..., 1].T).pow(2).mean()) for band, d in dits.items()}
    truth = float((low @ test[..., 1].T).pow(2).mean())
    assert leak[True] < 0.3 * leak[False] and leak[True] < 3 * truth + 1e-3, (leak, truth)
    state = dits[True].state_dict()
    assert "band_rot" in state and "band_rot" not in dits[False].state_dict()
    again = GestureDiT(pose_dim=3, cond_dim=4, hidden=16, depth=1, heads=2, patch=4, frame_dim=8, latent_dim=2, psd_frames=w,
                       band_prior=True).eval()
    again.load_state_dict(state)
    assert torch.equal(again.wiener(x_t, ab), dits[True].wiener(x_t, ab))


def _posture_takes(n_takes, per_take, w, seed):
    """Windows (n, W, 2) grouped in takes, and each window's take: feature 0 is a posture, steady within a take
    and different between takes; feature 1 moves a lot within a take (arms rising and settling) and, between
    takes, with the posture (styles that lean also raise the arms)."""
    g = torch.Generator().manual_seed(seed)
    posture = 3.0 * torch.randn(n_takes, 1, generator=g).repeat_interleave(per_take, 0)  # (n, 1)
    arms = 2.0 * torch.randn(n_takes * per_take, 1, generator=g)
    level = torch.cat([posture + 0.1 * torch.randn_like(arms), posture + arms], -1)  # (n, 2) window means
    wobble = 0.05 * torch.randn(n_takes * per_take, w, 2, generator=g)
    return level[:, None] + wobble, torch.arange(n_takes).repeat_interleave(per_take)


def test_band_axes_around_each_take_keep_the_posture_apart_from_the_arms():
    """band_axes 'take': the lowest band's axes are fitted on the spread around each take's mean, so a prior that
    holds the take's mean (as the style prior does) and a variance per axis keeps the posture as steady as the
    data do; with pooled axes the arms' spread leaks into the posture."""
    from gesture_core.models.dit import GestureDiT
    from gesture_core.models.prior import dct_matrix

    w = 16
    x, takes = _posture_takes(80, 10, w, seed=0)
    x_test, takes_test = _posture_takes(40, 10, w, seed=1)
    drift = {}
    for kind in ("take", "pooled"):
        dit = GestureDiT(pose_dim=2, cond_dim=4, hidden=16, depth=1, heads=2, patch=4, frame_dim=8, latent_dim=2, psd_frames=w,
                         band_prior=True).eval()
        dit.fit_basis(x, takes=takes if kind == "take" else None)
        axes = dit.band_rot[0]  # (k, k) columns: the axes of the DC coefficient
        dc = (dct_matrix(w)[0] @ x_test @ dit.basis)  # (n, k)
        around = dc - torch.stack([dc[takes_test == t].mean(0) for t in takes_test])
        var = (around @ axes).pow(2).mean(0)  # the best a per-axis variance can do
        draws = (torch.randn(20000, 2, generator=torch.Generator().manual_seed(2)) * var.sqrt()) @ axes.T @ dit.basis.T
        drift[kind] = float(draws[:, 0].std())
    dc0 = (x_test[..., 0] @ dct_matrix(w)[0]).reshape(40, 10)  # feature 0's DC coefficient, take by take
    truth = float((dc0 - dc0.mean(1, keepdim=True)).pow(2).mean().sqrt())
    assert drift["take"] < 1.5 * truth < drift["pooled"] / 2, (drift, truth)


def _factored_dit(k, w, rank, style_dim=3, seed=0):
    from gesture_core.models.dit import GestureDiT

    torch.manual_seed(seed)
    return GestureDiT(pose_dim=k, cond_dim=4, hidden=16, depth=1, heads=2, patch=4, frame_dim=8, latent_dim=k, psd_frames=w,
                      style_dim=style_dim, band_prior=True, prior_rank=rank).eval()


def _prior_draws(dit, style, n, count, seed):
    """(count, n, P) exact draws from the style-conditioned prior: coefficients D^1/2 (eps + U eta)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        mean, log_gain, factor = dit.prior_terms(style.expand(count, -1), None, n)
        d = dit.spectra(n, torch.float32)[None] * log_gain.exp()
        c = torch.randn(count, n, dit.latent_dim, generator=g)
        if factor is not None:  # each coefficient's band's factor
            c = c + (factor[:, dit.coef_bands(n)] @ torch.randn(count, n, factor.shape[-1], 1, generator=g))[..., 0]
        return (dit.dct_coefs(d.sqrt() * c, inverse=True) + mean) @ dit.basis.T


def test_prior_factor_gives_the_full_covariance_estimate_and_likelihood():
    """prior_rank: the Wiener estimate and the likelihood are those of the Gaussian whose covariance on each band's
    axes is D^1/2 (I + U U^T) D^1/2, computed here with the full matrices; at rank 0 the prior is unchanged."""
    w, k = 16, 3
    x = torch.nn.functional.avg_pool1d(torch.randn(60 * k, 1, w + 3), 4, 1).view(60, k, w).transpose(1, 2)
    dit = _factored_dit(k, w, rank=2)
    dit.fit_basis(x, takes=torch.arange(60) // 6)
    with torch.no_grad():
        dit.prior.weight.normal_(0, 0.05)
        dit.prior_factor.weight.normal_(0, 0.1)
    e, ab = torch.randn(1, 3), torch.tensor([0.4])
    x_t = torch.randn(1, w, k)
    with torch.no_grad():
        mean, log_gain, factor = dit.prior_terms(e, None, w)
        factor = factor[:, dit.coef_bands(w)]  # (1, n, k, r): each coefficient's band's
        d = (dit.spectra(w, torch.float32)[None] * log_gain.exp())[0]  # (n, k)
        y = dit.dct_coefs(x_t @ dit.basis - ab.sqrt() * mean)[0]
        est = []
        for j in range(w):
            cov = d[j].sqrt()[:, None] * (torch.eye(k) + factor[0, j] @ factor[0, j].T) * d[j].sqrt()[None]
            est.append(ab.sqrt() * cov @ torch.linalg.solve(ab * cov + (1 - ab) * torch.eye(k), y[j]))
        want = (dit.dct_coefs(torch.stack(est)[None], inverse=True) + mean) @ dit.basis.T
        assert torch.allclose(dit.wiener(x_t, ab, e), want, atol=1e-5)
        x0 = x[:1]
        c, c0 = dit.dct_coefs(x0 @ dit.basis - mean)[0], dit.dct_coefs(x0 @ dit.basis)[0]
        s = dit.spectra(w, torch.float32)
        nll = 0.0
        for j in range(w):
            cov = d[j].sqrt()[:, None] * (torch.eye(k) + factor[0, j] @ factor[0, j].T) * d[j].sqrt()[None]
            nll += c[j] @ torch.linalg.solve(cov, c[j]) + torch.logdet(cov) - (c0[j] ** 2 / s[j] + s[j].log()).sum()
        assert abs(float(dit.prior_nll(x0, e)) - float(0.5 * nll / (w * k))) < 1e-4
    plain = _factored_dit(k, w, rank=0)
    assert not hasattr(plain, "prior_factor") and plain.prior_terms(e, None, w)[2] is None


def _one_handed_takes(n_takes, per_take, w, seed):
    """Windows (n, W, 2) of two mirrored features (a left and a right hand), and each window's take and dominant
    side (+1: feature 1): in every take one hand gestures and the other barely moves, a smaller gesture of both
    hands together runs through all of them, and the second half of the takes mirrors the first."""
    g = torch.Generator().manual_seed(seed)
    n = n_takes // 2 * per_take
    side = torch.tensor([1.0, -1.0]).repeat(n_takes // 4).repeat_interleave(per_take)
    motion = torch.nn.functional.avg_pool1d(torch.randn(3 * n, 1, w + 5, generator=g), 6, 1).view(n, 3, w)
    busy, quiet, both = motion[:, 0], 0.1 * motion[:, 1], 0.3 * motion[:, 2]
    right = (side > 0)[:, None]
    x = torch.stack([torch.where(right, quiet, busy), torch.where(right, busy, quiet)], -1) + both[..., None]
    return torch.cat([x, x.flip(-1)]), torch.arange(n_takes).repeat_interleave(per_take), torch.cat([side, -side])


def test_prior_factor_lets_one_hand_gesture_while_the_other_rests():
    """Fitted by maximum likelihood on mirrored one-handed takes (the style embedding says which hand), a rank-1
    factor gives the resting hand a small fraction of the busy hand's variance; per-axis gains alone (rank 0)
    cannot, since the fitted axes are the hands' sum and difference, whose variances are the same for either hand."""
    w = 16
    x, takes, side = _one_handed_takes(40, 8, w, seed=0)
    e = torch.stack([side, torch.ones_like(side), torch.zeros_like(side)], -1)  # (n, style_dim)
    ratio, nll = {}, {}
    for rank in (0, 1):
        dit = _factored_dit(2, w, rank)
        dit.fit_basis(x, takes=takes)
        axes = dit.basis @ dit.band_rot[1]  # (features, axes)
        assert float((axes[0].abs() - axes[1].abs()).abs().max()) < 0.05  # sum and difference of the two hands
        opt = torch.optim.Adam([p for n_, p in dit.named_parameters() if n_.startswith("prior")], lr=0.01)
        for _ in range(300):
            loss = dit.prior_nll(x, e)
            opt.zero_grad()
            loss.backward()
            opt.step()
        draws = _prior_draws(dit, torch.tensor([[1.0, 1.0, 0.0]]), w, 400, seed=1)
        var = (draws - draws.mean((0, 1))).pow(2).mean((0, 1))
        ratio[rank] = float(var[0] / var[1])  # resting hand / busy hand
        held, _, hside = _one_handed_takes(20, 8, w, seed=2)
        he = torch.stack([hside, torch.ones_like(hside), torch.zeros_like(hside)], -1)
        nll[rank] = float(dit.prior_nll(held, he).detach())
    assert ratio[1] < 0.25 and ratio[0] > 0.6, ratio
    assert nll[1] < nll[0] - 0.2, nll


def test_band_axes_is_checked_and_old_checkpoints_keep_pooled_axes():
    with pytest.raises(ConfigError, match="band_axes"):
        ModelConfig.preset("tiny", band_axes="per_style")
    stored = {k: v for k, v in ModelConfig.preset("fast").to_dict().items() if k != "band_axes"}
    assert ModelConfig.from_checkpoint_dict(stored).band_axes == "pooled"
    assert ModelConfig().band_axes == "take"
    with pytest.raises(ConfigError, match="prior_rank"):
        ModelConfig.preset("tiny", prior_rank=2)  # the tiny preset has no style prior
    stored = {k: v for k, v in ModelConfig.preset("fast").to_dict().items() if k != "prior_rank"}
    assert ModelConfig.from_checkpoint_dict(stored).prior_rank == 0


def test_root_joint_is_checked_and_old_checkpoints_read_the_zeggs_root():
    """Checkpoints written before the root joint was stored read their style examples rooted at ZeroEGGS's Spine2,
    the features they were trained on."""
    with pytest.raises(ConfigError, match="root_joint"):
        ModelConfig.preset("tiny", root_joint="")
    stored = {k: v for k, v in ModelConfig.preset("fast").to_dict().items() if k != "root_joint"}
    assert ModelConfig.from_checkpoint_dict(stored).root_joint == "Spine2"
    assert ModelConfig().root_joint == "Hips"


def test_style_measure_lets_the_prior_follow_an_example_livelier_than_any_training_style():
    """style_measure: the style embedding ends with the example's measured motion power per time scale, so a prior
    fitted on a quiet and a lively style reads a third example, three times livelier than either, as livelier
    still, where an encoder that only knew two styles has nothing beyond them to say."""
    import math

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02, style_prior=True,
                             style_measure=True)
    m = GestureModel(cfg)
    x, _, _ = _smooth_and_rough_windows(cfg, n=200)
    m.fit_basis(x)
    base = m.measure_style(x[:4])
    assert base.shape == (4, 4) and cfg.style_width == cfg.d_style + 4
    assert torch.allclose(m.measure_style(2 * x[:4]) - base, torch.full_like(base, math.log(4)), atol=1e-3)
    slow = torch.nn.functional.interpolate(x[:4].transpose(1, 2), scale_factor=2, mode="linear").transpose(1, 2)
    assert (m.measure_style(slow)[:, 0] < base[:, 0] - 0.9).all()  # half the speed: under 0.4x the lag-1 power
    e1, _, _ = m.encode_style(x[:4], sample=True)
    e2, _, _ = m.encode_style(x[:4], sample=True)
    assert e1.shape == (4, cfg.style_width) and torch.equal(e1[:, -4:], e2[:, -4:])  # the measure is not drawn
    assert not torch.equal(e1[:, :-4], e2[:, :-4])
    with torch.no_grad():  # the encoder says the same for every clip: only the measure tells the styles apart
        m.style_encoder.to_stats.weight.zero_()
    quiet, lively = 0.3 * x[:100], x[100:]
    data = torch.cat([quiet[:32], lively[:32]])
    e = m.encode_style(data, sample=False)[0].detach()
    _fit_style_prior(m.dit, data, e, steps=200)
    with torch.no_grad():
        def gain(clips):
            return float(m.dit.prior_terms(m.encode_style(clips, sample=False)[0], None, cfg.window)[1].mean())

        g_quiet, g_lively, g_unseen = gain(quiet[32:48]), gain(lively[32:48]), gain(3 * lively[32:48])
    assert g_quiet < g_lively - 1.5  # 0.09x the power: log gain about -2.4 below
    assert g_unseen > g_lively + 1.0  # 9x the power: beyond every training style


@pytest.mark.parametrize("envelope", [False, True])
def test_sampling_in_basis_coordinates_gives_the_same_estimates(envelope):
    """latent=True: a model with a pose basis reads and writes basis coordinates. Its estimates are the projections of
    the feature-space ones (nothing outside the span reaches the network), so sampling can run 7x narrower."""
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", prediction="x0_wiener", latent_dim=8, beta_end=0.02, style_prior=True,
                             speech_envelope=envelope)
    m = GestureModel(cfg).eval()
    x, _, _ = _smooth_and_rough_windows(cfg)
    m.fit_basis(x)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    c = m.condition(torch.randn(2, cfg.window, cfg.d_audio), torch.randn(2, cfg.d_style))
    x_t, t = torch.randn(2, cfg.window, cfg.pose_dim), torch.tensor([700, 100])
    basis = m.dit.basis
    with torch.no_grad():
        eps, x0 = m.predict(x_t, t, c)
        eps_z, x0_z = m.predict(x_t @ basis, t, c, latent=True)
    assert torch.allclose(x0_z @ basis.T, x0, atol=1e-5)
    assert torch.allclose(eps_z, eps @ basis, atol=1e-4)
    assert not torch.allclose(x0_z, torch.zeros_like(x0_z))
    with pytest.raises(ValueError, match="latent"):
        GestureModel(ModelConfig.preset("tiny")).dit(torch.randn(1, 32, 8), torch.tensor([5]), torch.randn(1, 32, 48),
                                                     latent=True)
