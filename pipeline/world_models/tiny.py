"""The embedded world model: a small latent video diffusion model (paper Appendix D).

- VAE: three stride-2 convolutions (8x spatial downsampling) from ``base_channels`` to
  ``latent_channels`` (4); a state head reads ``[px, py, cos, sin]`` from a latent frame,
  trained jointly so that the latent is tied to the state (and used to read the state
  back from imagined frames).
- Diffusion: EDM (sigma_min 0.002, sigma_max 80, rho 7) over one window of ``H``
  future latent frames, parametrised as the change from the current latent frame,
  scaled to unit variance; Euler sampler, 5 steps by default. With ``mean_head`` (the
  default of ``world_model=tiny_latent_diffusion``) a deterministic head regresses the
  window's mean change and the diffusion models the residual around it: on held-out
  windows this halves the end-of-window error of the imagination (0.23 -> 0.13 m) and its
  spread over noises (0.16 -> 0.07 m; the simulator's own is 0.007 m),
  ``bench/wm_sampling_diagnostic.py``.
- Spread correction (``spread_correction``, the default of ``world_model=tiny_latent_diffusion``):
  5-step Euler keeps about half of the spread of the ODE it discretises; gains fitted after
  training against the model's own 100-step solution (:func:`fit_spread_gains`) restore it
  (heading coverage 0.56 -> 0.95 in the default profile).
- Denoiser: a U-Net with widths ``denoiser_hidden`` ([32, 64, 128]) over the latent grid,
  conditioned on the current latent frame (input channels) and on the window's actions
  and the noise level (FiLM).

Latent frames are ``(C, h, w) = (latent_channels, S/8, S/8)`` for images ``S x S``;
one window's noise is ``(H, C, h, w)``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pipeline.config import TinyArchitecture
from pipeline.video import resize_frames
from pipeline.world_models import edm
from pipeline.world_models.base import WindowContext, WorldModel

FORMAT = "pipeline.tiny_latent_diffusion/1"

#: Euler step counts whose spread gain is fitted after training (others: interpolated in log steps).
SPREAD_STEPS = (3, 4, 5, 6, 8, 10, 15, 20, 25, 30, 50)
#: Euler steps of the reference ("converged") ODE solution the gains restore.
SPREAD_REFERENCE_STEPS = 100


@dataclass
class TinySpec(TinyArchitecture):
    """Everything needed to rebuild the network (stored in the checkpoint): the config's
    :class:`~pipeline.config.TinyArchitecture` and what the training data decides."""

    image_size: int = 32
    window: int = 5
    action_dim: int = 1
    action_scale: float = 1.25
    sigma_data: float = 1.0
    bound: float = 1.5  # state head output scale for positions
    reproject_context: bool = False  # the next window sees encode(decode(last frame))

    def __post_init__(self) -> None:
        self.motion_actions = bool(self.motion_actions and self.motion_context)  # (a motion-context model's)
        self.first_window_head = bool(self.first_window_head and self.mean_head and self.motion_context)

    @classmethod
    def from_config(cls, wm, **data) -> "TinySpec":
        """The spec of ``world_model`` config ``wm``; ``data``: the fields the training data decides."""
        arch = {f.name: getattr(wm, f.name) for f in fields(TinyArchitecture)}
        return cls(**{**arch, "denoiser_hidden": list(wm.denoiser_hidden)}, image_size=wm.image_size,
                   window=wm.window, **data)


#: spec fields a checkpoint written before them lacks, with the value that rebuilds it as it was
LEGACY_SPEC = {"mean_head": False, "spread_correction": False, "reproject_context": False, "motion_context": False,
               "motion_actions": False, "first_window_head": False}


@dataclass
class TinyHistory:
    """A ``motion_actions`` model's history after a window: its latent frames ``(B, T_h, C, h, w)``
    and the raw actions ``(B, H, A)`` of the window that ended in the last of them."""

    latents: torch.Tensor
    actions: torch.Tensor

    def detach(self) -> TinyHistory:
        return TinyHistory(self.latents.detach(), self.actions.detach())

    @property
    def shape(self):
        return self.latents.shape


@dataclass
class TinyContext(WindowContext):
    """A ``motion_actions`` model's window context: ``previous_actions`` ``(B, H, A)``, normalised,
    are the window before's (zeros for a window that has none: the first, or one whose earlier
    frame is its own)."""

    previous_actions: torch.Tensor | None = None


def first_windows(history: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: which windows of a motion-context history ``(B, T_h, ...)`` are first windows,
    with one frame and none before it (a history of one frame, or, as training and the first
    window's context give it, its own frame twice)."""
    if history.shape[1] < 2:
        return torch.ones(history.shape[0], dtype=torch.bool, device=history.device)
    return (history[:, -2] == history[:, -1]).flatten(1).all(1)


