"""The critic interface: a differentiable score of a video, positive when the failure happens.

``score(video, spec) -> (B,)`` takes ``video (B, V, T, 3, H, W)`` in [0, 1] (the world
model's ``decode`` output) and the data card's :class:`~pipeline.data.cards.FailureSpec`
(prompt, failure answer, threshold). The score is differentiable in ``video``. A video
is judged a failure when its score exceeds ``threshold``. The embedded safety-margin
critic, Qwen-VL (log p(yes) - log p(no)) and X-CLIP implement it.
"""

from __future__ import annotations

import abc

import torch


class Critic(torch.nn.Module, abc.ABC):
    name: str
    threshold: float = 0.0

    @abc.abstractmethod
    def score(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        """``(B,)`` failure scores, differentiable in ``video``."""

    def fails(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        """``(B,)`` booleans: the score exceeds the threshold."""
        with torch.no_grad():
            return self.score(video, spec) > self.threshold
