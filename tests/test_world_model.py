"""The world-model interface and the embedded latent diffusion model (unit level)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from pipeline.world_models import WindowContext, WorldModel, episode_windows, load_world_model, windows_needed
from pipeline.world_models.edm import karras_sigmas
from pipeline.world_models.tiny import TinyLatentDiffusion, TinySpec


def _model(arch: str = "mlp", seed: int = 0, size: int = 32, window: int = 3,
           mean_head: bool = False, motion_context: bool = False, motion_actions: bool = False) -> TinyLatentDiffusion:
    """A small untrained model; one-frame histories unless ``motion_context`` and no earlier actions
    unless ``motion_actions`` (both the config's default), so that the window chaining below reads
    plainly; test_motion_context_* and test_motion_actions_* cover the others."""
    torch.manual_seed(seed)
    m = TinyLatentDiffusion(TinySpec(image_size=size, window=window, denoiser_arch=arch, denoiser_width=64,
                                     denoiser_blocks=2, denoiser_hidden=[8, 16, 32], vae_base_channels=8,
                                     mean_head=mean_head, spread_correction=False, motion_context=motion_context,
                                     motion_actions=motion_actions))
    # the output layer starts at zero (a trained model's does not): make the denoiser non-trivial
    torch.nn.init.normal_(m.denoiser.out.weight, std=0.2)
    m.delta_scale.fill_(0.5)
    m.residual_scale.fill_(0.7)
    m.spread_gains.copy_(torch.linspace(1.9, 1.1, len(m.spread_gains)))
    m.spread_correction = True
    return m.eval()


def _ctx(m: TinyLatentDiffusion, B: int = 2, seed: int = 1) -> WindowContext:
    g = torch.Generator().manual_seed(seed)
    hist = torch.randn(B, 1, *m.latent_frame_shape, generator=g)
    return m.context(hist, torch.rand(B, m.window, 1, generator=g) * 2.5 - 1.25)


def test_karras_sigmas_follow_the_paper_schedule():
    s = karras_sigmas(5, 0.002, 80.0, 7.0)
    assert s.shape == (6,)
    assert s[0].item() == pytest.approx(80.0) and s[4].item() == pytest.approx(0.002, rel=1e-4) and s[5] == 0
    assert bool((s[:-1] > s[1:]).all())


@pytest.mark.parametrize("arch", ["mlp", "unet"])
def test_noise_shape_and_dim(arch):
    m = _model(arch, size=64, window=5)
    assert m.noise_shape(_ctx(m)) == (5, 4, 8, 8)
    assert m.noise_dim(_ctx(m)) == 5 * 4 * 8 * 8


@pytest.mark.parametrize("arch", ["mlp", "unet"])
def test_sample_is_a_deterministic_function_of_the_noise(arch):
    m = _model(arch)
    ctx = _ctx(m)
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(2, *m.noise_shape(ctx), generator=g).requires_grad_(True)
    a, b = m.sample(noise, ctx), m.sample(noise.detach().clone(), ctx)
    assert torch.equal(a, b)
    assert not a.requires_grad  # no graph kept
    other = m.sample(torch.randn(2, *m.noise_shape(ctx), generator=g), ctx)
    assert (other - a).abs().max() > 1e-3
    assert a.shape == (2, m.window, *m.latent_frame_shape)


@pytest.mark.parametrize("mean_head", [False, True])
def test_sampler_is_the_composition_of_its_euler_steps(mean_head):
    m = _model(mean_head=mean_head)
    ctx = _ctx(m)
    noise = torch.randn(2, *m.noise_shape(ctx), generator=torch.Generator().manual_seed(4))
    sig = m.sigmas(7).tolist()
    x = noise * sig[0]
    with torch.no_grad():
        first = m.denoise(x, torch.tensor(sig[0]), ctx)
        for s, s_next in zip(sig[:-1], sig[1:]):
            x = m.euler_step(x, s, s_next, ctx)
        g = m.spread_gain(7)
        assert 1.1 < g < 1.9
        x = first + g * (x - first)  # the spread correction around the first clean estimate
    assert torch.allclose(m.to_latents(x, ctx), m.sample(noise, ctx, steps=7), atol=1e-6)
    # the number of steps matters
    assert (m.sample(noise, ctx, steps=2) - m.sample(noise, ctx, steps=7)).abs().max() > 1e-4


@pytest.mark.parametrize("mean_head", [False, True])
def test_exact_gradient_through_the_sampler_matches_finite_differences(mean_head):
    m = _model(mean_head=mean_head).double()
    ctx = _ctx(m, B=1)
    ctx = WindowContext(ctx.history.double(), ctx.actions.double())
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(1, *m.noise_shape(ctx), generator=g, dtype=torch.float64).requires_grad_(True)
    w = torch.randn(1, *m.noise_shape(ctx), generator=g, dtype=torch.float64)

    def f(n):
        return (m.to_latents(m.sample_x0(n, ctx, steps=3), ctx) * w).sum()

    f(noise).backward()
    v = torch.randn(noise.shape, generator=g, dtype=torch.float64)
    eps = 1e-5
    with torch.no_grad():
        fd = (f(noise + eps * v) - f(noise - eps * v)) / (2 * eps)
    assert float((noise.grad * v).sum()) == pytest.approx(float(fd), rel=1e-4)


def test_decode_is_differentiable_and_in_unit_range():
    m = _model()
    lat = torch.randn(2, 4, *m.latent_frame_shape, requires_grad=True)
    video = m.decode(lat)
    assert video.shape == (2, 1, 4, 3, 32, 32)
    assert video.detach().min().item() >= 0.0 and video.detach().max().item() <= 1.0
    video.mean().backward()
    assert lat.grad is not None and lat.grad.abs().sum() > 0
    # encode takes the same layout back, at any multiple of the model's image size
    assert m.encode(torch.rand(2, 1, 3, 3, 64, 64)).shape == (2, 3, *m.latent_frame_shape)


def test_episode_windows_and_autoregressive_imagination():
    assert episode_windows(12, 5) == [(0, 5), (5, 10)]
    assert episode_windows(6, 5) == [(0, 5)]
    assert episode_windows(5, 5) == []
    assert episode_windows(8, 3, stride=1)[-1] == (4, 7)
    assert windows_needed(12, 5) == 3 and windows_needed(10, 5) == 2
    m = _model(window=3)
    B, T = 2, 7
    g = torch.Generator().manual_seed(6)
    first = torch.randn(B, 1, *m.latent_frame_shape, generator=g)
    actions = torch.rand(B, T, 1, generator=g)
    noise = torch.randn(B, 3, *m.noise_shape(), generator=g)
    lat = m.imagine(first, actions, noise)
    assert lat.shape == (B, T, *m.latent_frame_shape)
    # window 2 continues from the last frame that window 1 generated
    w1 = m.sample(noise[:, 0], m.context(first, actions[:, :3]))
    w2 = m.sample(noise[:, 1], m.context(w1[:, -1:], actions[:, 3:6]))
    assert torch.allclose(lat[:, :3], w1) and torch.allclose(lat[:, 3:6], w2)
    # the last, partial window repeats the last action and drops the extra frames
    padded = torch.cat([actions[:, 6:7]] * 3, dim=1)
    w3 = m.sample(noise[:, 2], m.context(w2[:, -1:], padded))
    assert torch.allclose(lat[:, 6:], w3[:, :1])
    with pytest.raises(ValueError, match="windows"):
        m.imagine(first, actions, noise[:, :2])
    # with grad=True the same imagination keeps a graph back to the noise
    n = noise.clone().requires_grad_(True)
    lat_g = m.imagine(first, actions, n, grad=True)
    assert torch.allclose(lat_g, lat, atol=1e-6)
    lat_g.sum().backward()
    assert n.grad.abs().sum() > 0


@pytest.mark.slow
def test_checkpoint_reloads_in_a_fresh_process_with_the_same_outputs(tmp_path):
    m = _model("unet")
    path = tmp_path / "model.pt"
    torch.save(m.checkpoint(), path)
    ctx = _ctx(m)
    noise = torch.randn(2, *m.noise_shape(ctx), generator=torch.Generator().manual_seed(7))
    torch.save({"hist": ctx.history, "act": ctx.actions, "noise": noise}, tmp_path / "inputs.pt")
    want = m.decode(m.sample(noise, ctx))
    code = (
        "import sys, torch\n"
        "from pipeline.world_models import load_world_model, WindowContext\n"
        f"m = load_world_model({str(tmp_path)!r})\n"
        f"d = torch.load({str(tmp_path / 'inputs.pt')!r})\n"
        "out = m.decode(m.sample(d['noise'], WindowContext(d['hist'], d['act'])))\n"
        f"torch.save(out, {str(tmp_path / 'out.pt')!r})\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    got = torch.load(tmp_path / "out.pt")
    assert torch.allclose(got, want, atol=1e-6)


@pytest.mark.reliability
def test_load_world_model_refuses_other_files(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_world_model(tmp_path / "junk.pt")
    torch.save({"format": "something/else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a world-model checkpoint"):
        load_world_model(tmp_path / "other.pt")
    torch.save(_model().checkpoint(), tmp_path / "m.pt")
    with pytest.raises(ValueError, match="not ctrl_world"):
        load_world_model(tmp_path / "m.pt", expect="ctrl_world")


def test_mean_head_shifts_the_window_and_to_x_inverts_to_latents():
    m = _model(mean_head=True)
    ctx = _ctx(m)
    x0 = torch.randn(2, *m.noise_shape(ctx), generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        lat = m.to_latents(x0, ctx)
        assert torch.allclose(m.to_x(lat, ctx), x0, atol=1e-5)
        # x0 = 0 lands on the mean head's prediction, not on the current frame
        centre = m.to_latents(torch.zeros_like(x0), ctx)
        assert torch.allclose(centre, ctx.history[:, -1:] + 0.5 * m.window_mean(ctx), atol=1e-6)
        assert (centre - ctx.history[:, -1:]).abs().max() > 1e-3
        # the residual is scaled: moving x0 by 1 moves the latent by delta_scale * residual_scale
        assert torch.allclose(m.to_latents(x0 + 1, ctx) - lat, torch.full_like(lat, 0.5 * 0.7), atol=1e-5)


def test_checkpoints_from_before_the_mean_head_still_load():
    m = _model()
    ckpt = m.checkpoint()
    ckpt["spec"].pop("mean_head")
    ckpt["state_dict"] = {k: v for k, v in ckpt["state_dict"].items() if k != "residual_scale"}
    again = TinyLatentDiffusion.from_checkpoint(ckpt)
    ctx = _ctx(m)
    noise = torch.randn(2, *m.noise_shape(ctx), generator=torch.Generator().manual_seed(2))
    assert again.mean_net is None and torch.equal(again.sample(noise, ctx), m.sample(noise, ctx))


def test_a_fourth_downsampling_keeps_64x64_frames_at_4x4_latents_and_old_checkpoints_load():
    torch.manual_seed(0)
    spec = TinySpec(image_size=64, window=3, denoiser_width=64, denoiser_blocks=2, vae_base_channels=8,
                    vae_downsamplings=4)
    m = TinyLatentDiffusion(spec).eval()
    assert m.latent_frame_shape == (4, 4, 4) and m.noise_dim(None) == 3 * 4 * 4 * 4
    frames = torch.rand(2, 3, 64, 64)
    z = m.encode(frames[:, None, None])
    assert z.shape == (2, 1, 4, 4, 4) and m.decode(z).shape == (2, 1, 1, 3, 64, 64)
    again = TinyLatentDiffusion.from_checkpoint(m.checkpoint())
    assert torch.equal(again.decode(z), m.decode(z))
    # a checkpoint written before the option has no such key and three downsamplings
    old = _model().checkpoint()
    old["spec"].pop("vae_downsamplings")
    assert TinyLatentDiffusion.from_checkpoint(old).latent_frame_shape == (4, 4, 4)


def test_vae_downsamplings_that_leave_no_latent_are_refused_and_the_default_keeps_stage_hashes():
    from pipeline.config import TinyLatentDiffusionConfig
    from pipeline.dag import _plain

    with pytest.raises(ValueError, match="vae_downsamplings=5 must be >= 2 and leave latent frames of at least 2x2"):
        TinyLatentDiffusionConfig(name="tiny_latent_diffusion", image_size=32, vae_downsamplings=5)
    assert "vae_downsamplings" not in _plain(TinyLatentDiffusionConfig(name="tiny_latent_diffusion"))
    assert _plain(TinyLatentDiffusionConfig(name="tiny_latent_diffusion", image_size=64,
                                            vae_downsamplings=4))["vae_downsamplings"] == 4


class _Gaussian(WorldModel):
    """x0 ~ N(mu, s^2 I) given the context, with its exact denoiser (the posterior mean)."""

    window = 1

    def __init__(self, s: float):
        super().__init__()
        self.s = s

    def noise_shape(self, context=None):
        return (64,)

    def sigmas(self, steps=None):
        return karras_sigmas(steps or 5, 0.002, 80.0, 7.0)

    def denoise(self, x, sigma, context):
        mu = context.history[:, -1]
        s2, v = self.s**2, sigma.reshape(-1, 1) ** 2
        return (s2 * x + v * mu) / (s2 + v)

    def to_latents(self, x0, context):
        return x0[:, None]

    def encode(self, video):
        raise NotImplementedError

    def decode(self, latents):
        raise NotImplementedError


@pytest.mark.parametrize("s", [0.3, 1.0, 3.0])
def test_five_step_euler_halves_the_spread_and_the_fitted_gain_restores_it(s):
    """With the exact denoiser of a Gaussian, 5-step Euler from sigma 80 keeps about half of the
    spread whatever its scale; the gain fitted against the converged ODE brings back s, and the
    samples stay centred on the conditional mean."""
    from pipeline.world_models.tiny import SPREAD_STEPS, fit_spread_gains

    m = _Gaussian(s)
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(4096, 1, 64, generator=g) * 5
    ctx = WindowContext(history=mu, actions=torch.zeros(4096, 1, 1))
    noise = torch.randn(4096, 64, generator=g)
    raw = m.sample_x0(noise, ctx, 5) - mu[:, 0]
    assert 0.4 * s < float(raw.std()) < 0.65 * s
    gains = fit_spread_gains(m, ctx, torch.Generator().manual_seed(1))
    gain5 = float(gains[SPREAD_STEPS.index(5)])
    assert bool((gains > 1).all()) and float(gains[-1]) < 1.1  # every few-step count shrinks; 50 nearly not
    m.spread_gain = lambda steps=None: gain5
    fixed = m.sample_x0(noise, ctx, 5) - mu[:, 0]
    assert float(fixed.std()) == pytest.approx(s, rel=0.03)
    assert float(fixed.mean(0).abs().max()) < 0.1 * s


def test_spread_gain_lookup_and_checkpoint_round_trip():
    from pipeline.world_models.tiny import SPREAD_REFERENCE_STEPS, SPREAD_STEPS

    m = _model()
    gains = m.spread_gains.tolist()
    assert m.spread_gain(5) == pytest.approx(gains[SPREAD_STEPS.index(5)])
    assert gains[SPREAD_STEPS.index(5)] < m.spread_gain(4) < gains[SPREAD_STEPS.index(3)]  # between its neighbours
    assert m.spread_gain(1) == 1.0 and m.spread_gain(2) == 1.0 and m.spread_gain(SPREAD_REFERENCE_STEPS) == 1.0
    m.spread_correction = False
    assert m.spread_gain(5) == 1.0
    m.spread_correction = True
    back = TinyLatentDiffusion.from_checkpoint(m.checkpoint())
    assert back.spread_correction and torch.equal(back.spread_gains, m.spread_gains)
    ctx = _ctx(m)
    noise = torch.randn(2, *m.noise_shape(ctx), generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(back.sample(noise, ctx), m.sample(noise, ctx))
    # a checkpoint from before the spread gains loads with the correction off
    old = m.checkpoint()
    del old["state_dict"]["spread_gains"]
    old["spec"].pop("spread_correction")
    assert TinyLatentDiffusion.from_checkpoint(old).spread_gain(5) == 1.0


@pytest.mark.parametrize("window", [1, 3])
def test_position_spread_ratio_is_none_where_one_frame_windows_leave_the_position_no_spread(window):
    """A flip turns the heading only: after a one-frame window the true position has no spread,
    and the ratio to it (once about 5e9, 2026-12-21) is reported as missing, not as a number."""
    import numpy as np

    from pipeline.config import SimConfig
    from pipeline.data.frames import Frames
    from pipeline.sim.render import render
    from pipeline.world_models import metrics as M

    sim = SimConfig(image_size=32)
    n = 12
    state = np.zeros((n, 3), np.float32)
    state[:, 0] = np.linspace(-0.8, 0.2, n)
    state[:, 1] = 0.6
    images = render(state, sim.params(), size=32)
    frames = Frames(images=images, state=state, action=np.full((n, 1), sim.max_omega, np.float32),
                    episode_index=np.zeros(n, np.int64), index=np.arange(n), starts=np.array([0]),
                    lengths=np.array([n]), fps=10)
    m = M.coverage(_model(window=window), frames, np.array([0]), sim, seed=0, pairs=4, samples=8)
    assert m["pairs"] == 4 and m["heading_std_true"] > 0
    if window == 1:
        assert m["position_std_true"] < M.MIN_TRUE_POSITION_STD and m["position_spread_ratio"] is None
        assert m["position_spread_ratio_median_pair"] is None
    else:
        assert m["position_std_true"] > 1e-3
        assert m["position_spread_ratio"] == pytest.approx(m["position_std_model"] / m["position_std_true"])
        assert m["position_spread_ratio_median_pair"] is not None and m["position_spread_ratio_median_pair"] >= 0


def test_profile_paper_builds_the_papers_dubins_world_model():
    """``profile=paper`` is Appendix D's table: 128x128 frames, H = 1, the UNet denoiser, batch
    128, lr 1e-4; the noise of one step is the paper's 1,024 (16x16x4 latents)."""
    from pipeline.compose import compose

    cfg = compose(["profile=paper", "log.wandb=disabled"])
    wm = cfg.world_model
    assert (wm.image_size, wm.window, wm.denoiser_arch, wm.denoiser_hidden) == (128, 1, "unet", [32, 64, 128])
    assert (wm.train.batch_size, wm.train.denoiser_batch_size, wm.train.lr) == (128, 128, 1e-4)
    assert (wm.sampling_steps, wm.sigma_min, wm.sigma_max, wm.rho) == (5, 0.002, 80.0, 7.0)
    assert (cfg.sim.image_size, cfg.simulate.wm_train_episodes, cfg.simulate.detection_pairs) == (128, 4000, 5000)
    spec = TinySpec.from_config(wm, action_dim=1, action_scale=cfg.sim.max_omega, bound=cfg.sim.bound)
    m = TinyLatentDiffusion(spec)
    assert m.noise_shape() == (1, 4, 16, 16) and m.noise_dim(None) == 1024


def test_profile_fidelity_keeps_the_measured_tables_settings_and_default_only_measures_less():
    """``profile=fidelity`` holds the settings every measured table of docs/results.md dated before
    2026-12-22 ran at (then ``profile=default``): a changed schema default would silently make
    them irreproducible. ``profile=default`` trains the same world model and critic on the same
    data and steers the same way (so its labels and policy are fidelity's); it only measures with
    fewer detection pairs, coverage samples and nominal imaginations per demo, and skips the learned
    state reader."""
    from dataclasses import asdict

    from pipeline.compose import compose
    from pipeline.dag import get_stage, stage_config

    fid = compose(["profile=fidelity", "log.wandb=disabled"])
    dflt = compose(["log.wandb=disabled"])
    assert (fid.profile_name, dflt.profile_name) == ("fidelity", "default")
    s, t = fid.simulate, fid.world_model.train
    assert (s.wm_train_episodes, s.wm_train_horizon, s.demos_robust, s.demos_risky, s.robust_max_p_collision,
            s.detection_pairs, s.mc_samples) == (1000, 50, 20, 20, 0.02, 500, 2000)
    assert (t.vae_steps, t.reader_steps, t.mean_steps, t.denoiser_steps, t.batch_size, t.denoiser_batch_size,
            t.motion_dropout) == (3000, 900, 9000, 3000, 32, 256, 0.5)
    assert (fid.world_model.window, fid.world_model.image_size, fid.world_model.motion_context) == (5, 32, True)
    assert (fid.world_model.eval.coverage_samples, fid.critic.train.steps, fid.steering.fail_prob_samples) == (64, 1500, 64)
    assert (dflt.simulate.detection_pairs, dflt.world_model.eval.coverage_samples, dflt.steering.fail_prob_samples) == (200, 32, 16)
    assert (dflt.world_model.eval.detection_pairs, fid.world_model.eval.detection_pairs) == (50, 100)
    assert dflt.world_model.eval.detection_pairs <= dflt.simulate.detection_pairs
    # everything that trains or labels is fidelity's: the same config of train_world_model, train_critic
    # (the world model's train section), steer's optimiser, label and finetune,
    # but the learned state reader, a diagnostic whose skipping leaves every other weight as it was
    # (test_untrained_reader_leaves_every_other_weight_as_training_it_does)
    assert {**asdict(dflt.world_model.train), "reader": True} == asdict(fid.world_model.train)
    assert (dflt.world_model.train.reader, fid.world_model.train.reader) == (False, True)
    assert asdict(dflt.critic) == asdict(fid.critic)
    for section in ("sim", "policy", "weighting", "label"):
        assert asdict(getattr(dflt, section)) == asdict(getattr(fid, section)), section
    assert {**asdict(dflt.steering), "fail_prob_samples": 0} == {**asdict(fid.steering), "fail_prob_samples": 0}
    for name in ("label", "finetune", "evaluate"):
        assert stage_config(get_stage(name), dflt) == stage_config(get_stage(name), fid), name


def test_profile_precise_is_the_default_with_four_times_the_autoencoder_frames():
    """``profile=precise`` differs from ``profile=default`` in ``vae_steps`` (6,000 against
    3,000), the autoencoder's ``batch_size`` (64 against 32) and the spread metrics' sizes (256
    windows x 64 noises against 32 x 32), and in the demos' imaginations the steer stage measures
    with (``steering.fail_prob_samples`` 64 against 16): only the stages that read the world
    model's or the steering's config see it (the critic retrains on the new model's
    reconstructions through its input), so a precise run and a default one share their
    ``simulate`` and compare their labels on the same demos."""
    from dataclasses import asdict

    from pipeline.compose import compose
    from pipeline.dag import PIPELINE_ORDER, get_stage, stage_config

    dflt = compose(["log.wandb=disabled"])
    pre = compose(["profile=precise", "log.wandb=disabled"])
    assert (pre.profile_name, pre.world_model.train.vae_steps, dflt.world_model.train.vae_steps) == ("precise", 6000, 3000)
    assert (pre.world_model.train.batch_size, dflt.world_model.train.batch_size) == (64, 32)
    assert {**asdict(pre.world_model.train), "vae_steps": 3000, "batch_size": 32} == asdict(dflt.world_model.train)
    assert (pre.world_model.eval.coverage_pairs, pre.world_model.eval.coverage_samples) == (256, 64)
    assert {**asdict(pre.world_model.eval), "coverage_pairs": 32, "coverage_samples": 32} == asdict(dflt.world_model.eval)
    assert (pre.steering.fail_prob_samples, dflt.steering.fail_prob_samples) == (64, 16)
    assert {**asdict(pre.steering), "fail_prob_samples": 16} == asdict(dflt.steering)
    differs = {name for name in [*PIPELINE_ORDER, "detect"]
               if stage_config(get_stage(name), pre) != stage_config(get_stage(name), dflt)}
    assert differs == {"train_world_model", "steer", "detect"}


def _rollout_trainer(K: int, tmp_path, motion_context: bool = False):
    """A trainer over two synthetic episodes (13 and 6 frames) with latents set directly."""
    import numpy as np

    from pipeline.config import WorldModelTrainConfig
    from pipeline.data.frames import Frames
    from pipeline.world_models.train_tiny import TinyTrainer, make_train_data

    g = torch.Generator().manual_seed(3)
    lengths = np.array([13, 6])
    n = int(lengths.sum())
    frames = Frames(images=np.zeros((n, 32, 32, 3), np.uint8), state=np.zeros((n, 3), np.float32),
                    action=(torch.rand(n, 1, generator=g).numpy() * 2 - 1).astype(np.float32),
                    episode_index=np.repeat([0, 1], lengths), index=np.arange(n), starts=np.array([0, 13]),
                    lengths=lengths, fps=10)
    m = _model(window=3, mean_head=True)
    if motion_context:
        from dataclasses import replace

        torch.manual_seed(0)
        m = TinyLatentDiffusion(replace(m.spec, motion_context=True)).eval()
    data = make_train_data(frames, np.array([0, 1]), 3, rollout_windows=K, motion_context=motion_context)
    tr = TinyTrainer(m, data, WorldModelTrainConfig(mean_rollout_windows=K), seed=0, resume_dir=tmp_path,
                     progress=False)
    tr.latents = torch.randn(n, *m.latent_frame_shape, generator=g)
    return tr, data


def test_mean_rollout_loss_conditions_each_window_on_the_heads_own_last_frame(tmp_path):
    """``world_model.train.mean_rollout_windows``: window k + 1 of the rollout is conditioned on the
    last frame the head predicted in window k (not the recorded one), with the gradient through it;
    one window is the recorded-context loss; its starts leave room for K windows in one episode."""
    import torch.nn.functional as F

    tr, data = _rollout_trainer(3, tmp_path)
    m, Z, A = tr.model, tr.latents, data.actions
    # starts with 3 x 3 frames after them inside one episode: rows 0..3 of episode 0 only
    assert data.rollout_starts.tolist() == [0, 1, 2, 3]
    assert _rollout_trainer(1, tmp_path)[1].rollout_starts is None

    r = torch.tensor([0, 2, 3])
    ctx, fut = tr._windows(r)
    one = F.mse_loss(m.window_mean(ctx), (fut - ctx.history[:, -1:]) / m.delta_scale)
    assert tr._mean_rollout_loss(r, 1).item() == pytest.approx(one.item(), rel=1e-6)

    # by hand: window 2 from the predicted frame 3 of window 1
    def acts(k):
        return A[(r + 3 * k)[:, None] + torch.arange(3)[None]]

    def err(p, k):
        return (((p - Z[(r + 3 * k)[:, None] + torch.arange(1, 4)[None]]) / m.delta_scale) ** 2).mean()

    pred1 = Z[r][:, None] + m.delta_scale * m.window_mean(m.context(Z[r][:, None], acts(0)))
    pred2 = pred1[:, -1:] + m.delta_scale * m.window_mean(m.context(pred1[:, -1:], acts(1)))
    by_hand = (err(pred1, 0) + err(pred2, 1)) / 2
    assert tr._mean_rollout_loss(r, 2).item() == pytest.approx(by_hand.item(), rel=1e-5)
    recorded = Z[r + 3][:, None]  # what a recorded-context loss would condition window 2 on
    pred2_rec = recorded + m.delta_scale * m.window_mean(m.context(recorded, acts(1)))
    assert abs(err(pred2_rec, 1).item() - err(pred2, 1).item()) > 1e-4

    # back-propagated through the rollout: window 2's loss reaches the head through window 1's frame
    def grads(loss):
        return torch.cat([g.flatten() for g in torch.autograd.grad(loss, list(m.mean_net.parameters()),
                                                                    retain_graph=True)])

    detached = pred1[:, -1:].detach()
    pred2_det = detached + m.delta_scale * m.window_mean(m.context(detached, acts(1)))
    g = grads(tr._mean_rollout_loss(r, 2))
    assert torch.allclose(g, grads(by_hand), rtol=1e-4, atol=1e-7)
    assert (g - grads((err(pred1, 0) + err(pred2_det, 1)) / 2)).abs().max() > 1e-6


def test_mean_rollout_training_logs_both_losses_and_too_long_a_rollout_is_refused(tmp_path):
    tr, _ = _rollout_trainer(3, tmp_path)
    logged: list[dict] = []
    tr.on_log = lambda metrics, step: logged.append(metrics)
    tr.s.mean_steps = 3
    before = [p.detach().clone() for p in tr.model.mean_net.parameters()]
    tr._train_mean()
    assert logged and {"mean/mse", "mean/rollout_mse"} <= set(logged[-1])
    assert logged[-1]["mean/rollout_mse"] != logged[-1]["mean/mse"]
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.model.mean_net.parameters()))
    with pytest.raises(ValueError, match="lower world_model.train.mean_rollout_windows"):
        _rollout_trainer(5, tmp_path)[0]._train_mean()
    from pipeline.config import WorldModelTrainConfig

    with pytest.raises(ValueError, match="mean_rollout_windows must be >= 1"):
        WorldModelTrainConfig(mean_rollout_windows=0)


