"""The learning-rate schedule every pipeline training loop uses."""

from __future__ import annotations

import numpy as np


def cosine_warmup(step: int, total: int, base: float) -> float:
    """Learning rate at ``step`` of ``total``: linear warm-up over 2% of the steps, then cosine
    decay from ``base`` to 5% of it."""
    warm = max(1, total // 50)
    if step < warm:
        return base * (step + 1) / warm
    p = (step - warm) / max(1, total - warm)
    return base * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * p)))
