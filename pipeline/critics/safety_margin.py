"""The embedded default's critic: a learned safety-margin head on frames (paper Sec. 5).

The critic predicts the safety margin l(s) = px^2 + py^2 - r^2 of each frame (negative
inside the failure disc), trained on ``wm_train`` frames against the recorded state. Two
heads (``critic.head``):

- ``keypoint`` (default): the car's position read by spatial soft-argmax
  (:class:`pipeline.critics.keypoints.KeypointReader`), the margin computed from it; sub-pixel
  precise, so near-misses are not read as collisions;
- ``margin``: a strided CNN regresses the (clipped) margin directly (checkpoints written
  before ``head`` existed).

The failure event is the one the margin measures: the car's centre inside the disc. It is
not leaving the arena or running out of time; labels are compared with the ground truth of
that event (``p_collision``, see the data card). The score of a video is
``-min_t l_t / margin_scale``: positive exactly when the predicted margin of some frame is below 0. Frames of any size are resized to
``image_size`` in torch, so gradients reach the generated video.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from pipeline.config import MarginArchitecture
from pipeline.critics.base import Critic
from pipeline.critics.keypoints import KeypointReader
from pipeline.video import resize_frames

FORMAT = "pipeline.safety_margin_critic/1"


@dataclass
class MarginSpec(MarginArchitecture):
    """The config's :class:`~pipeline.config.MarginArchitecture` and the simulator's geometry
    (stored in the checkpoint); ``located_variance``: the keypoint head's fitted spread bound
    (None, as in checkpoints before it: no such rule)."""

    disc_radius: float = 0.25
    bound: float = 1.5
    located_variance: float | None = None


class SafetyMarginCritic(Critic):
    name = "safety_margin"

    def __init__(self, spec: MarginSpec):
        super().__init__()
        self.spec = spec
        self.threshold = spec.threshold
        c = spec.channels
        n = spec.image_size // 8
        if spec.head == "keypoint":
            self.reader = KeypointReader(spec.image_size, spec.bound, channels=c)
            return
        if spec.head != "margin":
            raise ValueError(f"critic head must be 'keypoint' or 'margin', got {spec.head!r}")
        self.net = nn.Sequential(
            nn.Conv2d(3, c, 4, 2, 1), nn.SiLU(),
            nn.Conv2d(c, 2 * c, 4, 2, 1), nn.SiLU(),
            nn.Conv2d(2 * c, 2 * c, 4, 2, 1), nn.SiLU(),
            nn.Flatten(), nn.Linear(2 * c * n * n, 256), nn.SiLU(), nn.Linear(256, 1),
        )

    def positions_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` in [0, 1] -> the car's position ``(N, 2)`` (m); keypoint head only."""
        return self.reader(frames)[:, :2]

    def margins_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` in [0, 1] -> predicted margins ``(N,)`` (m^2).

        Keypoint head with ``located_variance``: a frame whose heat maps spread wider than that
        (their mean positional variance, m^2) does not locate the car (an imagined car that
        faded or split into ghosts; the maps' mean is then near the image centre, the disc) and
        reads as clear of the disc (``margin_clip``), never inside it."""
        if self.spec.head == "keypoint":
            if self.spec.located_variance is None:
                return true_margin(self.positions_frames(frames), self.spec.disc_radius)
            state, var = self.reader.with_spread(frames)
            m = true_margin(state[:, :2], self.spec.disc_radius)
            return torch.where(var > self.spec.located_variance, m.clamp(min=self.spec.margin_clip), m)
        return self.net(resize_frames(frames, self.spec.image_size) * 2 - 1)[:, 0]

    def spread_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """The keypoint heat maps' mean positional variance ``(N,)`` (m^2)."""
        return self.reader.with_spread(frames)[1]

    def margins(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, V, T, 3, H, W)`` -> ``(B, T)``: the lowest margin over views per frame."""
        B, V, T = video.shape[:3]
        m = self.margins_frames(video.reshape(B * V * T, *video.shape[3:])).view(B, V, T)
        return m.min(dim=1).values

    def score(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        return -self.margins(video).min(dim=1).values / self.spec.margin_scale

    def checkpoint(self) -> dict:
        return {"format": FORMAT, "spec": asdict(self.spec), "state_dict": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "SafetyMarginCritic":
        if ckpt.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} checkpoint (format {ckpt.get('format')!r})")
        model = cls(MarginSpec(**{"head": "margin", **ckpt["spec"]}))  # before heads: the margin regressor
        model.load_state_dict(ckpt["state_dict"])
        return model.eval()


def true_margin(state: torch.Tensor, disc_radius: float) -> torch.Tensor:
    """``px^2 + py^2 - r^2`` of states ``(..., >= 2)`` (positions or full states)."""
    return state[..., 0] ** 2 + state[..., 1] ** 2 - disc_radius**2
