"""The plausibility regularisers against the paper's concentration results (Appendix C.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from pipeline.steering.regularizers import Isotropy, Plausibility, Spectral, c_norm, chi2_logpdf_of_norm


def _gauss(n: int, shape, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, *shape, generator=torch.Generator().manual_seed(seed))


def test_norm_regularizer_within_the_corollary_bound_with_its_probability():
    D, delta = 1024, 0.05
    eps = _gauss(4000, (D,))
    bound = (2 * math.sqrt(math.log(2 / delta)) + 2 * math.log(2 / delta) / math.sqrt(D)) ** 2
    frac_inside = float((c_norm(eps).abs() <= bound).float().mean())
    assert frac_inside >= 1 - delta
    # the shell's width does not grow with D: std of the radius -> 1/sqrt(2)
    assert abs(float(eps.norm(dim=1).std()) - 1 / math.sqrt(2)) < 0.05
    biased = eps + 1.0  # globally biased values (the paper's atypical-noise figure)
    assert float(c_norm(biased).abs().min()) > 5 * bound


def test_chi2_logpdf_matches_scipy():
    eps = _gauss(5, (320,))
    ours = chi2_logpdf_of_norm(eps).numpy()
    ref = stats.chi2(df=320).logpdf((eps**2).sum(1).numpy())
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("family", ["uniform", "affine"])
@pytest.mark.parametrize("D,k", [(1024, 16), (320, 16), (4000, 8)])
def test_isotropy_expectation_is_k_plus_1_over_m(D, k, family):
    iso = Isotropy(D, k, permutations=20, seed=1, family=family)
    vals = -iso(_gauss(400, (D,), seed=2))
    expected = (k + 1) / (D // k)
    assert expected == pytest.approx(iso.expected_abs())
    se = float(vals.std()) / math.sqrt(len(vals))
    assert abs(float(vals.mean()) - expected) < 4 * se + 0.02 * expected


def test_isotropy_is_vectorised_and_chunks_give_the_same_value():
    D, k = 640, 16
    eps = _gauss(3, (D,))
    stored = Isotropy(D, k, permutations=30, seed=3, chunk=7)
    regen = Isotropy(D, k, permutations=30, seed=3, chunk=7, max_bytes=0, family="uniform")  # redrawn per chunk
    assert stored.stored is not None and regen.stored is None
    torch.testing.assert_close(stored(eps), regen(eps))
    # the average over permutations equals the mean of single-permutation values
    singles = []
    for p in range(30):
        idx = stored.stored[p].long()
        blocks = eps[:, idx].view(3, D // k, k)
        sigma = blocks.transpose(1, 2) @ blocks / (D // k)
        singles.append(-((sigma - torch.eye(k)) ** 2).sum((1, 2)) / k)
    torch.testing.assert_close(stored(eps), torch.stack(singles).mean(0), rtol=1e-5, atol=1e-6)


def test_affine_permutations_are_permutations_and_the_closed_form_gradient_is_autograds():
    D, k = 600, 12
    iso = Isotropy(D, k, permutations=9, seed=4, family="affine", chunk=2)
    for c in range(iso._chunks()):
        idx = iso.indices(c, "cpu")
        assert idx.shape[1] == D // k * k
        assert all(len(set(row.tolist())) == idx.shape[1] for row in idx)  # no index twice
    eps = _gauss(2, (D,)).double().requires_grad_(True)
    w = torch.tensor([1.0, -2.0], dtype=torch.float64)
    g = torch.autograd.grad((iso(eps) * w).sum(), eps)[0]

    def by_autograd(e):  # the definition, differentiated by autograd
        vals = []
        for c in range(iso._chunks()):
            idx = iso.indices(c, "cpu")
            X = e[:, idx].view(2, idx.shape[0], D // k, k)
            S = torch.einsum("bpmi,bpmj->bpij", X, X) / (D // k)
            vals.append(((S - torch.eye(k, dtype=e.dtype)) ** 2).sum((-1, -2)).sum(1))
        return -torch.stack(vals).sum(0) / (9 * k)

    torch.testing.assert_close(iso(eps), by_autograd(eps))
    g_ref = torch.autograd.grad((by_autograd(eps) * w).sum(), eps)[0]
    torch.testing.assert_close(g, g_ref)


def _typical_norm(x: torch.Tensor) -> torch.Tensor:
    return x / x.flatten(1).norm(dim=1).view(-1, *[1] * (x.dim() - 1)) * math.sqrt(x[0].numel())


def test_isotropy_sees_coordinate_patterns_the_norm_cannot():
    D, k = 1024, 16
    iso = Isotropy(D, k, permutations=50, seed=0)
    eps = _gauss(8, (D,))
    typical = float(-iso(eps).mean())
    offset = _typical_norm(eps + 0.5)  # every coordinate pushed the same way, norm kept typical
    sparse = _typical_norm(eps * (torch.rand(8, D, generator=torch.Generator().manual_seed(1)) < 0.1))
    for atypical in (offset, sparse):
        assert float(c_norm(atypical).abs().max()) < 1e-3  # invisible to the norm term
        assert float(-iso(atypical).mean()) > 2 * typical


def test_locally_correlated_noise_is_seen_by_the_spectral_term_not_by_random_permutations():
    """Neighbour-averaged noise: the random permutations of C_iso put neighbours in the same
    block only rarely (probability ~ k / D), so C_iso stays near its Gaussian value; the
    correlation is a low-pass spectrum, which C_spec sees."""
    shape = (4, 32, 32)
    eps = _gauss(8, shape)
    smooth = _typical_norm(torch.nn.functional.avg_pool2d(eps, 3, 1, 1, count_include_pad=False))
    iso = Isotropy(eps[0].numel(), 16, permutations=50, seed=0)
    spec = Spectral(shape, bins=8)
    assert float(-iso(smooth).mean()) < 1.5 * float(-iso(eps).mean())
    assert float((-spec(smooth)).min()) > 20 * float((-spec(eps)).max())


def test_spectral_whiteness_small_on_gaussian_large_on_low_pass():
    shape = (5, 4, 32, 32)
    spec = Spectral(shape, bins=8)
    eps = _gauss(16, shape)
    white = -spec(eps)
    # bin powers average 1 under N(0, I) (unitary DFT)
    assert float(spec.binned(eps).mean()) == pytest.approx(1.0, abs=0.02)
    # the lemma's high-probability bound with delta = 0.05
    delta, B, n = 0.05, spec.B, spec.n_min
    bound = 4 * (2 * math.sqrt(math.log(2 * B / delta) / n) + 2 * math.log(2 * B / delta) / n) ** 2
    assert float((white <= bound).float().mean()) >= 0.95
    # low-pass filtered noise, rescaled to a typical norm
    f = torch.fft.fft2(eps, norm="ortho")
    r = torch.sqrt(torch.fft.fftfreq(32)[:, None] ** 2 + torch.fft.fftfreq(32)[None] ** 2)
    low = torch.fft.ifft2(f * (r < 0.15), norm="ortho").real
    low = low / low.flatten(1).norm(dim=1).view(-1, 1, 1, 1, 1) * math.sqrt(low[0].numel())
    assert float((-spec(low)).min()) > 50 * float(white.max())


def test_plausibility_gradient_pulls_atypical_noise_back():
    shape = (5, 4, 4, 4)
    pla = Plausibility(shape, 1.0, 0.5, 5.0, iso_block=16, iso_permutations=100, spec_bins=4)
    eps = (_gauss(4, shape) * 1.5).requires_grad_(True)
    before = pla(eps).detach()
    g = torch.autograd.grad(pla(eps).sum(), eps)[0]
    after = pla((eps + 0.01 * g).detach())
    assert bool((after > before).all())
    t = pla.typicality(_gauss(4, shape))
    assert set(t) == {"norm_logprob", "norm", "isotropy", "spectral"}


def test_every_bin_variant_and_temporal_flatness():
    shape = (5, 4, 8, 8)
    eps = _gauss(8, shape)
    every = Spectral(shape, mode="every_bin", temporal=1.0)
    assert float((-every(eps)).mean()) < 0.5
    ramp = eps * torch.linspace(0.3, 1.7, 5).view(1, 5, 1, 1, 1)
    ramp = ramp / ramp.flatten(1).norm(dim=1).view(-1, 1, 1, 1, 1) * math.sqrt(eps[0].numel())
    no_temporal = Spectral(shape, mode="every_bin", temporal=0.0)
    assert float((no_temporal(ramp) - every(ramp)).min()) > 0.05  # the temporal term sees the ramp
