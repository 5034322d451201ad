"""Reading the car's position from pixels with sub-pixel precision: spatial soft-argmax.

A few full-resolution convolutions turn a frame into ``K`` heat maps; a softmax over each
map's pixels, plus one learned "nowhere" logit, gives an expected pixel position per map
(the nowhere slot sits far outside the arena, so a frame without the car reads as far from
the disc rather than as the image centre). A linear layer maps the ``K`` positions to
``[px, py, cos, sin]``: the nose disc sits a fixed 0.15 m ahead of the car, so the heading is
linear in the keypoints too.

The scene is anti-aliased by coverage, so a shape's sub-pixel position is in the colour of
its edge pixels; an expectation over a heat map reads it back to a small fraction of a pixel,
where a strided CNN regressor pools it away (at 32 x 32 one pixel is 9.4 cm; the strided
regressors of the project read positions to about 6 cm). Everything is differentiable, so a
critic built on it passes gradients to the frames.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from pipeline.video import resize_frames

NOWHERE = 3.0  # the nowhere slot's position in units of ``bound``, well outside the arena


class KeypointReader(nn.Module):
    """Frames ``(N, 3, H, W)`` in [0, 1] -> ``(N, 4)`` ``[px, py, cos, sin]`` (metres).

    Args:
        image_size: frames are resized to this first (differentiably).
        bound: the arena is ``[-bound, bound]^2`` and fills the image.
        channels: width of the convolutions.
        keypoints: number of heat maps.
    """

    def __init__(self, image_size: int, bound: float, channels: int = 32, keypoints: int = 8):
        super().__init__()
        c = channels
        self.image_size, self.bound, self.keypoints = image_size, float(bound), keypoints
        self.features = nn.Sequential(
            nn.Conv2d(3, c, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(c, c, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(c, c, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(c, keypoints, 1),
        )
        self.nowhere = nn.Parameter(torch.zeros(keypoints))
        self.head = nn.Linear(2 * keypoints, 4)
        px = 2.0 * self.bound / image_size
        centers = -self.bound + (torch.arange(image_size, dtype=torch.float32) + 0.5) * px
        xs = centers[None, :].expand(image_size, image_size)  # columns: x grows to the right
        ys = centers.flip(0)[:, None].expand(image_size, image_size)  # rows: y grows upward
        far = NOWHERE * self.bound
        grid = torch.stack([torch.cat([xs.reshape(-1), torch.tensor([far])]),
                            torch.cat([ys.reshape(-1), torch.tensor([far])])], dim=1)  # (S*S + 1, 2)
        self.register_buffer("grid", grid, persistent=False)
        with torch.no_grad():  # start as the mean keypoint, heading unknown
            self.head.weight.zero_()
            self.head.bias.zero_()
            self.head.weight[0, 0::2] = 1.0 / keypoints
            self.head.weight[1, 1::2] = 1.0 / keypoints

    def _heat(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, K, S*S + 1)``: each heat map's probabilities over the pixels and the nowhere slot."""
        x = resize_frames(frames, self.image_size) * 2 - 1
        logits = self.features(x).flatten(2)  # (N, K, S*S)
        logits = torch.cat([logits, self.nowhere[None, :, None].expand(len(x), -1, 1)], dim=2)
        return logits.softmax(dim=2)

    def keypoint_positions(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, K, 2)``: each heat map's expected position in metres (x right, y up)."""
        return self._heat(frames) @ self.grid

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.keypoint_positions(frames).flatten(1))

    def with_spread(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[px, py, cos, sin] (N, 4)`` and the heat maps' mean positional variance ``(N,)`` (m^2,
        ``E|x|^2 - |E x|^2``): within a narrow band on recorded frames, larger where the maps spread
        over a car they cannot locate."""
        w = self._heat(frames)
        pos = w @ self.grid  # (N, K, 2)
        var = (w @ self.grid.pow(2).sum(1, keepdim=True))[..., 0] - pos.pow(2).sum(-1)
        return self.head(pos.flatten(1)), var.clamp(min=0).mean(1)
