"""Configuration of ``tiny_flow``: a small flow-matching action-chunk policy (image + state)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig


@PreTrainedConfig.register_subclass("tiny_flow")
@dataclass
class TinyFlowConfig(PreTrainedConfig):
    """Args:
        chunk_size: actions predicted per call (16, as the feasibility study).
        n_action_steps: actions executed open loop before re-planning.
        image_size: images are area-resized to this before the CNN.
        channels: CNN width; width / blocks: the velocity MLP.
        inference_steps: Euler steps of the flow from noise to the action chunk.
    """

    n_obs_steps: int = 1
    chunk_size: int = 16
    n_action_steps: int = 8
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    })
    image_size: int = 32
    channels: int = 32
    width: int = 256
    blocks: int = 3
    inference_steps: int = 10
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})")
        if self.n_obs_steps != 1:
            raise ValueError(f"tiny_flow takes one observation step, got n_obs_steps={self.n_obs_steps}")
        if self.image_size % 8:
            raise ValueError(f"tiny_flow image_size must be a multiple of 8, got {self.image_size}")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if self.action_feature is None:
            raise ValueError("tiny_flow needs an 'action' output feature")
        if not self.image_features and self.robot_state_feature is None:
            raise ValueError("tiny_flow needs an image or 'observation.state' input")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