@pytest.mark.parametrize("arch", ["mlp", "unet"])
def test_motion_context_conditions_each_window_on_the_frame_one_window_earlier(arch):
    """``world_model.motion_context``: window k + 1 sees window k's first and last frames; the first
    window, with one frame, sees it twice; the default keeps the one-frame networks (same shapes,
    so the default's checkpoints and bits are unchanged) and older checkpoints load without it."""
    from dataclasses import replace

    plain = _model(arch, mean_head=True)
    torch.manual_seed(0)
    m = TinyLatentDiffusion(replace(plain.spec, motion_context=True))
    assert not plain.spec.motion_context
    assert sum(p.numel() for p in m.parameters()) > sum(p.numel() for p in plain.parameters())
    torch.nn.init.normal_(m.denoiser.out.weight, std=0.2)
    m.delta_scale.fill_(0.5)
    m.eval()
    g = torch.Generator().manual_seed(6)
    B, T = 2, 7
    first = torch.randn(B, 1, *m.latent_frame_shape, generator=g)
    actions = torch.rand(B, T, 1, generator=g)
    noise = torch.randn(B, 3, *m.noise_shape(), generator=g)
    lat = m.imagine(first, actions, noise)
    # window 1: the first frame twice; window 2: (first frame, window 1's last); window 3: (w1's, w2's last)
    w1 = m.sample(noise[:, 0], m.context(torch.cat([first, first], 1), actions[:, :3]))
    assert torch.allclose(m.sample(noise[:, 0], m.context(first, actions[:, :3])), w1)
    w2 = m.sample(noise[:, 1], m.context(torch.cat([first, w1[:, -1:]], 1), actions[:, 3:6]))
    w3 = m.sample(noise[:, 2], m.context(torch.cat([w1[:, -1:], w2[:, -1:]], 1), actions[:, 6:7].expand(-1, 3, -1)))
    assert torch.allclose(lat[:, :3], w1, atol=1e-6) and torch.allclose(lat[:, 3:6], w2, atol=1e-6)
    assert torch.allclose(lat[:, 6:], w3[:, :1], atol=1e-6)
    # the earlier frame matters: another one changes the window (the plain model ignores it)
    ctx_a = m.context(torch.cat([first, w1[:, -1:]], 1), actions[:, 3:6])
    ctx_b = m.context(torch.cat([torch.randn_like(first), w1[:, -1:]], 1), actions[:, 3:6])
    assert (m.window_mean(ctx_a) - m.window_mean(ctx_b)).abs().max() > 1e-4
    assert (m.sample(noise[:, 1], ctx_a) - m.sample(noise[:, 1], ctx_b)).abs().max() > 1e-4
    assert torch.allclose(plain.sample(noise[:, 1], plain.context(torch.cat([first, w1[:, -1:]], 1), actions[:, 3:6])),
                          plain.sample(noise[:, 1], plain.context(w1[:, -1:], actions[:, 3:6])))
    # gradients reach the noise of window 1 through both frames of window 2's history
    n = noise.clone().requires_grad_(True)
    lat_g = m.imagine(first, actions, n, grad=True)
    assert torch.allclose(lat_g, lat, atol=1e-5)
    lat_g[:, 3:6].sum().backward()
    assert n.grad[:, 0].abs().sum() > 0
    # a checkpoint round trip keeps it; one written before the field loads as the one-frame model
    again = TinyLatentDiffusion.from_checkpoint(m.checkpoint())
    assert again.spec.motion_context and torch.equal(again.sample(noise[:, 1], ctx_a), m.sample(noise[:, 1], ctx_a))
    old = plain.checkpoint()
    old["spec"].pop("motion_context")
    assert not TinyLatentDiffusion.from_checkpoint(old).spec.motion_context


