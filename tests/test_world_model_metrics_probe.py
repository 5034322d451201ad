"""The latent heading probe of the world model's metrics (pipeline.world_models.metrics)."""

import math

import pytest
import torch

from pipeline.world_models import metrics as M


def _latents_of(theta: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Toy latent frames (N, 4, 2, 2) that hold the heading as a smooth code plus distractors."""
    n = len(theta)
    z = torch.randn(n, 4, 2, 2, generator=gen)
    z[:, 0, 0, 0], z[:, 0, 0, 1] = theta.cos(), theta.sin()
    return z


def test_the_probe_reads_a_heading_the_latent_holds_and_not_one_it_does_not():
    gen = torch.Generator().manual_seed(0)
    theta = (torch.rand(4000, generator=gen) * 2 - 1) * math.pi
    z = _latents_of(theta, gen)
    probe = M.fit_heading_probe(z, theta, steps=600, seed=1)
    test_theta = (torch.rand(500, generator=gen) * 2 - 1) * math.pi
    err = M._wrap(M.probe_headings(probe, _latents_of(test_theta, gen)) - test_theta).abs()
    assert float(err.median()) < 0.1
    # latents that do not hold it: the probe reads nothing (chance is pi / 2 on average)
    blind = M.fit_heading_probe(torch.randn(4000, 4, 2, 2, generator=gen), theta, steps=600, seed=1)
    err = M._wrap(M.probe_headings(blind, torch.randn(500, 4, 2, 2, generator=gen)) - test_theta).abs()
    assert float(err.mean()) > 1.0


def test_the_probe_draws_from_its_own_generator_and_is_reproducible():
    gen = torch.Generator().manual_seed(0)
    theta = torch.rand(256, generator=gen) * 6 - 3
    z = _latents_of(theta, gen)
    torch.manual_seed(5)
    before = torch.rand(3)
    torch.manual_seed(5)
    a = M.fit_heading_probe(z, theta, steps=20, seed=3)
    after = torch.rand(3)
    b = M.fit_heading_probe(z, theta, steps=20, seed=3)
    assert torch.equal(before, after)  # the global generator is where it was
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    assert not torch.equal(M.probe_headings(a, z), M.probe_headings(M.fit_heading_probe(z, theta, steps=20, seed=4), z))


def test_latent_probe_steps_must_not_be_negative():
    from pipeline.config import WorldModelEvalConfig

    with pytest.raises(ValueError, match="latent_probe_steps"):
        WorldModelEvalConfig(latent_probe_steps=-1)
    assert WorldModelEvalConfig(latent_probe_steps=0).latent_probe_steps == 0
