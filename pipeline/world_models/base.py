"""The world-model interface that the embedded model and Ctrl-World both implement.

Shapes (B = batch, V = camera views, T = frames, C = channels):

- ``video``: ``(B, V, T, 3, H, W)`` float in **[0, 1]**.
- ``latents``: the model's own latent frames, ``(B, T, *latent_frame_shape)``.
- one window: ``H = window`` future frames predicted from ``H`` actions and the
  history (for the embedded model, the last latent frame; for Ctrl-World, several).
- ``noise``: the initial diffusion noise of one window, ``(B, *noise_shape(context))``;
  an imagination of K windows takes ``(B, K, *noise_shape)``.

``sample`` is the deterministic probability-flow ODE sampler: the same noise and
context always give the same latents, so everything the steering method does is a
function of the initial noise. ``denoise`` (one network evaluation) and
``euler_step`` expose a single denoising step for exact gradients (backpropagation
through the sampler) and classifier guidance; ``finish_x0`` is the sampler's last
operation (the embedded model's spread correction; the identity for Ctrl-World).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch


@dataclass
class WindowContext:
    """What one imagination window is conditioned on.

    Args:
        history: latent history frames ``(B, T_h, *latent_frame_shape)``; the last one is
            the frame the window continues from.
        actions: the window's action chunk ``(B, H, action_dim)``, normalised as the
            model expects (:meth:`WorldModel.normalize_actions`).
    """

    history: torch.Tensor
    actions: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.actions.shape[0])


class WorldModel(torch.nn.Module, abc.ABC):
    """Action-conditioned latent video diffusion world model."""

    #: frames per window (H)
    window: int
    #: number of camera views in the decoded video
    views: int = 1

    # --- diffusion ---------------------------------------------------------------------
    @abc.abstractmethod
    def noise_shape(self, context: WindowContext) -> tuple[int, ...]:
        """Shape of one window's initial noise, without the batch dimension."""

    def noise_dim(self, context: WindowContext) -> int:
        """D, the dimension of one window's noise."""
        n = 1
        for s in self.noise_shape(context):
            n *= int(s)
        return n

    @abc.abstractmethod
    def sigmas(self, steps: int | None = None) -> torch.Tensor:
        """The sampler's noise levels, decreasing, ending with 0 (``steps + 1`` values)."""

    @abc.abstractmethod
    def denoise(self, x: torch.Tensor, sigma: torch.Tensor, context: WindowContext) -> torch.Tensor:
        """One network evaluation: the clean estimate of the diffusion variable ``x`` at noise ``sigma``."""

    @abc.abstractmethod
    def to_latents(self, x0: torch.Tensor, context: WindowContext) -> torch.Tensor:
        """Latent frames ``(B, H, ...)`` of a clean diffusion variable (differentiable)."""

    def euler_step(self, x: torch.Tensor, sigma: float, sigma_next: float, context: WindowContext,
                   return_estimate: bool = False):
        """One Euler step of the probability-flow ODE from ``sigma`` to ``sigma_next``
        (with ``return_estimate``, also the step's clean estimate ``denoise(x, sigma)``)."""
        s = torch.full((x.shape[0],), float(sigma), device=x.device, dtype=x.dtype)
        est = self.denoise(x, s, context)
        x_next = x + (float(sigma_next) - float(sigma)) * (x - est) / float(sigma)
        return (x_next, est) if return_estimate else x_next

    def spread_gain(self, steps: int | None = None) -> float:
        """Gain that :meth:`finish_x0` applies to the sampled spread (1: none; see the embedded model)."""
        return 1.0

    def finish_x0(self, x0: torch.Tensor, first_estimate: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """The sampler's last operation: scale the deviation of the ODE solution ``x0`` from the
        first clean estimate (at ``sigma_max``: the conditional mean) by :meth:`spread_gain`.
        Few-step Euler shrinks the spread of its samples (to about half at 5 steps); a model that
        fitted the gain on its training windows restores the spread of the converged ODE."""
        g = self.spread_gain(steps)
        return x0 if g == 1.0 else first_estimate + g * (x0 - first_estimate)

    def initial_x(self, noise: torch.Tensor) -> torch.Tensor:
        """The sampler's starting point for unit-variance ``noise`` (``sigma_max * noise``)."""
        return noise * self.sigmas()[0].item()

    def sample_x0(self, noise: torch.Tensor, context: WindowContext, steps: int | None = None,
                  checkpoint_steps: bool = False) -> torch.Tensor:
        """The ODE sampler without ``no_grad``: differentiable in ``noise`` (exact gradients);
        ``checkpoint_steps`` recomputes each Euler step in the backward pass instead of storing it."""
        sig = self.sigmas(steps).tolist()
        x = self.initial_x(noise)
        first = None
        for s, s_next in zip(sig[:-1], sig[1:]):
            if checkpoint_steps:
                from torch.utils.checkpoint import checkpoint

                x, est = checkpoint(self.euler_step, x, s, s_next, context, True, use_reentrant=False)
            else:
                x, est = self.euler_step(x, s, s_next, context, return_estimate=True)
            first = est if first is None else first
        return self.finish_x0(x, first, steps)

    @torch.no_grad()
    def sample(self, noise: torch.Tensor, context: WindowContext, steps: int | None = None) -> torch.Tensor:
        """Deterministic sampler: latents ``(B, H, ...)`` of one window from its noise; no graph kept."""
        return self.to_latents(self.sample_x0(noise, context, steps), context)

    # --- pixels ------------------------------------------------------------------------
    @abc.abstractmethod
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, V, T, 3, H, W)`` in [0, 1] -> latents ``(B, T, ...)`` (deterministic)."""

    @abc.abstractmethod
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ``(B, T, ...)`` -> video ``(B, V, T, 3, H, W)`` in [0, 1]; differentiable."""

    # --- actions and windows -----------------------------------------------------------
    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions

    def context(self, history: torch.Tensor, actions: torch.Tensor) -> WindowContext:
        """A window context from latent history ``(B, T_h, ...)`` and raw actions ``(B, H, A)``."""
        return WindowContext(history=history, actions=self.normalize_actions(actions))

    def next_history(self, history, window_latents: torch.Tensor, actions: torch.Tensor | None = None):
        """The history of the next window, given this window's latents and raw actions: here
        the last generated frame conditions it (Ctrl-World also keeps earlier frames and poses)."""
        return window_latents[:, -1:]

    def imagine(
        self,
        first_latents: torch.Tensor,
        actions: torch.Tensor,
        noise: torch.Tensor,
        steps: int | None = None,
        grad: bool = False,
    ) -> torch.Tensor:
        """Autoregressive imagination over ``K = ceil(T / H)`` windows.

        Args:
            first_latents: the observed history ``(B, T_h, ...)`` (encoded first frame(s)).
            actions: raw actions ``(B, T, A)``; the last window is padded by repeating the
                last action and its extra frames are dropped.
            noise: ``(B, K, *noise_shape)``, one noise per window.
            grad: keep the graph (exact gradients through the sampler).

        Returns:
            latents ``(B, T, ...)``: frame t is the state after action t.
        """
        B, T = actions.shape[:2]
        H = self.window
        K = windows_needed(T, H)
        if noise.shape[1] != K:
            raise ValueError(f"noise has {noise.shape[1]} windows, {T} actions need {K}")
        acts = pad_actions(actions, K * H)
        history = first_latents
        out = []
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
            for k in range(K):
                ctx = self.context(history, acts[:, k * H:(k + 1) * H])
                x0 = self.sample_x0(noise[:, k], ctx, steps) if grad else None
                lat = self.to_latents(x0, ctx) if grad else self.sample(noise[:, k], ctx, steps)
                out.append(lat)
                history = self.next_history(history, lat, acts[:, k * H:(k + 1) * H])
        return torch.cat(out, dim=1)[:, :T]


def windows_needed(T: int, H: int) -> int:
    """Number of windows of ``H`` frames that cover ``T`` actions."""
    return -(-int(T) // int(H))


def pad_actions(actions: torch.Tensor, length: int) -> torch.Tensor:
    """Pad ``(B, T, A)`` to ``length`` steps by repeating the last action."""
    T = actions.shape[1]
    if T >= length:
        return actions[:, :length]
    return torch.cat([actions, actions[:, -1:].expand(-1, length - T, -1)], dim=1)


def episode_windows(length: int, H: int, stride: int | None = None) -> list[tuple[int, int]]:
    """(start, end) frame ranges of the windows of an episode of ``length`` frames.

    Window ``(s, s + H)`` is conditioned on frame ``s`` and actions ``s .. s + H - 1`` and
    predicts frames ``s + 1 .. s + H``; only windows whose targets are recorded frames
    (``s + H <= length - 1``) are returned. ``stride`` defaults to ``H`` (autoregressive
    tiling, the last generated frame conditioning the next window).
    """
    stride = H if stride is None else stride
    return [(s, s + H) for s in range(0, max(length - H, 0), stride)]