def test_motion_context_training_windows_see_the_recorded_frame_one_window_earlier(tmp_path):
    """The trainer's history of a window at row s: the row H earlier in its episode, the row
    itself within the first H frames (as the imagination's first window); the rollout loss feeds
    the head's own last frames forward as both; the option is on by default and always in the
    stage config."""
    import numpy as np

    from pipeline.config import TinyLatentDiffusionConfig, WorldModelTrainConfig
    from pipeline.dag import _plain

    tr, data = _rollout_trainer(2, tmp_path, motion_context=True)
    m, Z = tr.model, tr.latents
    prev = data.previous_rows
    # episode 0: rows 0..12, episode 1: rows 13..18; H = 3
    assert prev[:3].tolist() == [0, 1, 2] and prev[3:13].tolist() == list(range(10))
    assert prev[13:].tolist() == [13, 14, 15, 13, 14, 15]
    r = torch.tensor([1, 7, 14])
    ctx, _ = tr._windows(r)
    assert ctx.history.shape[1] == 2
    assert torch.equal(ctx.history[:, 0], Z[torch.tensor([1, 4, 14])]) and torch.equal(ctx.history[:, 1], Z[r])
    # rollout window 2 is conditioned on (window 1's first frame, the head's last frame of window 1)
    rs = torch.tensor([0, 3])
    A = data.actions

    def acts(k):
        return A[(rs + 3 * k)[:, None] + torch.arange(3)[None]]

    h1 = tr._history(rs)
    pred1 = Z[rs][:, None] + m.delta_scale * m.window_mean(m.context(h1, acts(0)))
    h2 = torch.cat([Z[rs][:, None], pred1[:, -1:]], 1)
    pred2 = pred1[:, -1:] + m.delta_scale * m.window_mean(m.context(h2, acts(1)))

    def err(p, k):
        return (((p - Z[(rs + 3 * k)[:, None] + torch.arange(1, 4)[None]]) / m.delta_scale) ** 2).mean()

    assert tr._mean_rollout_loss(rs, 2).item() == pytest.approx(((err(pred1, 0) + err(pred2, 1)) / 2).item(), rel=1e-5)
    # the one-frame trainer has no previous rows, and refuses a motion-context model without them
    plain_tr, plain_data = _rollout_trainer(2, tmp_path)
    assert plain_data.previous_rows is None and plain_tr._history(r).shape[1] == 1
    plain_tr.model.spec.motion_context = True
    with pytest.raises(ValueError, match="previous_rows"):
        plain_tr._history(r)
    assert np.all(prev.numpy() <= np.arange(len(prev)))
    # motion_dropout: that share of the windows sees its own frame twice; none without motion_context,
    # where the trainer's generator is not drawn from (the default's batches stay as they were)
    rr = torch.arange(3, 10).repeat(40)
    h = tr._history(rr, 0.5)
    own = (h[:, 0] == h[:, 1]).flatten(1).all(1).float().mean().item()
    assert 0.35 < own < 0.65 and torch.equal(tr._history(rr, 1.0)[:, 0], Z[rr])
    plain_tr.model.spec.motion_context = False
    before = plain_tr.gen.get_state()
    assert plain_tr._history(rr, 0.5).shape[1] == 1 and torch.equal(plain_tr.gen.get_state(), before)
    with pytest.raises(ValueError, match="motion_dropout must be in"):
        WorldModelTrainConfig(motion_dropout=1.5)
    # on by default, and always in the stage config: a run directory trained before it (whose
    # config has no such key) retrains, and the one-frame model stays one override away
    assert _plain(TinyLatentDiffusionConfig(name="tiny_latent_diffusion"))["motion_context"] is True
    one_frame = TinyLatentDiffusionConfig(name="tiny_latent_diffusion", motion_context=False)
    assert _plain(one_frame)["motion_context"] is False
    assert "motion_dropout" not in _plain(WorldModelTrainConfig())


