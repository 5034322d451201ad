"""``tiny_flow``: conditional flow matching over action chunks (image + state -> chunk).

Training: ``x_t = (1 - t) n + t a`` between Gaussian noise ``n`` and the (normalised)
action chunk ``a``, the network regresses the velocity ``a - n``; padded actions
(``action_is_pad``) are excluded. ``forward(batch, reduction="none")`` returns the
per-sample loss ``(B,)`` (the interface LeRobot's pi0 / pi05 / smolvla share), so the
caller can weight it. Inference: Euler integration from noise in ``inference_steps``; the
chunk is executed open loop for ``n_action_steps`` steps (``select_action``).
"""

from __future__ import annotations

import math
from collections import deque

import torch
import torch.nn as nn
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy

from pipeline.policies.tiny_flow.configuration_tiny_flow import TinyFlowConfig


def _time_embedding(t: torch.Tensor, dim: int = 32) -> torch.Tensor:
    f = torch.exp(torch.linspace(0, math.log(1000.0), dim // 2, device=t.device))
    a = t[:, None] * f[None]
    return torch.cat([a.sin(), a.cos()], dim=1)


class _Block(nn.Module):
    def __init__(self, width: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(cond, 2 * width)
        self.fc1, self.fc2 = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        s, b = self.film(c).chunk(2, dim=1)
        return h + self.fc2(F.silu(self.fc1(self.norm(h) * (1 + s) + b)))


class TinyFlowPolicy(PreTrainedPolicy):
    config_class = TinyFlowConfig
    name = "tiny_flow"

    def __init__(self, config: TinyFlowConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.image_key = next(iter(config.image_features), None)
        self.action_dim = int(config.action_feature.shape[0])
        c = config.channels
        cond = 0
        if self.image_key is not None:
            n = config.image_size // 8
            self.cnn = nn.Sequential(
                nn.Conv2d(3, c, 4, 2, 1), nn.SiLU(), nn.Conv2d(c, 2 * c, 4, 2, 1), nn.SiLU(),
                nn.Conv2d(2 * c, 2 * c, 4, 2, 1), nn.SiLU(), nn.Flatten(), nn.Linear(2 * c * n * n, 128))
            cond += 128
        if config.robot_state_feature is not None:
            self.state_mlp = nn.Sequential(nn.Linear(config.robot_state_feature.shape[0], 128), nn.SiLU(),
                                           nn.Linear(128, 128))
            cond += 128
        self.cond = nn.Sequential(nn.Linear(cond + 32, 256), nn.SiLU(), nn.Linear(256, 256))
        d = config.chunk_size * self.action_dim
        self.inp = nn.Linear(d, config.width)
        self.blocks = nn.ModuleList([_Block(config.width, 256) for _ in range(config.blocks)])
        self.out = nn.Sequential(nn.LayerNorm(config.width), nn.SiLU(), nn.Linear(config.width, d))
        self.reset()

    # --- LeRobot policy API -------------------------------------------------------------
    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        self._queue: deque = deque(maxlen=self.config.n_action_steps)

    def _features(self, batch: dict) -> torch.Tensor:
        parts = []
        if self.image_key is not None:
            img = batch[self.image_key]
            if img.dim() == 5:  # (B, n_obs, 3, H, W)
                img = img[:, -1]
            img = F.interpolate(img.float(), size=(self.config.image_size,) * 2, mode="area")
            parts.append(self.cnn(img * 2 - 1))
        if self.config.robot_state_feature is not None:
            st = batch["observation.state"]
            if st.dim() == 3:
                st = st[:, -1]
            parts.append(self.state_mlp(st.float()))
        return torch.cat(parts, dim=1)

    def _velocity(self, x: torch.Tensor, t: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        c = self.cond(torch.cat([feats, _time_embedding(t)], dim=1))
        h = self.inp(x.flatten(1))
        for blk in self.blocks:
            h = blk(h, c)
        return self.out(h).view_as(x)

    def forward(self, batch: dict, reduction: str = "mean", noise: torch.Tensor | None = None,
                time: torch.Tensor | None = None):
        """Flow-matching loss: ``(loss, info)``; ``reduction="none"`` gives ``(B,)`` per-sample losses."""
        a = batch["action"].float()
        if a.dim() == 2:
            a = a[:, None]
        B = a.shape[0]
        n = torch.randn_like(a) if noise is None else noise
        t = torch.rand(B, device=a.device) if time is None else time
        xt = (1 - t)[:, None, None] * n + t[:, None, None] * a
        err = (self._velocity(xt, t, self._features(batch)) - (a - n)) ** 2  # (B, chunk, A)
        valid = torch.ones(a.shape[:2], device=a.device)
        if "action_is_pad" in batch:
            valid = (~batch["action_is_pad"].bool()).float()
        per = (err.mean(2) * valid).sum(1) / valid.sum(1).clamp_min(1)
        if reduction == "none":
            return per, {"loss": float(per.detach().mean())}
        loss = per.mean()
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, generator: torch.Generator | None = None, **kwargs) -> torch.Tensor:
        """``(B, chunk, A)``; ``generator`` (optional) draws the initial noise reproducibly."""
        feats = self._features(batch)
        B = feats.shape[0]
        x = torch.randn(B, self.config.chunk_size, self.action_dim, generator=generator).to(feats.device)
        steps = self.config.inference_steps
        for i in range(steps):
            t = torch.full((B,), i / steps, device=feats.device)
            x = x + self._velocity(x, t, feats) / steps
        return x

    @torch.no_grad()
    def select_action(self, batch: dict, **kwargs) -> torch.Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()
