"""The steering optimiser and its baselines on a small random world model and a simple critic."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.critics.base import Critic
from pipeline.steering.methods import STEERERS
from pipeline.steering.steerer import Batch, SteerSettings, Steerer, clamp_to_length, initial_noise
from pipeline.world_models.tiny import TinyLatentDiffusion, TinySpec


class Brightness(Critic):
    """Score = mean red intensity of the last frame minus 0.5, times 200: differentiable, simple."""

    name = "brightness"

    def score(self, video, spec=None):
        return (video[:, :, -1, 0].mean(dim=(1, 2, 3)) - 0.5) * 200


def _model(window: int = 3) -> TinyLatentDiffusion:
    torch.manual_seed(0)
    m = TinyLatentDiffusion(TinySpec(image_size=32, window=window, denoiser_width=64, denoiser_blocks=2,
                                     vae_base_channels=8, mean_head=False, spread_correction=False))
    torch.nn.init.normal_(m.denoiser.out.weight, std=0.2)
    m.delta_scale.fill_(0.5)
    m.spread_gains.fill_(1.6)  # every sampler path (exact, approx, guidance) applies the spread gain
    m.spread_correction = True
    with torch.no_grad():  # a random decoder is nearly constant: make frames depend on the latents
        for mod in m.vae.dec.modules():
            if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                mod.weight.mul_(3.0)
    return m.eval()


def _batch(m, B: int = 3, T: int = 7, lengths=None, seeds=None) -> Batch:
    g = torch.Generator().manual_seed(5)
    first = torch.randn(B, 1, *m.latent_frame_shape, generator=g)
    acts = torch.rand(B, T, 1, generator=g) * 2.5 - 1.25
    lengths = torch.tensor(lengths or [T] * B)
    return Batch(first, acts, lengths, seeds or list(range(10, 10 + B)))


def _steer(method: str, m=None, batch=None, **kw):
    m = m or _model()
    st = Steerer(m, Brightness(), SteerSettings(method=method, iso_block=8, iso_permutations=10, **kw))
    return st(batch or _batch(m)), st


def test_nominal_is_the_imagination_of_the_episode_seed():
    m = _model()
    b = _batch(m)
    res, st = _steer("nominal", m, b)
    eps0 = torch.stack([initial_noise(s, 3, st.noise_shape) for s in b.seeds])
    torch.testing.assert_close(res.noise, eps0)
    lat = m.imagine(b.first_latents, b.actions, eps0)
    torch.testing.assert_close(res.latents, lat)
    # window k's noise does not depend on how many windows are drawn
    torch.testing.assert_close(initial_noise(3, 5, st.noise_shape)[:2], initial_noise(3, 2, st.noise_shape))


class Myopic(Critic):
    """A window alone (3 frames) scores its brightness, the whole imagination the opposite: each
    window's greedy best leads the whole imagination below the nominal one."""

    name = "myopic"

    def score(self, video, spec=None):
        s = (video[:, :, -1, 0].mean(dim=(1, 2, 3)) - 0.5) * 200
        return s if video.shape[2] <= 3 else -s  # (B, views, T, C, H, W)


def test_keep_nominal_keeps_the_nominal_imagination_where_the_greedy_windows_end_below_it():
    m = _model()
    b = _batch(m, B=4, T=7)
    runs = {}
    for keep in (False, True):
        st = Steerer(m, Myopic(), SteerSettings(method="stressdream", iso_block=8, iso_permutations=10,
                                                iterations=3, keep_nominal=keep))
        runs[keep] = st(b)
    old, new = runs[False], runs[True]
    worse = old.best_score < old.nominal_score
    assert bool(worse.any()), "the myopic critic should make the greedy windows end below the nominal"
    torch.testing.assert_close(new.nominal_score, old.nominal_score)
    torch.testing.assert_close(new.best_score, torch.maximum(old.best_score, old.nominal_score))
    eps0 = torch.stack([initial_noise(s, 3, st.noise_shape) for s in b.seeds])
    torch.testing.assert_close(new.noise[worse], eps0[worse])
    torch.testing.assert_close(new.latents[worse], new.nominal_latents[worse])
    torch.testing.assert_close(new.latents[~worse], old.latents[~worse])  # elsewhere the steered result stands