def test_context_noise_perturbs_the_history_the_window_continues_from(tmp_path):
    """``world_model.train.context_noise`` (history noise augmentation): every training window's
    history frames, the one its change starts from included, get Gaussian noise of a std drawn per
    window (``context_noise * |N(0, 1)|``); the targets stay the recorded frames, so the mean head
    and the denoiser learn to continue from (and correct) frames off the encoder's. At 0 nothing
    is drawn from the trainer's generator and the windows are the recorded ones."""
    import math

    from pipeline.config import WorldModelTrainConfig
    from pipeline.dag import _plain

    tr, data = _rollout_trainer(1, tmp_path, motion_context=True)
    Z = tr.latents
    r = torch.arange(3, 10).repeat(300)
    before = tr.gen.get_state()
    clean, fut = tr._windows(r)
    assert torch.equal(tr.gen.get_state(), before)
    noisy, fut_n = tr._windows(r, noise=0.2)
    assert not torch.equal(tr.gen.get_state(), before)
    assert torch.equal(fut_n, fut) and torch.equal(fut, Z[r[:, None] + torch.arange(1, 4)[None]])
    assert torch.equal(noisy.actions, clean.actions)
    added = (noisy.history - clean.history).flatten(1)  # (B, 2 frames x latent)
    per_window = added.std(dim=1)
    # the level is 0.2 |N(0, 1)|: mean 0.2 sqrt(2 / pi), and it differs from window to window
    assert per_window.mean().item() == pytest.approx(0.2 * math.sqrt(2 / math.pi), rel=0.1)
    assert per_window.std().item() > 0.08
    # both history frames carry it, and one level per window: the two frames' noise stds agree
    half = added.shape[1] // 2
    a, b = added[:, :half].std(1), added[:, half:].std(1)
    assert torch.corrcoef(torch.stack([a, b]))[0, 1].item() > 0.8
    # the frame the window's change starts from (its base) is noised too, so the change the mean
    # head learns, recorded future minus that frame, undoes the noise
    assert (b > 0.01).float().mean().item() > 0.9
    with pytest.raises(ValueError, match="context_noise must be >= 0"):
        WorldModelTrainConfig(context_noise=-0.1)
    assert "context_noise" not in _plain(WorldModelTrainConfig())
    assert _plain(WorldModelTrainConfig(context_noise=0.1))["context_noise"] == 0.1