def _coords(x: torch.Tensor) -> torch.Tensor:
    """Append two channels of pixel coordinates in [-1, 1] (CoordConv): lets a conv net
    place a small object at a precise position, which plain convolutions do poorly."""
    B, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"))[None].expand(B, -1, -1, -1)
    return torch.cat([x, grid], dim=1)


class CoordConv(nn.Module):
    def __init__(self, conv: nn.Module):
        super().__init__()
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(_coords(x))


class VAE(nn.Module):
    """Convolutional VAE; ``downsamplings`` stride-2 stages (3: a frame of side S has a latent of
    side S/8; each stage past the third keeps ``4 * base`` channels)."""

    def __init__(self, base: int = 32, latent: int = 4, downsamplings: int = 3):
        super().__init__()
        c = base
        widths = [c, 2 * c] + [4 * c] * (downsamplings - 2)
        enc: list[nn.Module] = []
        cin = 3
        for w in widths:
            enc += [CoordConv(nn.Conv2d(cin + 2, w, 4, 2, 1)), nn.SiLU()]
            cin = w
        self.enc = nn.Sequential(*enc, nn.Conv2d(cin, cin, 3, 1, 1), nn.SiLU(), nn.Conv2d(cin, 2 * latent, 1))
        dec: list[nn.Module] = [CoordConv(nn.Conv2d(latent + 2, cin, 3, 1, 1)), nn.SiLU(),
                                nn.Conv2d(cin, cin, 3, 1, 1), nn.SiLU()]
        for w in widths[::-1][1:] + [3]:
            dec += [CoordConv(nn.ConvTranspose2d(cin + 2, w, 4, 2, 1)), nn.SiLU()]
            cin = w
        self.dec = nn.Sequential(*dec[:-1])  # no activation after the last layer (a sigmoid in decode)
        self.latent = latent
        with torch.no_grad():  # start with a small posterior variance
            self.enc[-1].bias[latent:].fill_(-6.0)

    def encode_dist(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (N, 3, S, S)`` in [0, 1] -> mean, log-variance ``(N, C, S/2**d, S/2**d)``."""
        h = self.enc(x * 2 - 1)
        return h[:, : self.latent], h[:, self.latent:].clamp(-12, 6)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.dec(z))


class StateHead(nn.Module):
    """Latent frame -> ``[px, py, cos(theta), sin(theta)]``."""

    def __init__(self, latent_numel: int, bound: float, width: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Flatten(), nn.Linear(latent_numel, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
            nn.Linear(width, 4),
        )
        self.bound = bound

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.net(z)
        return torch.cat([out[:, :2] * self.bound, out[:, 2:]], dim=1)


class StateReader(nn.Module):
    """Frames -> ``[px, py, cos, sin]``: reads the state back from (imagined) pixels.

    Trained on real frames and on the VAE's reconstructions, so that it reads decoded
    imaginations as well as recorded frames. Steering uses the critic, and the metrics read
    frames with the fitted renderer (``pipeline.sim.fit``); they report this reader's own error
    (``learned_reader_error_real_frames``).
    """

    def __init__(self, image_size: int, bound: float, c: int = 32):
        super().__init__()
        n = image_size // 8
        self.net = nn.Sequential(
            CoordConv(nn.Conv2d(3 + 2, c, 3, 1, 1)), nn.GroupNorm(8, c), nn.SiLU(),
            nn.Conv2d(c, c, 4, 2, 1), nn.GroupNorm(8, c), nn.SiLU(),
            CoordConv(nn.Conv2d(c + 2, 2 * c, 4, 2, 1)), nn.GroupNorm(8, 2 * c), nn.SiLU(),
            nn.Conv2d(2 * c, 2 * c, 4, 2, 1), nn.SiLU(),
            nn.Flatten(), nn.Linear(2 * c * n * n, 256), nn.SiLU(), nn.Linear(256, 4),
        )
        self.image_size = image_size
        self.bound = bound

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        out = self.net(resize_frames(frames, self.image_size) * 2 - 1)
        return torch.cat([out[:, :2] * self.bound, out[:, 2:]], dim=1)


def state_targets(state: torch.Tensor) -> torch.Tensor:
    """``[px, py, theta] -> [px, py, cos, sin]``."""
    return torch.stack([state[..., 0], state[..., 1], state[..., 2].cos(), state[..., 2].sin()], dim=-1)


def to_state(pred: torch.Tensor) -> torch.Tensor:
    """``[px, py, cos, sin] -> [px, py, theta]``."""
    return torch.stack([pred[..., 0], pred[..., 1], torch.atan2(pred[..., 3], pred[..., 2])], dim=-1)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, emb: int):
        super().__init__()
        self.n1 = nn.GroupNorm(min(8, cin), cin)
        self.c1 = nn.Conv2d(cin, cout, 3, 1, 1)
        self.film = nn.Linear(emb, 2 * cout)
        self.n2 = nn.GroupNorm(min(8, cout), cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        h = self.c1(F.silu(self.n1(x)))
        scale, shift = self.film(e)[:, :, None, None].chunk(2, dim=1)
        h = self.n2(h) * (1 + scale) + shift
        h = self.c2(F.silu(h))
        return self.skip(x) + h


class Denoiser(nn.Module):
    """U-Net over the latent grid; widths ``hidden`` at resolutions h, h/2, h/4, ..."""

    def __init__(self, window: int, latent: int, action_dim: int, hidden: list[int], emb: int = 128,
                 cond_frames: int = 1, action_steps: int | None = None):
        super().__init__()
        self.window, self.latent = window, latent
        na = (action_steps or window) * action_dim
        cin = window * latent + cond_frames * latent + na + 4 * cond_frames + 2
        self.emb = nn.Sequential(nn.Linear(64 + na + 4 * cond_frames, emb), nn.SiLU(),
                                 nn.Linear(emb, emb))
        self.stem = nn.Conv2d(cin, hidden[0], 3, 1, 1)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        for i, w in enumerate(hidden):
            self.down.append(ResBlock(hidden[max(i - 1, 0)] if i else hidden[0], w, emb))
            if i < len(hidden) - 1:
                self.downsample.append(nn.Conv2d(w, w, 3, 2, 1))
        self.mid = ResBlock(hidden[-1], hidden[-1], emb)
        self.up = nn.ModuleList()
        for i in reversed(range(len(hidden) - 1)):
            self.up.append(ResBlock(hidden[i + 1] + hidden[i], hidden[i], emb))
        self.out_norm = nn.GroupNorm(min(8, hidden[0]), hidden[0])
        self.out = nn.Conv2d(hidden[0], window * latent, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, actions: torch.Tensor, c_noise: torch.Tensor,
                state: torch.Tensor) -> torch.Tensor:
        """``x (B, H*C, h, w)``, ``cond (B, F*C, h, w)``, ``actions (B, H, A)``, ``c_noise (B,)``, ``state (B, 4F)``
        (``F`` conditioning frames)."""
        B, _, h, w = x.shape
        a = torch.cat([actions.reshape(B, -1), state], dim=1)
        e = self.emb(torch.cat([edm.timestep_embedding(c_noise, 64), a], dim=1))
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"))[None].expand(B, -1, -1, -1)
        h_ = self.stem(torch.cat([x, cond, a[:, :, None, None].expand(-1, -1, h, w), grid], dim=1))
        skips = []
        for i, block in enumerate(self.down):
            h_ = block(h_, e)
            if i < len(self.downsample):
                skips.append(h_)
                h_ = self.downsample[i](h_)
        h_ = self.mid(h_, e)
        for block in self.up:
            s = skips.pop()
            h_ = F.interpolate(h_, size=s.shape[-2:], mode="nearest")
            h_ = block(torch.cat([h_, s], dim=1), e)
        return self.out(F.silu(self.out_norm(h_)))


class MLPBlock(nn.Module):
    def __init__(self, width: int, emb: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.l1 = nn.Linear(width, width)
        self.film = nn.Linear(emb, 2 * width)
        self.l2 = nn.Linear(width, width)

    def forward(self, h: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(e).chunk(2, dim=1)
        y = self.l1(F.silu(self.norm(h))) * (1 + scale) + shift
        return h + self.l2(F.silu(y))


class MLPDenoiser(nn.Module):
    """Residual MLP over the flattened window (FiLM by noise level and actions).

    On a 2-core CPU its training step is about 5x faster than the U-Net's at a 4x4 latent
    grid (convolution backward dominates there), which is what lets the default profile
    train in minutes.
    """

    def __init__(self, window: int, latent_shape: tuple[int, int, int], action_dim: int, width: int, blocks: int,
                 emb: int = 128, cond_frames: int = 1, action_steps: int | None = None):
        super().__init__()
        C, h, w = latent_shape
        self.out_dim = window * C * h * w
        na = (action_steps or window) * action_dim
        self.emb = nn.Sequential(nn.Linear(64 + na + 4 * cond_frames, emb), nn.SiLU(),
                                 nn.Linear(emb, emb))
        self.inp = nn.Linear(self.out_dim + cond_frames * (C * h * w + 4) + na, width)
        self.blocks = nn.ModuleList([MLPBlock(width, emb) for _ in range(blocks)])
        self.out_norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, self.out_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, actions: torch.Tensor, c_noise: torch.Tensor,
                state: torch.Tensor) -> torch.Tensor:
        B = x.shape[0]
        a = torch.cat([actions.reshape(B, -1), state], dim=1)
        e = self.emb(torch.cat([edm.timestep_embedding(c_noise, 64), a], dim=1))
        h = self.inp(torch.cat([x.reshape(B, -1), cond.reshape(B, -1), a], dim=1))
        for blk in self.blocks:
            h = blk(h, e)
        return self.out(F.silu(self.out_norm(h))).view_as(x)


class MeanNet(nn.Module):
    """Deterministic regressor of a window's conditional mean change (``mean_head``).

    Residual MLP over (current latent frame, actions, state read from the frame). With it the
    diffusion only models the residual around this mean: a denoiser that conditions weakly
    then spreads outcomes around the right centre instead of around the marginal.
    """

    def __init__(self, window: int, latent_shape: tuple[int, int, int], action_dim: int, width: int, blocks: int,
                 cond_frames: int = 1, action_steps: int | None = None):
        super().__init__()
        C, h, w = latent_shape
        self.out_dim = window * C * h * w
        self.window, self.latent_shape = window, latent_shape
        self.inp = nn.Linear(cond_frames * (C * h * w + 4) + (action_steps or window) * action_dim, width)
        self.blocks = nn.ModuleList([nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.SiLU(),
                                                   nn.Linear(width, width)) for _ in range(blocks)])
        self.out = nn.Sequential(nn.LayerNorm(width), nn.SiLU(), nn.Linear(width, self.out_dim))

    def forward(self, cond: torch.Tensor, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        B = cond.shape[0]
        h = self.inp(torch.cat([cond.reshape(B, -1), actions.reshape(B, -1), state], dim=1))
        for blk in self.blocks:
            h = h + blk(h)
        return self.out(h).view(B, self.window, *self.latent_shape)


class TinyLatentDiffusion(WorldModel):
    """The embedded world model. Build with :meth:`from_spec`, load with :func:`load`."""

    name = "tiny_latent_diffusion"

    def __init__(self, spec: TinySpec):
        super().__init__()
        if spec.image_size % 32 != 0:
            raise ValueError(f"world_model.image_size must be a multiple of 32, got {spec.image_size}")
        self.spec = spec
        self.window = spec.window
        self.vae = VAE(spec.vae_base_channels, spec.latent_channels, spec.vae_downsamplings)
        h = spec.image_size // 2 ** spec.vae_downsamplings
        self.latent_frame_shape = (spec.latent_channels, h, h)
        self.state_head = StateHead(spec.latent_channels * h * h, spec.bound)
        self.reader = StateReader(spec.image_size, spec.bound)
        self.reader_trained = True  # False: world_model.train.reader was off (its weights are the initial ones)
        F_ = 2 if spec.motion_context else 1
        A_ = spec.window * (2 if spec.motion_actions else 1)  # action steps the networks see
        if spec.denoiser_arch == "unet":
            self.denoiser = Denoiser(spec.window, spec.latent_channels, spec.action_dim, list(spec.denoiser_hidden),
                                     cond_frames=F_, action_steps=A_)
        elif spec.denoiser_arch == "mlp":
            self.denoiser = MLPDenoiser(spec.window, self.latent_frame_shape, spec.action_dim, spec.denoiser_width,
                                        spec.denoiser_blocks, cond_frames=F_, action_steps=A_)
        else:
            raise ValueError(f"world_model.denoiser_arch must be 'mlp' or 'unet', got {spec.denoiser_arch!r}")
        self.mean_net = (MeanNet(spec.window, self.latent_frame_shape, spec.action_dim, spec.denoiser_width,
                                 spec.denoiser_blocks, cond_frames=F_, action_steps=A_) if spec.mean_head else None)
        # the first window's own mean head: one frame, the window's own actions
        self.first_mean_net = (MeanNet(spec.window, self.latent_frame_shape, spec.action_dim, spec.denoiser_width,
                                       spec.denoiser_blocks) if spec.first_window_head else None)
        C = spec.latent_channels
        # statistics fitted on the training data (saved with the weights)
        self.register_buffer("latent_mean", torch.zeros(C))
        self.register_buffer("latent_std", torch.ones(C))
        self.register_buffer("delta_scale", torch.ones(()))
        self.register_buffer("residual_scale", torch.ones(()))
        self.register_buffer("spread_gains", torch.ones(len(SPREAD_STEPS)))

    @property
    def spread_correction(self) -> bool:
        """Sample with the fitted spread gains (``spec.spread_correction``; saved with the model);
        set False for the raw Euler sampler."""
        return bool(self.spec.spread_correction)

    @spread_correction.setter
    def spread_correction(self, on: bool) -> None:
        self.spec.spread_correction = bool(on)

    # --- diffusion ---------------------------------------------------------------------
    def noise_shape(self, context: WindowContext | None = None) -> tuple[int, ...]:
        return (self.window, *self.latent_frame_shape)

    def sigmas(self, steps: int | None = None) -> torch.Tensor:
        s = self.spec
        return karras(steps or s.sampling_steps, s.sigma_min, s.sigma_max, s.rho)

    def spread_gain(self, steps: int | None = None) -> float:
        """The fitted gain of ``steps``-step Euler's spread (see :func:`fit_spread_gains`): 1 when the
        correction is off, for one or two steps (their first step lands next to the clean estimate at
        sigma_max: there is no spread to restore) and from the reference count up."""
        n = int(steps or self.spec.sampling_steps)
        if not self.spread_correction or n < SPREAD_STEPS[0] or n >= SPREAD_REFERENCE_STEPS:
            return 1.0
        xs = np.log([*SPREAD_STEPS, SPREAD_REFERENCE_STEPS])
        ys = [*self.spread_gains.tolist(), 1.0]
        return float(np.interp(np.log(n), xs, ys))

    def denoise(self, x: torch.Tensor, sigma: torch.Tensor, context: WindowContext) -> torch.Tensor:
        B = x.shape[0]
        sigma = sigma.reshape(-1).to(x.dtype).expand(B) if sigma.numel() == 1 else sigma.to(x.dtype)
        c_skip, c_out, c_in, c_noise = edm.preconditioning(sigma, self.spec.sigma_data)
        cond, state = self._conditioning(context.history)
        f = self.denoiser((x * c_in[:, None, None, None, None]).flatten(1, 2), cond, self._action_input(context),
                          c_noise, state)
        f = f.view_as(x)
        return c_skip[:, None, None, None, None] * x + c_out[:, None, None, None, None] * f

    def _cond_state(self, cond: torch.Tensor) -> torch.Tensor:
        """The state read from the current frame: an explicit, easy-to-use summary of it."""
        state = self.state_head(self._unnorm(cond))
        return torch.cat([state[:, :2] / self.spec.bound, state[:, 2:]], dim=1)

    def _conditioning(self, history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What a window is conditioned on: its current latent frame and the state read from it
        ``((B, C, h, w), (B, 4))``; with ``motion_context`` the frame one window earlier (the current
        one where the history holds one frame) stacked before them ``((B, 2C, h, w), (B, 8))``."""
        cur = history[:, -1]
        if not self.spec.motion_context:
            return cur, self._cond_state(cur)
        prev = history[:, -2] if history.shape[1] >= 2 else cur
        frames = torch.cat([prev, cur])
        states = self._cond_state(frames)
        B = cur.shape[0]
        return torch.cat([prev, cur], dim=1), torch.cat([states[:B], states[B:]], dim=1)

    def window_mean(self, context: WindowContext, first_head: bool = True) -> torch.Tensor:
        """The mean head's predicted change ``(B, H, C, h, w)`` (in units of ``delta_scale``); 0 without one.
        With ``first_window_head`` (and ``first_head``), the first windows' (:func:`first_windows`)
        from their own head."""
        if self.mean_net is None:
            return torch.zeros(())
        cond, state = self._conditioning(context.history)
        mean = self.mean_net(cond, self._action_input(context), state)
        if self.first_mean_net is None or not first_head:
            return mean
        first = first_windows(context.history)
        if not bool(first.any()):
            return mean
        C = self.latent_frame_shape[0]
        own = self.first_mean_net(cond[:, -C:], context.actions, state[:, -4:])  # the current frame's
        return torch.where(first.view(-1, *[1] * (mean.dim() - 1)), own, mean)

    def to_latents(self, x0: torch.Tensor, context: WindowContext) -> torch.Tensor:
        if self.mean_net is None:
            return context.history[:, -1:] + self.delta_scale * x0
        return context.history[:, -1:] + self.delta_scale * (self.window_mean(context) + self.residual_scale * x0)

    def to_x(self, future: torch.Tensor, context: WindowContext) -> torch.Tensor:
        """Inverse of :meth:`to_latents` (training targets)."""
        delta = (future - context.history[:, -1:]) / self.delta_scale
        if self.mean_net is None:
            return delta
        return (delta - self.window_mean(context)) / self.residual_scale

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions / self.spec.action_scale

    def context(self, history, actions: torch.Tensor) -> WindowContext:
        """A window's context from its history (latent frames ``(B, T_h, ...)``, or with
        ``motion_actions`` a :class:`TinyHistory` that also holds the window before's actions) and
        its raw actions ``(B, H, A)``. With ``motion_actions`` a :class:`TinyContext`: a history
        given as frames alone (the first window's) has no earlier window, whose actions are zeros,
        as in training."""
        prev = None
        if isinstance(history, TinyHistory):
            history, prev = history.latents, history.actions
        if not self.spec.motion_actions:
            return WindowContext(history=history, actions=self.normalize_actions(actions))
        prev = torch.zeros_like(actions) if prev is None else prev.to(actions.dtype)
        return TinyContext(history=history, actions=self.normalize_actions(actions),
                           previous_actions=self.normalize_actions(prev))

    def _action_input(self, context: WindowContext) -> torch.Tensor:
        """The actions the networks see: the window's; with ``motion_actions`` the window before's first."""
        if not self.spec.motion_actions:
            return context.actions
        return torch.cat([context.previous_actions, context.actions], dim=1)

    def next_history(self, history, window_latents: torch.Tensor, actions: torch.Tensor | None = None):
        """The last generated frame conditions the next window; with ``reproject_context`` it is
        decoded and encoded again first, which puts it back among the latents the encoder makes
        (generated latents drift off them, and the state the next window reads drifts with them).
        With ``motion_context`` the current frame stays in the history, before the new one; with
        ``motion_actions`` the history is a :class:`TinyHistory` that also keeps this window's raw
        ``actions`` (the next window's ``previous_actions``)."""
        if isinstance(history, TinyHistory):
            history = history.latents
        last = window_latents[:, -1:]
        if self.spec.reproject_context:
            last = self.encode_frames(self.vae.decode(self._unnorm(last[:, 0])))[:, None]
        if not self.spec.motion_context:
            return last
        frames = torch.cat([history[:, -1:], last], dim=1)
        if not self.spec.motion_actions:
            return frames
        if actions is None:
            raise ValueError("a world_model.motion_actions model's next history needs the window's actions")
        return TinyHistory(frames, actions)

    # --- pixels ------------------------------------------------------------------------
    def _norm(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def _unnorm(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.latent_std[:, None, None] + self.latent_mean[:, None, None]

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, 3, S, S)`` in [0, 1] -> normalised latent frames ``(N, C, h, w)``."""
        mean, _ = self.vae.encode_dist(resize_frames(frames, self.spec.image_size))
        return self._norm(mean)

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        B, V, T = video.shape[:3]
        if V != 1:
            raise ValueError(f"{self.name} has one camera view, got video with {V}")
        z = self.encode_frames(video.reshape(B * T, *video.shape[3:]))
        return z.view(B, T, *z.shape[1:])

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        B, T = latents.shape[:2]
        x = self.vae.decode(self._unnorm(latents.reshape(B * T, *latents.shape[2:])))
        return x.view(B, 1, T, *x.shape[1:])

    # --- reading the state back --------------------------------------------------------
    def read_latent_state(self, latents: torch.Tensor) -> torch.Tensor:
        """``[px, py, theta]`` of latent frames ``(B, T, C, h, w) -> (B, T, 3)``."""
        B, T = latents.shape[:2]
        pred = self.state_head(self._unnorm(latents.reshape(B * T, *latents.shape[2:])))
        return to_state(pred).view(B, T, 3)

    def read_state(self, video: torch.Tensor) -> torch.Tensor:
        """``[px, py, theta]`` read from frames ``(B, 1, T, 3, H, W) -> (B, T, 3)`` by the state reader."""
        B, V, T = video.shape[:3]
        pred = self.reader(video.reshape(B * V * T, *video.shape[3:]))
        return to_state(pred).view(B, V, T, 3)[:, 0]

    # --- persistence -------------------------------------------------------------------
    def checkpoint(self) -> dict:
        return {"format": FORMAT, "spec": asdict(self.spec), "state_dict": self.state_dict(),
                "reader_trained": self.reader_trained}

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "TinyLatentDiffusion":
        if ckpt.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} checkpoint (format {ckpt.get('format')!r})")
        model = cls(TinySpec(**{**LEGACY_SPEC, **ckpt["spec"]}))
        state = dict(ckpt["state_dict"])
        state.setdefault("residual_scale", torch.ones(()))  # checkpoints from before the mean head
        state.setdefault("spread_gains", torch.ones(len(SPREAD_STEPS)))  # ... and before the spread gains
        model.load_state_dict(state)
        model.reader_trained = bool(ckpt.get("reader_trained", True))
        return model.eval()


@torch.no_grad()
def fit_spread_gains(model: WorldModel, context: WindowContext, generator: torch.Generator,
                     steps: tuple[int, ...] = SPREAD_STEPS, reference: int = SPREAD_REFERENCE_STEPS) -> torch.Tensor:
    """Spread gains of few-step Euler against the converged ODE, on the windows of ``context``.

    With the same noises, for each step count ``n``: the std of the ``n``-step solution's deviation
    from the first clean estimate (at ``sigma_max``, the conditional mean), and the same for the
    ``reference``-step solution; the gain is their ratio. Euler's step from ``sigma`` to ``sigma'``
    multiplies a Gaussian's deviation by ``(s^2 + sigma sigma') / ((s^2 + sigma^2)(s^2 + sigma'^2))^0.5 <= 1``,
    so 5 steps from sigma 80 keep about half of the spread whatever the data's scale ``s``; the gain
    corrects the solver, it is fitted on the model's own ODE, not on the data (the correction is
    off while it runs).
    """
    noise = torch.randn(context.batch_size, *model.noise_shape(context), generator=generator)
    first = model.denoise(model.initial_x(noise), model.sigmas(reference)[:1].expand(len(noise)), context)
    was = getattr(model, "spread_correction", None)
    if was is not None:
        model.spread_correction = False
    try:
        def spread(n: int) -> float:
            return float((model.sample_x0(noise, context, n) - first).std())

        ref = spread(reference)
        return torch.tensor([ref / max(spread(n), 1e-12) for n in steps])
    finally:
        if was is not None:
            model.spread_correction = was


def karras(steps: int, sigma_min: float, sigma_max: float, rho: float) -> torch.Tensor:
    return edm.karras_sigmas(steps, sigma_min, sigma_max, rho)