@pytest.mark.parametrize("windows", ["sequential", "joint"])
@pytest.mark.parametrize("gradient", ["exact", "approx"])
@pytest.mark.slow
def test_stressdream_raises_the_score_and_keeps_the_best_iteration(windows, gradient):
    res, _ = _steer("stressdream", windows=windows, gradient=gradient, beta=10.0)
    assert res.scores.shape == (3, 10)
    assert bool((res.best_score >= res.nominal_score - 1e-5).all())
    assert float(res.best_score.mean()) > float(res.nominal_score.mean()) + 0.1
    if windows == "joint":
        torch.testing.assert_close(res.best_score, res.scores.max(1).values)
    # optimistic steering goes the other way
    opt, _ = _steer("stressdream", windows=windows, gradient=gradient, sign="optimistic")
    assert float(opt.best_score.mean()) < float(res.nominal_score.mean())


def test_result_reproduces_from_the_returned_noise():
    m = _model()
    b = _batch(m)
    res, _ = _steer("stressdream", m, b, windows="joint")
    again = m.imagine(b.first_latents, b.actions, res.noise)
    torch.testing.assert_close(again, res.latents, rtol=1e-5, atol=1e-5)


def test_regularisers_keep_the_noise_typical_and_noreg_does_not():
    kw = dict(windows="joint", gradient="approx", beta=1000.0, iterations=10, step_size=5.0, clip=None, clamp=10.0)
    reg, _ = _steer("stressdream", **kw)
    noreg, st = _steer("stressdream_noreg", **kw)
    D = st.D
    n_reg = reg.noise.flatten(2).norm(dim=2)
    assert float((n_reg - math.sqrt(D)).abs().max()) <= 3.0 + 1e-4  # projected back to the shell
    assert float(noreg.typicality["norm_logprob"].mean()) < float(reg.typicality["norm_logprob"].mean()) - 5
    assert set(reg.typicality) == {"norm_logprob", "norm", "isotropy", "spectral"}


def test_projection_only_when_outside_the_tolerance():
    m = _model()
    st = Steerer(m, Brightness(), SteerSettings(iso_block=8, iso_permutations=4))
    D = st.D
    e = torch.randn(2, 1, *st.noise_shape)
    e = e / e.flatten(2).norm(dim=2).view(2, 1, 1, 1, 1, 1)
    near = e * (math.sqrt(D) + 2.0)
    far = e * (math.sqrt(D) + 4.0)
    torch.testing.assert_close(st._renorm(near), near)
    torch.testing.assert_close(st._renorm(far).flatten(2).norm(dim=2), torch.full((2, 1), math.sqrt(D)))


def test_update_clamps_each_coordinate_and_clips_the_norm():
    m = _model()
    st = Steerer(m, Brightness(), SteerSettings(method="stressdream_noreg", clamp=0.3, clip=1.0, step_size=1.0,
                                                iso_block=8, iso_permutations=4))
    eps = torch.zeros(1, 1, *st.noise_shape)
    g = torch.zeros_like(eps)
    g.view(-1)[0] = 5.0
    new = st._update(eps, g, torch.ones(1, dtype=torch.bool))
    assert float(new.view(-1)[0]) == pytest.approx(0.3)
    g = torch.full_like(eps, 5.0)
    new = st._update(eps, g, torch.ones(1, dtype=torch.bool))
    assert float(new.norm()) == pytest.approx(1.0, rel=1e-5)