def _two_random_episodes():
    """Two episodes (14 and 12 frames) of random 32x32 frames, states and actions: training data
    for the trainer's phases, where only the draws matter."""
    import numpy as np

    from pipeline.data.frames import Frames

    g = torch.Generator().manual_seed(5)
    lengths = np.array([14, 12])
    n = int(lengths.sum())
    return Frames(images=(torch.rand(n, 32, 32, 3, generator=g) * 255).to(torch.uint8).numpy(),
                  state=(torch.rand(n, 3, generator=g).numpy() - 0.5).astype(np.float32),
                  action=(torch.rand(n, 1, generator=g).numpy() * 2 - 1).astype(np.float32),
                  episode_index=np.repeat([0, 1], lengths), index=np.arange(n), starts=np.array([0, 14]),
                  lengths=lengths, fps=10)


def test_untrained_reader_leaves_every_other_weight_as_training_it_does(tmp_path):
    """``world_model.train.reader=false`` (``profile=default``) skips the learned state reader, which
    only ``learned_reader_error_real_frames`` reads: its phase still draws its batches, so the VAE,
    mean head, denoiser and every statistic come out equal to a run that trains it, tensor for
    tensor; the reader keeps its initial weights, the checkpoint says so and the metric is None."""
    from dataclasses import replace

    import numpy as np

    from pipeline.compose import compose
    from pipeline.config import WorldModelTrainConfig
    from pipeline.dag import _plain
    from pipeline.world_models.metrics import position_errors
    from pipeline.world_models.train_tiny import TinyTrainer, make_train_data

    frames = _two_random_episodes()
    data = make_train_data(frames, np.array([0, 1]), 3, motion_context=True)
    base = WorldModelTrainConfig(vae_steps=3, reader_steps=4, mean_steps=3, denoiser_steps=3, batch_size=4,
                                 denoiser_batch_size=8, checkpoint_every=100, spread_windows=4)

    def train(reader: bool, where: str):
        m = _model(window=3, mean_head=True, motion_context=True).train()  # spread correction on
        init = {k: v.clone() for k, v in m.reader.state_dict().items()}
        tr = TinyTrainer(m, data, replace(base, reader=reader), seed=0, resume_dir=tmp_path / where, progress=False)
        tr.train()
        return m.eval(), init

    on, _ = train(True, "on")
    off, init = train(False, "off")
    a, b = on.state_dict(), off.state_dict()
    assert a.keys() == b.keys()
    reader_keys = {k for k in a if k.startswith("reader.")}
    assert reader_keys and all(torch.equal(a[k], b[k]) for k in a if k not in reader_keys)
    assert all(torch.equal(b[k], init[k.removeprefix("reader.")]) for k in reader_keys)
    assert any(not torch.equal(a[k], b[k]) for k in reader_keys)  # the reader did train in the other run
    assert (on.reader_trained, off.reader_trained) == (True, False)
    again = TinyLatentDiffusion.from_checkpoint(off.checkpoint())
    assert again.reader_trained is False
    legacy = {k: v for k, v in on.checkpoint().items() if k != "reader_trained"}  # written before the option
    assert TinyLatentDiffusion.from_checkpoint(legacy).reader_trained is True
    sim = compose(["log.wandb=disabled"]).sim
    held = np.array([0, 1])
    got_on = position_errors(on, frames, held, sim, seed=0, open_loop=4, samples=1)
    got_off = position_errors(off, frames, held, sim, seed=0, open_loop=4, samples=1)
    assert got_on["learned_reader_error_real_frames"] > 0 and got_off["learned_reader_error_real_frames"] is None
    assert got_on["window_position_error"] == got_off["window_position_error"]
    # profile=default skips it; fidelity (the measured tables) trains it, and at its default the
    # option stays out of the stage config (run directories from before it keep their stages)
    assert (compose(["log.wandb=disabled"]).world_model.train.reader,
            compose(["profile=fidelity", "log.wandb=disabled"]).world_model.train.reader) == (False, True)
    assert "reader" not in _plain(WorldModelTrainConfig())


