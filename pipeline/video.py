"""Small differentiable video helpers shared by world models and critics."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def resize_frames(x: torch.Tensor, size: int) -> torch.Tensor:
    """``(N, 3, S, S) -> (N, 3, size, size)``: area averaging for integer shrink factors,
    else antialiased bilinear; differentiable either way."""
    if x.shape[-1] == size and x.shape[-2] == size:
        return x
    if x.shape[-1] > size and x.shape[-1] % size == 0 and x.shape[-2] % size == 0:
        return F.avg_pool2d(x, (x.shape[-2] // size, x.shape[-1] // size))
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