def test_approximate_gradient_is_beta_times_the_critic_gradient_at_x0():
    m = _model()
    b = _batch(m, B=1, T=3)
    st = Steerer(m, Brightness(), SteerSettings(gradient="approx", beta=7.0, iso_block=8, iso_permutations=4))
    eps = initial_noise(b.seeds[0], 1, st.noise_shape)[None]
    lat, leaves = st.imagine(b.first_latents, b.actions, eps, mode="approx")
    g = torch.autograd.grad(st._score(lat, b.lengths).sum(), leaves[0])[0]
    with torch.no_grad():
        ctx = m.context(b.first_latents, b.actions)
        x0 = m.sample_x0(eps[:, 0], ctx)
    x0 = x0.requires_grad_(True)
    ref = torch.autograd.grad(Brightness().score(m.decode(m.to_latents(x0, ctx))).sum(), x0)[0]
    torch.testing.assert_close(g, ref)


def test_best_of_n_uses_n_generations_and_takes_the_highest():
    res, st = _steer("best_of_n", samples=6)
    assert res.scores.shape == (3, 6)
    torch.testing.assert_close(res.scores[:, 0], res.nominal_score)
    torch.testing.assert_close(res.best_score, res.scores.max(1).values)
    assert st.s.generations == 6


def test_classifier_guidance_keeps_the_nominal_noise_but_moves_the_imagination():
    m = _model()
    b = _batch(m)
    res, _ = _steer("classifier_guidance", m, b, guidance_scale=2.0)
    nominal, _ = _steer("nominal", m, b)
    torch.testing.assert_close(res.noise, nominal.noise)
    assert float(res.best_score.mean()) > float(nominal.best_score.mean())


def test_episodes_of_different_lengths_are_scored_on_their_own_frames():
    m = _model()
    b = _batch(m, B=2, T=7, lengths=[7, 4])
    res, st = _steer("nominal", m, b)
    short = Batch(b.first_latents[1:], b.actions[1:, :4], torch.tensor([4]), b.seeds[1:])
    alone, _ = _steer("nominal", m, short)
    # float32 sums over a batch of 2 and of 1 differ: by up to 1.2e-5 here with the two-frame
    # (motion-context) histories; scoring the padded frames would move it by orders more
    torch.testing.assert_close(res.nominal_score[1], alone.nominal_score[0], rtol=1e-4, atol=5e-5)
    assert int(res.windows[1]) == 2 and int(res.windows[0]) == 3
    v = torch.arange(5.0).view(1, 1, 5, 1, 1, 1).expand(2, 1, 5, 1, 1, 1)
    out = clamp_to_length(v, torch.tensor([5, 3]))
    assert out[1, 0, :, 0, 0, 0].tolist() == [0, 1, 2, 2, 2]


def test_every_method_runs_and_reports_typicality():
    m = _model()
    b = _batch(m, B=2, T=4)
    for method in STEERERS.names():
        res, _ = _steer(method, m, b, iterations=2)
        assert res.latents.shape == (2, 4, *m.latent_frame_shape)
        assert torch.isfinite(res.typicality["norm_logprob"]).all()


@pytest.mark.reliability
def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="method"):
        SteerSettings(method="magic")
    with pytest.raises(ValueError, match="gradient"):
        SteerSettings(gradient="fast")


def test_unclipped_noreg_variant_moves_the_noise_further_than_the_clip_allows():
    from pipeline.config import SteeringConfig
    from pipeline.steering.methods import settings_for

    m = _model()
    b = _batch(m)
    cfg = SteeringConfig(iso_block=8, iso_permutations=10, iterations=2, windows="joint", gradient="approx",
                         beta=1000.0)
    moved = {}
    for name in ("stressdream_noreg", "stressdream_noreg_unclipped"):
        s = settings_for(cfg, name, 0)
        assert s.lambdas() == (0.0, 0.0, 0.0) and not s.projects
        st = Steerer(m, Brightness(), s)
        res = st(b)
        eps0 = torch.stack([initial_noise(seed, res.noise.shape[1], st.noise_shape) for seed in b.seeds])
        moved[name] = float((res.noise - eps0).flatten(1).norm(dim=1).max())
    assert moved["stressdream_noreg"] <= 2 * 1.0 + 1e-4  # eta 1.0 x 2 iterations under the norm clip
    assert moved["stressdream_noreg_unclipped"] > 3.0