def test_mean_state_weight_adds_the_state_heads_read_of_the_predicted_frames(tmp_path):
    """``world_model.train.mean_state_weight``: the mean head's loss gains the frozen state head's
    read of its predicted frames against the recorded frames' states (heading weighted 4x). The state
    head is not trained by it (its weights stay, and it trains again afterwards where asked); the
    batches are the ones the latent loss alone draws."""
    import copy
    from dataclasses import replace

    from pipeline.config import WorldModelTrainConfig
    from pipeline.dag import _plain
    from pipeline.world_models.tiny import state_targets
    from pipeline.world_models.train_tiny import HEADING_WEIGHT

    tr, data = _rollout_trainer(1, tmp_path, motion_context=True)
    g = torch.Generator().manual_seed(5)
    state = torch.rand(len(data.targets), 3, generator=g) * 2 - 1
    data.targets = state_targets(state)
    m = tr.model
    r = torch.tensor([0, 4, 13])
    pred = torch.randn(3, 3, *m.latent_frame_shape, generator=g)
    with torch.no_grad():
        read = torch.stack([m.state_head(m._unnorm(pred[:, k])) for k in range(3)], 1)
        target = data.targets[r[:, None] + torch.arange(1, 4)[None]]
        want = ((read - target) ** 2 * HEADING_WEIGHT).mean()
    assert tr._predicted_state_loss(pred, r).item() == pytest.approx(want.item(), rel=1e-5)

    def train(weight: float):
        t, d = _rollout_trainer(1, tmp_path / str(weight), motion_context=True)
        d.targets = data.targets
        t.s = replace(t.s, mean_steps=4, mean_state_weight=weight)
        logs = []
        t.on_log = lambda metrics, step: logs.append(metrics)
        head = copy.deepcopy(t.model.state_head.state_dict())
        t._train_mean()
        for k, v in t.model.state_head.state_dict().items():
            assert torch.equal(v, head[k]), k
        # frozen while it read the predicted frames (no gradient reached it: without the option the
        # conditioning's read of the current frame leaves one, unused); trainable again afterwards
        assert all((p.grad is None or weight == 0) and p.requires_grad for p in t.model.state_head.parameters())
        return t, logs

    plain, plain_logs = train(0.0)
    stated, stated_logs = train(1.0)
    assert torch.equal(plain.gen.get_state(), stated.gen.get_state())  # the same batches
    moved = [not torch.equal(a, b) for a, b in zip(plain.model.mean_net.parameters(), stated.model.mean_net.parameters())]
    assert any(moved)
    assert all("mean/state_mse" not in x for x in plain_logs)
    assert any("mean/state_mse" in x for x in stated_logs)
    with pytest.raises(ValueError, match="mean_state_weight must be >= 0"):
        WorldModelTrainConfig(mean_state_weight=-1.0)
    assert "mean_state_weight" not in _plain(WorldModelTrainConfig())
    assert _plain(WorldModelTrainConfig(mean_state_weight=1.0))["mean_state_weight"] == 1.0


def test_own_frame_history_conditions_every_window_on_its_own_first_frame_alone(monkeypatch):
    """bench/deterministic_drift.py --own-frame-history: a motion-context model's windows after the
    first see the window before's last frame twice, as the first window sees its first frame: the
    same first window, other later ones; a one-frame model is refused."""
    from conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "bench"))
    from deterministic_drift import own_frame_history

    m = _model(mean_head=True, motion_context=True)
    g = torch.Generator().manual_seed(2)
    first, acts = torch.randn(2, 1, *m.latent_frame_shape, generator=g), torch.randn(2, 9, 1, generator=g)
    noise = torch.randn(2, 3, *m.noise_shape(), generator=g)
    with torch.no_grad():
        both = m.imagine(first, acts, noise)
        own = own_frame_history(m).imagine(first, acts, noise)
        # by hand: window k + 1 on window k's last frame alone
        hist, want = first, []
        for k in range(3):
            lat = m.sample(noise[:, k], m.context(hist, acts[:, 3 * k:3 * k + 3]))
            want.append(lat)
            hist = lat[:, -1:]
    assert torch.allclose(own, torch.cat(want, 1), atol=1e-6)
    assert torch.allclose(own[:, :3], both[:, :3], atol=1e-6) and not torch.allclose(own[:, 3:], both[:, 3:], atol=1e-4)
    with pytest.raises(SystemExit, match="no motion context"):
        own_frame_history(_model(mean_head=True))


