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


def to_uint8_frames(video: torch.Tensor, scale: int = 1):
    """``(T, 3, H, W)`` in [0, 1] -> ``uint8 (T, H*scale, W*scale, 3)`` (nearest upscaling)."""
    import numpy as np

    x = video.detach().clamp(0, 1)
    if scale > 1:
        x = F.interpolate(x, scale_factor=scale, mode="nearest")
    return (x.permute(0, 2, 3, 1).cpu().numpy() * 255).round().astype(np.uint8)


def write_mp4(path, frames, fps: int) -> None:
    """Write ``uint8 (T, H, W, 3)`` frames (H, W even) as an H.264 mp4, atomically."""
    import os
    from pathlib import Path

    import av

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with av.open(str(tmp), mode="w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=int(fps))
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    os.replace(tmp, path)
