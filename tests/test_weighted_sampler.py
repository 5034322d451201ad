"""The weighted frame sampler: frequencies follow the weights, resumes exactly, splits across ranks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pipeline.weighting.sampler import WeightedFrameSampler


def _weights(n_eps: int = 6, frames: int = 7) -> np.ndarray:
    per_ep = np.array([1.0, 0.1, 1.0, 0.1, 1.0, 0.0])[:n_eps]
    return np.repeat(per_ep, frames)


def test_frame_frequencies_match_the_weights_chi_square():
    w = _weights()
    s = WeightedFrameSampler(w, batch_size=64, seed=3, num_batches=3000)
    counts = np.bincount(np.fromiter(iter(s), dtype=np.int64), minlength=len(w))
    assert counts[w == 0].sum() == 0  # weight-0 frames are never drawn
    keep = w > 0
    expected = w[keep] / w[keep].sum() * counts.sum()
    p = stats.chisquare(counts[keep], expected).pvalue
    assert p > 1e-3, p
    # risky demos (0.1) are seen a tenth as often as robust ones
    ratio = counts[w == 0.1].mean() / counts[w == 1.0].mean()  # per frame
    assert ratio == pytest.approx(0.1, rel=0.05)


def test_same_seed_same_stream_other_seed_other_stream():
    w = _weights()
    a = list(WeightedFrameSampler(w, 16, seed=1, num_batches=20))
    b = list(WeightedFrameSampler(w, 16, seed=1, num_batches=20))
    c = list(WeightedFrameSampler(w, 16, seed=2, num_batches=20))
    assert a == b and a != c


def test_resume_continues_at_the_exact_position():
    w = _weights()
    full = list(WeightedFrameSampler(w, 10, seed=5, block=37, num_batches=30))
    first = WeightedFrameSampler(w, 10, seed=5, block=37, num_batches=30)
    it = iter(first)
    head = [next(it) for _ in range(12 * 10)]
    state = first.state_dict()
    second = WeightedFrameSampler(w, 10, seed=5, block=37, num_batches=30)
    second.load_state_dict(state)
    assert head + list(second) == full
    with pytest.raises(ValueError, match="another seed"):
        WeightedFrameSampler(w, 10, seed=6, block=37).load_state_dict(state)


def test_ranks_share_one_global_stream_disjointly():
    w = _weights()
    one = WeightedFrameSampler(w, 8, seed=0, world_size=1, num_batches=40)
    g = [one.batch(s).tolist() for s in range(40)]
    r0 = WeightedFrameSampler(w, 4, seed=0, rank=0, world_size=2, num_batches=40)
    r1 = WeightedFrameSampler(w, 4, seed=0, rank=1, world_size=2, num_batches=40)
    for s in range(40):
        assert r0.batch(s).tolist() + r1.batch(s).tolist() == g[s]


@pytest.mark.reliability
def test_bad_weights_are_refused():
    with pytest.raises(ValueError, match="not all 0"):
        WeightedFrameSampler(np.zeros(5), 4)
    with pytest.raises(ValueError):
        WeightedFrameSampler(np.array([1.0, np.nan]), 4)