def test_motion_actions_condition_each_window_on_the_actions_of_the_window_before(tmp_path):
    """``world_model.motion_actions``: a motion-context model also sees the window before's actions.
    The first window (a history of frames alone) has zeros there, as the training windows whose
    earlier frame is their own; every later window gets the actions its history carries
    (:class:`TinyHistory`), in imagination as in training; off, nothing changes."""
    from dataclasses import replace

    from pipeline.config import TinyLatentDiffusionConfig
    from pipeline.dag import _plain
    from pipeline.world_models.tiny import TinyContext, TinyHistory

    base = _model(mean_head=True, motion_context=True, motion_actions=False)
    torch.manual_seed(1)
    m = TinyLatentDiffusion(replace(base.spec, motion_actions=True)).eval()
    torch.nn.init.normal_(m.denoiser.out.weight, std=0.2)
    m.delta_scale.fill_(0.5)
    g = torch.Generator().manual_seed(4)
    first, acts = torch.randn(2, 1, *m.latent_frame_shape, generator=g), torch.randn(2, 9, 1, generator=g)
    noise = torch.randn(2, 3, *m.noise_shape(), generator=g)
    ctx = m.context(first, acts[:, :3])
    assert isinstance(ctx, TinyContext) and torch.equal(ctx.previous_actions, torch.zeros(2, 3, 1))
    with torch.no_grad():
        out = m.imagine(first, acts, noise)
        hist, want = first, []
        for k in range(3):
            lat = m.sample(noise[:, k], m.context(hist, acts[:, 3 * k:3 * k + 3]))
            want.append(lat)
            hist = m.next_history(hist, lat, acts[:, 3 * k:3 * k + 3])
            assert isinstance(hist, TinyHistory) and torch.equal(hist.actions, acts[:, 3 * k:3 * k + 3])
            assert hist.latents.shape[1] == 2 and torch.equal(hist.detach().latents, hist.latents)
        assert torch.allclose(out, torch.cat(want, 1), atol=1e-6)
        # the earlier window's actions reach the window: other actions there, another window
        two = torch.cat([first, first + 0.3], 1)
        a = m.window_mean(m.context(TinyHistory(two, acts[:, :3]), acts[:, 3:6]))
        b = m.window_mean(m.context(TinyHistory(two, -acts[:, :3]), acts[:, 3:6]))
        assert not torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="needs the window's actions"):
        m.next_history(first, out[:, :3])
    # the model without it keeps frames as its history and WindowContext as its context
    assert type(base.context(first, acts[:, :3])) is WindowContext
    assert torch.is_tensor(base.next_history(first, out[:, :3], acts[:, :3]))
    # the checkpoint keeps it; a checkpoint written before it rebuilds without it
    again = TinyLatentDiffusion.from_checkpoint(m.checkpoint())
    assert again.spec.motion_actions
    old = base.checkpoint()
    old["spec"].pop("motion_actions")
    assert not TinyLatentDiffusion.from_checkpoint(old).spec.motion_actions
    assert not TinySpec(motion_context=False, motion_actions=True).motion_actions  # (a motion-context model's)
    # on by default (in every stage config); a config without motion context builds a spec without them
    cfg = TinyLatentDiffusionConfig(name="tiny_latent_diffusion")
    assert cfg.motion_actions and _plain(cfg)["motion_actions"] is True
    spec = TinySpec.from_config(TinyLatentDiffusionConfig(name="tiny_latent_diffusion", motion_context=False))
    assert not spec.motion_actions and not spec.motion_context
    assert TinySpec.from_config(cfg).motion_actions


def test_training_windows_carry_the_recorded_earlier_windows_actions(tmp_path):
    """With ``motion_actions`` a training window's context holds the recorded actions of the window
    before (the rows ``H`` earlier), zeros where its earlier frame is its own (an episode's first
    frames, and the ``motion_dropout`` share); its frames and targets are those without it."""
    from dataclasses import replace

    from pipeline.world_models.tiny import TinyContext

    tr, data = _rollout_trainer(1, tmp_path, motion_context=True)
    torch.manual_seed(0)
    tr.model = TinyLatentDiffusion(replace(tr.model.spec, motion_actions=True)).eval()
    m, A = tr.model, data.actions
    r = torch.tensor([1, 3, 7, 13, 15])  # episode 0 rows 1 (no earlier window), 3, 7; episode 1 rows 0, 2 (none)
    ctx, fut = tr._windows(r)
    assert isinstance(ctx, TinyContext)
    want = torch.stack([torch.zeros(3, 1), A[0:3], A[4:7], torch.zeros(3, 1), torch.zeros(3, 1)]) / m.spec.action_scale
    assert torch.allclose(ctx.previous_actions, want)
    assert torch.equal(fut, tr.latents[r[:, None] + torch.arange(1, 4)[None]])
    own, _ = tr._windows(r, dropout=1.0)
    assert torch.equal(own.previous_actions, torch.zeros(5, 3, 1))
    # the rollout loss runs through the model's own history
    assert torch.isfinite(tr._mean_rollout_loss(torch.tensor([0, 1]), 2))


def test_first_window_head_gives_the_first_windows_mean_and_trains_on_own_frame_windows(tmp_path):
    """``world_model.first_window_head``: a window with one frame (a one-frame history, or its own
    frame twice, as training gives it) takes its mean from the first window's head, every other
    window from the motion-context head. Training it draws from a generator of its own and leaves
    the motion-context head as a model without it trains it; the checkpoint keeps it."""
    from dataclasses import replace

    from pipeline.config import WorldModelTrainConfig
    from pipeline.world_models.tiny import TinyHistory, first_windows
    from pipeline.world_models.train_tiny import TinyTrainer

    tr, data = _rollout_trainer(1, tmp_path / "a", motion_context=True)
    plain = TinyLatentDiffusion(replace(tr.model.spec, motion_actions=True)).eval()
    torch.manual_seed(5)
    m = TinyLatentDiffusion(replace(plain.spec, first_window_head=True)).eval()
    missing, unexpected = m.load_state_dict(plain.state_dict(), strict=False)  # the same weights but its own head
    assert not unexpected and missing and all(k.startswith("first_mean_net.") for k in missing)
    assert m.first_mean_net is not None and plain.first_mean_net is None
    g = torch.Generator().manual_seed(2)
    cur = torch.randn(3, 1, *m.latent_frame_shape, generator=g)
    acts = torch.randn(3, 3, 1, generator=g)
    two = torch.cat([cur + torch.tensor([0.0, 0.3, 0.0]).view(3, 1, 1, 1, 1), cur], 1)  # row 1 has an earlier frame
    assert first_windows(two).tolist() == [True, False, True] and first_windows(cur).all()
    with torch.no_grad():
        ctx = m.context(TinyHistory(two, acts), acts)
        both = m.window_mean(ctx)
        own = m.first_mean_net(cur[:, 0], ctx.actions, m._cond_state(cur[:, 0]))
        # (allclose: the state head reads a batch of another size)
        assert torch.allclose(both[[0, 2]], own[[0, 2]], atol=1e-6)
        other = plain.window_mean(plain.context(TinyHistory(two, acts), acts))
        assert torch.equal(both[1], other[1]) and torch.equal(m.window_mean(ctx, first_head=False), other)
        assert not torch.allclose(own[1], other[1], atol=1e-3)
        assert torch.allclose(m.window_mean(m.context(cur, acts)), own, atol=1e-6)  # the imagination's first window
    # training: the first window's head learns from own-frame windows, the other head is the plain model's
    s = WorldModelTrainConfig(mean_steps=6, first_mean_steps=6, checkpoint_every=1000)
    runs = {}
    for name, model in (("plain", plain), ("first", m)):
        t = TinyTrainer(model, data, s, seed=0, resume_dir=tmp_path / name, progress=False)
        t.latents = tr.latents
        t._train_mean()
        before = t.gen.get_state()
        init = {k: v.clone() for k, v in (model.first_mean_net.state_dict().items() if model.first_mean_net else ())}
        if t.opt_first is not None:
            t.step = 0  # (train() starts each phase there)
            t._train_first_mean()
            assert torch.equal(t.gen.get_state(), before)  # its own generator
            assert any(not torch.equal(v, init[k]) for k, v in model.first_mean_net.state_dict().items())
        runs[name] = model
    for (k, a), b in zip(runs["plain"].mean_net.state_dict().items(), runs["first"].mean_net.state_dict().values()):
        assert torch.equal(a, b), k
    # the checkpoint keeps it; one written before it, or a model without motion context, has none
    again = TinyLatentDiffusion.from_checkpoint(m.checkpoint())
    assert again.spec.first_window_head and torch.equal(again.first_mean_net.out[-1].weight, m.first_mean_net.out[-1].weight)
    old = plain.checkpoint()
    old["spec"].pop("first_window_head")
    assert TinyLatentDiffusion.from_checkpoint(old).first_mean_net is None
    assert not TinySpec(motion_context=False, first_window_head=True).first_window_head
    assert not TinySpec(mean_head=False, first_window_head=True).first_window_head


def test_position_errors_name_the_imagined_frames_without_a_car():
    """An imagined end frame in which the fitted renderer finds no car reads far outside the
    arena: ``car_absent`` names it, and the error detail keeps it out of the mean where the car is
    drawn (it decides the plain mean: a single such frame adds metres / windows)."""
    import numpy as np

    from pipeline.config import SimConfig
    from pipeline.sim.fit import fit_states
    from pipeline.sim.render import render
    from pipeline.world_models.metrics import _error_detail, car_absent

    sim = SimConfig()
    states = np.array([[0.5, -0.4, 1.0], [-0.9, 0.7, -2.0]])
    frames = torch.from_numpy(render(states, sim.params(), size=sim.image_size)).permute(0, 3, 1, 2).float() / 255
    empty = frames[:1].clone()
    empty[:] = frames[0, :, 0, 0][:, None, None]  # the arena's floor colour, no car
    read, _ = fit_states(torch.cat([frames, empty]), sim.params(), sim.image_size)
    assert car_absent(read[:, :2], sim).tolist() == [False, False, True]
    e = (read[:, :2] - torch.tensor([[0.5, -0.4], [-0.9, 0.7], [0.5, -0.4]])).norm(dim=-1)[None]
    d = _error_detail(e, car_absent(read[:, :2], sim)[None], torch.tensor([1.0, 0.8, 0.25]))
    assert d["car_absent_share"] == pytest.approx(1 / 3) and d["error_car_present"] < 0.01 < float(e.mean())
    assert d["car_absent_edge_distances"] == [0.25]  # the window without a car, by its distance to the edge


def test_the_metrics_read_each_episode_up_to_its_first_state_outside_the_arena():
    """``inside_frames``: with ``simulate.wm_train_exit_frames`` an episode goes on past the edge,
    where the instrument cannot read the car; the metrics see it cut before its first state
    outside (never empty), and frames with none outside are returned as they are."""
    import numpy as np

    from pipeline.data.frames import Frames
    from pipeline.world_models.metrics import inside_frames

    lengths = np.array([6, 4, 3])
    n = int(lengths.sum())
    state = np.zeros((n, 3), np.float32)
    state[4:6, 0] = [1.55, 1.6]  # episode 0 leaves at its 5th frame
    state[6, 1] = -1.7  # episode 1 (rows 6 to 9) starts outside: kept at one frame
    frames = Frames(images=np.zeros((n, 4, 4, 3), np.uint8), state=state, action=np.zeros((n, 1), np.float32),
                    episode_index=np.repeat([0, 1, 2], lengths), index=np.arange(n), starts=np.array([0, 6, 10]),
                    lengths=lengths, fps=10)
    cut = inside_frames(frames, 1.5)
    assert cut.lengths.tolist() == [4, 1, 3] and frames.lengths.tolist() == [6, 4, 3]  # the input is untouched
    assert cut.state is frames.state and cut.starts is frames.starts
    state[4:7] = 0.0
    assert inside_frames(frames, 1.5) is frames


@pytest.mark.slow
def test_training_seed_draws_other_weights_batches_and_fits_and_leaves_the_default_stage_alone(tmp_path):
    """``world_model.train.seed``: the same recipe on the same data trained again with other initial
    weights, batches and fit draws (to tell two trainings' difference from a lever's). Unset, the
    trainer is the one before it (fixed fit draws, run's seed) and the stage config and hash are
    unchanged; set, the world model's stage hash changes and retrains."""
    from dataclasses import replace

    import numpy as np

    from pipeline.compose import compose
    from pipeline.config import WorldModelTrainConfig
    from pipeline.dag import config_hash, get_stage, stage_config
    from pipeline.world_models.train_tiny import TinyTrainer, make_train_data

    frames = _two_random_episodes()
    data = make_train_data(frames, np.array([0, 1]), 3, motion_context=True)
    base = WorldModelTrainConfig(vae_steps=3, reader_steps=0, mean_steps=3, denoiser_steps=3, batch_size=4,
                                 denoiser_batch_size=8, checkpoint_every=100, spread_windows=4)

    def train(s, seed: int, where: str):
        torch.manual_seed(seed)  # (as the stage does before building the model)
        m = _model(window=3, mean_head=True, motion_context=True).train()
        tr = TinyTrainer(m, data, s, seed=seed, resume_dir=tmp_path / where, progress=False)
        tr.train()
        return m.eval(), tr

    a, ta = train(base, 0, "a")
    c, tc = train(replace(base, seed=1), 1, "c")
    assert ta.fit_seeds == {4321: 4321, 1234: 1234}  # unset: the fits' fixed draws of before
    assert tc.fit_seeds[4321] != 4321 and tc.fit_seeds[1234] != 1234
    for name in ("vae.", "mean_net.", "denoiser."):
        assert any(not torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items() if k.startswith(name)), name
    assert not torch.equal(a.residual_scale, c.residual_scale) and not torch.equal(a.spread_gains, c.spread_gains)
    # the stage: unset, out of its config (run directories keep their world model); set, a new hash
    spec = get_stage("train_world_model")
    plain, seeded = compose(["log.wandb=disabled"]), compose(["log.wandb=disabled", "world_model.train.seed=1"])
    assert plain.world_model.train.seed is None and seeded.world_model.train.seed == 1
    assert "seed" not in stage_config(spec, plain)["world_model"]["train"]
    assert config_hash(stage_config(spec, plain)) != config_hash(stage_config(spec, seeded))


def test_pair_bootstrap_interval_holds_the_pooled_ratio_and_widens_with_one_outlier_pair():
    import math

    import numpy as np

    from pipeline.world_models.metrics import pair_bootstrap_interval, spread_ratio

    def ratio(m, t):
        return math.sqrt(m / t)

    rng = np.random.default_rng(0)
    true_var = rng.uniform(0.008, 0.01, 32)
    model_var = true_var * rng.uniform(0.9, 1.1, 32)
    lo, hi = pair_bootstrap_interval(model_var, true_var, 0, ratio)
    pooled = ratio(model_var.mean(), true_var.mean())
    assert lo <= pooled <= hi and hi - lo < 0.1
    assert (lo, hi) == pair_bootstrap_interval(model_var, true_var, 0, ratio)  # its own seeded draws
    # one pair whose model spread is 30x the truth's moves the pooled ratio, and the interval says so
    wild = model_var.copy()
    wild[3] = 900 * true_var[3]
    wlo, whi = pair_bootstrap_interval(wild, true_var, 0, ratio)
    assert wlo <= ratio(wild.mean(), true_var.mean()) <= whi and whi - wlo > 10 * (hi - lo)
    # undefined where a resample's reference spread is ~0, and with one pair
    assert pair_bootstrap_interval(np.ones(4), np.zeros(4), 0, spread_ratio) == (None, None)
    assert pair_bootstrap_interval(np.ones(1), np.ones(1), 0, ratio) == (None, None)
