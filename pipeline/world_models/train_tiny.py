"""Training the embedded world model from a LeRobot dataset's frames.

Phases: (1) VAE + state head on single frames; (2) the latent statistics; (3) the EDM
denoiser on windows of latent frames, with an EMA of its weights used for sampling;
(4) the sampler's spread gains (few-step Euler against the converged ODE).
Batches are drawn from a seeded generator whose state is checkpointed with the
weights, so a resumed run continues exactly where the killed one stopped.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.config import WorldModelTrainConfig
from pipeline.data.frames import Frames
from pipeline.training.checkpoint import load_state, save_state
from pipeline.training.loop import Loop
from pipeline.world_models import edm
from pipeline.world_models.tiny import SPREAD_STEPS, TinyHistory, TinyLatentDiffusion, fit_spread_gains, state_targets

log = logging.getLogger(__name__)

HEADING_WEIGHT = torch.tensor([1.0, 1.0, 4.0, 4.0])


@dataclass
class TrainData:
    """Frames as tensors: images float [0, 1] ``(N, 3, S, S)``; window starts per split."""

    images: torch.Tensor
    targets: torch.Tensor  # [px, py, cos, sin]
    actions: torch.Tensor  # (N, A)
    frame_rows: torch.Tensor  # rows usable as single training frames
    window_starts: torch.Tensor  # rows s with s + H inside the same episode
    rollout_starts: torch.Tensor | None = None  # rows s with s + K H inside the same episode (K > 1)
    previous_rows: torch.Tensor | None = None  # (N,) the row H frames earlier in the episode, else the row itself


def split_episodes(n_episodes: int, holdout_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) episode indices; at least one held out when there are >= 2 episodes."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    order = rng.permutation(n_episodes)
    n_hold = int(round(n_episodes * holdout_fraction))
    if n_episodes >= 2:
        n_hold = min(max(n_hold, 1), n_episodes - 1)
    else:
        n_hold = 0
    return np.sort(order[n_hold:]), np.sort(order[:n_hold])


def window_starts(frames: Frames, episodes: np.ndarray, H: int) -> np.ndarray:
    """Rows ``s`` whose window ``s+1 .. s+H`` lies in the same episode."""
    out = []
    for e in episodes:
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        if L - 1 - H >= 0:
            out.append(np.arange(a, a + L - H))
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def previous_rows(frames: Frames, H: int) -> np.ndarray:
    """For every row, the row ``H`` frames earlier in its episode; the row itself within the first
    ``H`` frames (where the imagination, too, has only its first frame)."""
    prev = np.arange(len(frames.images), dtype=np.int64)
    for a, L in zip(frames.starts, frames.lengths):
        a, L = int(a), int(L)
        prev[a + H:a + L] -= H
    return prev


def make_train_data(frames: Frames, episodes: np.ndarray, H: int, rollout_windows: int = 1,
                    motion_context: bool = False) -> TrainData:
    rows = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in episodes])
    images = torch.from_numpy(frames.images).permute(0, 3, 1, 2).contiguous()
    return TrainData(
        images=images,  # uint8; converted per batch
        targets=state_targets(torch.from_numpy(frames.state)),
        actions=torch.from_numpy(frames.action),
        frame_rows=torch.from_numpy(rows),
        window_starts=torch.from_numpy(window_starts(frames, episodes, H)),
        rollout_starts=(torch.from_numpy(window_starts(frames, episodes, H * rollout_windows))
                        if rollout_windows > 1 else None),
        previous_rows=torch.from_numpy(previous_rows(frames, H)) if motion_context else None,
    )


def foreground_weight(images_u8: torch.Tensor, sample: int = 2048) -> torch.Tensor:
    """Per-pixel static scene (median over frames) used to up-weight the moving car."""
    idx = torch.linspace(0, len(images_u8) - 1, min(sample, len(images_u8))).long()
    return images_u8[idx].float().median(dim=0).values / 255.0


def _frames_f(images_u8: torch.Tensor) -> torch.Tensor:
    return images_u8.float() / 255.0


class TinyTrainer:
    """Trains a :class:`TinyLatentDiffusion` with checkpoints in ``resume_dir``."""

    def __init__(self, model: TinyLatentDiffusion, data: TrainData, s: WorldModelTrainConfig, seed: int, resume_dir: Path,
                 on_log: Callable[[dict, int], None] | None = None, progress: bool = True):
        self.model, self.data, self.s = model, data, s
        self.resume_path = Path(resume_dir) / "train_state.pt"
        self.on_log = on_log or (lambda m, step: None)
        self.progress = progress
        self.gen = torch.Generator().manual_seed(int(seed))
        self.ema = copy.deepcopy(model.denoiser).requires_grad_(False)
        self.opt_vae = torch.optim.Adam(list(model.vae.parameters()) + list(model.state_head.parameters()), lr=s.lr)
        self.opt_den = torch.optim.Adam(model.denoiser.parameters(), lr=s.lr)
        self.opt_read = torch.optim.Adam(model.reader.parameters(), lr=s.lr)
        self.opt_mean = torch.optim.Adam(model.mean_net.parameters(), lr=s.lr) if model.mean_net is not None else None
        first = getattr(model, "first_mean_net", None)
        self.opt_first = torch.optim.Adam(first.parameters(), lr=s.lr) if first is not None else None
        # the first window's head draws its batches from a generator of its own: the other phases
        # draw what they would without it
        self.gen_first = torch.Generator().manual_seed(int(seed) + 1)
        # the fits' own generators: fixed, or drawn from the training's own seed when it has one
        self.fit_seeds = {base: base if s.seed is None else int(np.random.SeedSequence([s.seed, base]).generate_state(1)[0])
                          for base in (4321, 1234)}
        self.phase, self.step = "vae", 0
        self.resumed_from: dict | None = None
        self.latents: torch.Tensor | None = None
        self.background = foreground_weight(data.images)
        model.reader_trained = bool(s.reader)
        self.history: list[dict] = []

    # --- checkpoints -------------------------------------------------------------------
    def _save(self) -> None:
        save_state(self.resume_path, {
            "phase": self.phase, "step": self.step, "model": self.model.state_dict(), "ema": self.ema.state_dict(),
            "opt_vae": self.opt_vae.state_dict(), "opt_den": self.opt_den.state_dict(),
            "opt_read": self.opt_read.state_dict(),
            "opt_mean": self.opt_mean.state_dict() if self.opt_mean is not None else None,
            "opt_first": self.opt_first.state_dict() if self.opt_first is not None else None,
            "gen": self.gen.get_state(), "gen_first": self.gen_first.get_state(), "history": self.history,
        })

    def try_resume(self) -> bool:
        st = load_state(self.resume_path)
        if st is None:
            return False
        try:
            self.model.load_state_dict(st["model"])
            self.ema.load_state_dict(st["ema"])
            self.opt_vae.load_state_dict(st["opt_vae"])
            self.opt_den.load_state_dict(st["opt_den"])
            self.opt_read.load_state_dict(st["opt_read"])
            if self.opt_mean is not None:
                self.opt_mean.load_state_dict(st["opt_mean"])
            if self.opt_first is not None:
                self.opt_first.load_state_dict(st["opt_first"])
                self.gen_first.set_state(st["gen_first"])
            self.gen.set_state(st["gen"])
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError):
            return False  # a checkpoint of another architecture: start over
        self.phase, self.step, self.history = st["phase"], st["step"], st.get("history", [])
        self.resumed_from = {"phase": self.phase, "step": self.step}
        return True

    # --- phases ------------------------------------------------------------------------
    def train(self) -> None:
        if self.phase == "vae":
            self._train_vae()
            self.phase, self.step = "reader", 0
            self._save()
        self._fit_latent_stats()
        if self.phase == "reader":
            self._train_reader()
            self.phase, self.step = "mean", 0
            self._save()
        if self.phase == "mean":
            if self.model.mean_net is not None:
                self._train_mean()
            self.phase, self.step = "first_mean", 0
            self._save()
        if self.phase == "first_mean":
            if self.opt_first is not None:
                self._train_first_mean()
            self.phase, self.step = "denoiser", 0
            self._save()
        self._fit_residual_scale()
        if self.phase == "denoiser":
            self._train_denoiser()
            self.phase, self.step = "done", 0
            self._save()
        self.model.denoiser.load_state_dict(self.ema.state_dict())
        self._fit_spread_gains()

    @torch.no_grad()
    def _fit_spread_gains(self) -> None:
        """The sampler's spread gains (``tiny.fit_spread_gains``) on training windows, with the EMA
        weights; a seeded generator of its own, so resuming does not change them."""
        m, d = self.model, self.data
        if not m.spec.spread_correction or len(d.window_starts) == 0:
            return
        g = torch.Generator().manual_seed(self.fit_seeds[4321])
        r = d.window_starts[torch.randint(len(d.window_starts), (self.s.spread_windows,), generator=g)]
        ctx, _ = self._windows(r)
        was = m.denoiser.training
        m.denoiser.eval()
        m.spread_gains.copy_(fit_spread_gains(m, ctx, g))
        m.denoiser.train(was)
        log.info("spread gains (Euler steps %s): %s", SPREAD_STEPS, m.spread_gains.tolist())

    def _run(self, opt, total: int, desc: str, step_fn, log_offset: int = 0, **kw) -> None:
        """One phase: ``step_fn`` on the :class:`~pipeline.training.loop.Loop` from ``self.step``
        (its logs at ``log_offset + step``, checkpoints with the phase)."""
        def save(step: int) -> None:
            self.step = step
            self._save()

        loop = Loop(opt, total, self.s.lr, desc=desc, step=self.step, checkpoint_every=self.s.checkpoint_every,
                    save=save, on_log=lambda metrics, step: self.on_log(metrics, log_offset + step),
                    progress=self.progress, **kw)
        self.step = loop.run(step_fn)

    def _train_vae(self) -> None:
        m, s, d = self.model, self.s, self.data
        m.vae.train()
        bg = self.background

        def step_fn(step: int):
            rows = d.frame_rows[torch.randint(len(d.frame_rows), (s.batch_size,), generator=self.gen)]
            x = _frames_f(d.images[rows])
            mean, logvar = m.vae.encode_dist(x)
            z = mean + (0.5 * logvar).exp() * torch.randn(mean.shape, generator=self.gen)
            recon = m.vae.decode(z)
            fg = ((x - bg).abs().sum(1, keepdim=True) > 0.03).float()
            w = 1.0 + s.foreground_weight * fg
            rec = (w * (recon - x) ** 2).mean()
            st = F.mse_loss(m.state_head(mean), d.targets[rows])
            kl = 0.5 * (mean**2 + logvar.exp() - 1 - logvar).mean()
            loss = rec + s.state_loss_weight * st + s.kl_weight * kl
            return loss, lambda: {"vae/recon_mse": float(((recon.detach() - x) ** 2).mean()),
                                  "vae/state_mse": st.item(), "vae/kl": kl.item()}

        self._run(self.opt_vae, s.vae_steps, "world model: VAE + state head", step_fn)
        m.vae.eval()

    @torch.no_grad()
    def _fit_latent_stats(self) -> None:
        m, d = self.model, self.data
        means = []
        for a in range(0, len(d.images), 2048):
            means.append(m.vae.encode_dist(_frames_f(d.images[a:a + 2048]))[0])
        z = torch.cat(means)
        # reconstructions (uint8) for the state reader
        self.reconstructions = torch.cat([
            (m.vae.decode(z[a:a + 2048]) * 255).round().to(torch.uint8)
            for a in range(0, len(z), 2048)]) if self.s.reader else None
        zt = z[d.frame_rows]
        m.latent_mean.copy_(zt.mean(dim=(0, 2, 3)))
        m.latent_std.copy_(zt.std(dim=(0, 2, 3)).clamp_min(1e-4))
        self.latents = m._norm(z)
        H = m.window
        ws = d.window_starts
        if len(ws):
            offs = torch.arange(1, H + 1)
            fut = self.latents[ws[:, None] + offs[None]]
            delta = fut - self.latents[ws][:, None]
            m.delta_scale.copy_(delta.std().clamp_min(1e-4) / m.spec.sigma_data)

    def _train_reader(self) -> None:
        """The state reader on real frames and (half of each batch) the VAE's reconstructions;
        with ``reader`` off, only the draws of its batches (the generator then stands where
        training would leave it)."""
        m, s, d = self.model, self.s, self.data
        if not s.reader:
            for _ in range(self.step, s.reader_steps):
                torch.randint(len(d.frame_rows), (s.batch_size * 2,), generator=self.gen)
            self.step = s.reader_steps
            return
        recon = self.reconstructions
        m.reader.train()

        def step_fn(step: int):
            B = s.batch_size * 2
            rows = d.frame_rows[torch.randint(len(d.frame_rows), (B,), generator=self.gen)]
            x = torch.cat([_frames_f(d.images[rows[: B // 2]]), _frames_f(recon[rows[B // 2:]])])
            # the heading (cos, sin) is the hard part at 32x32: weight it 4x
            loss = ((m.reader(x) - d.targets[rows]) ** 2 * HEADING_WEIGHT).mean()
            return loss, lambda: {"reader/mse": loss.item()}

        self._run(self.opt_read, s.reader_steps, "world model: state reader", step_fn, log_offset=s.vae_steps)
        m.reader.eval()

    def _history(self, r: torch.Tensor, dropout: float = 0.0, rows: bool = False):
        """The recorded history of windows starting at rows ``r``: their frame ``(B, 1, ...)``; with
        ``motion_context`` the frame one window earlier before it ``(B, 2, ...)``, replaced by their
        own frame in a ``dropout`` share of them (drawn from the trainer's generator). With ``rows``,
        also the rows the earlier frames are (``r`` itself where a window has its own frame twice)."""
        cur = self.latents[r][:, None]
        if not self.model.spec.motion_context:
            return (cur, r) if rows else cur
        prev = self.data.previous_rows
        if prev is None:
            raise ValueError("motion_context needs TrainData.previous_rows (make_train_data(..., motion_context=True))")
        p = prev[r]
        if dropout > 0:
            p = torch.where(torch.rand(len(r), generator=self.gen) < dropout, r, p)
        hist = torch.cat([self.latents[p][:, None], cur], dim=1)
        return (hist, p) if rows else hist

    def _windows(self, r: torch.Tensor, dropout: float = 0.0, noise: float = 0.0):
        """Context and true future latents of the windows starting at rows ``r``; ``noise`` > 0 adds
        history noise of std ``noise * |N(0, 1)|`` per window (``context_noise``, drawn from the
        trainer's generator; none drawn at 0)."""
        m, d = self.model, self.data
        H = m.window
        hist, p = self._history(r, dropout, rows=True)
        if noise > 0:
            level = noise * torch.randn(len(r), generator=self.gen).abs()
            hist = hist + level.view(-1, *[1] * (hist.dim() - 1)) * torch.randn(hist.shape, generator=self.gen)
        if m.spec.motion_actions:  # the earlier window's actions; zeros where the earlier frame is the window's own
            prev = d.actions[p[:, None] + torch.arange(H)[None]] * (p != r).to(d.actions.dtype)[:, None, None]
            hist = TinyHistory(hist, prev)
        ctx = m.context(hist, d.actions[r[:, None] + torch.arange(H)[None]])
        return ctx, self.latents[r[:, None] + torch.arange(1, H + 1)[None]]

    def _train_mean(self) -> None:
        """The mean head: MSE regression of the window's change (in units of delta_scale)."""
        m, s, d = self.model, self.s, self.data
        ws = d.window_starts
        if len(ws) == 0:
            raise ValueError(f"no episode is longer than the window ({m.window} + 1 frames); lower world_model.window")
        K = s.mean_rollout_windows
        rs = d.rollout_starts if K > 1 else None
        if rs is not None and len(rs) == 0:
            raise ValueError(f"no episode is longer than {K} windows ({K * m.window} + 1 frames); "
                             "lower world_model.train.mean_rollout_windows")
        m.mean_net.train()

        def step_fn(step: int):
            r = ws[torch.randint(len(ws), (s.denoiser_batch_size,), generator=self.gen)]
            ctx, fut = self._windows(r, s.motion_dropout, s.context_noise)
            delta = (fut - ctx.history[:, -1:]) / m.delta_scale
            mean = m.window_mean(ctx, first_head=False)  # this head's own, the first windows' too
            loss = F.mse_loss(mean, delta)
            one = loss.detach()
            logs = {}
            if s.mean_state_weight > 0:
                st = self._predicted_state_loss(ctx.history[:, -1:] + m.delta_scale * mean, r)
                loss = loss + s.mean_state_weight * st
                logs["mean/state_mse"] = st
            if rs is None:
                return loss, lambda: {"mean/mse": one.item()} | {k: v.item() for k, v in logs.items()}
            roll = self._mean_rollout_loss(rs[torch.randint(len(rs), (s.denoiser_batch_size,), generator=self.gen)], K)
            loss = 0.5 * (loss + roll)
            return loss, lambda: ({"mean/mse": one.item(), "mean/rollout_mse": roll.item()}
                                  | {k: v.item() for k, v in logs.items()})

        if s.mean_state_weight > 0:  # the state head is frozen here: it only reads the predicted frames
            m.state_head.requires_grad_(False)

        self._run(self.opt_mean, s.mean_steps, "world model: mean head", step_fn,
                  log_offset=s.vae_steps + s.reader_steps)
        m.state_head.requires_grad_(True)
        m.mean_net.eval()

    def _train_first_mean(self) -> None:
        """The first window's mean head (``first_window_head``): MSE regression of the change of
        training windows conditioned on their own frame alone (batches from ``gen_first``)."""
        m, s, d = self.model, self.s, self.data
        ws, H, C = d.window_starts, m.window, m.latent_frame_shape[0]
        m.first_mean_net.train()

        def step_fn(step: int):
            r = ws[torch.randint(len(ws), (s.denoiser_batch_size,), generator=self.gen_first)]
            cur = self.latents[r]
            ctx = m.context(cur[:, None], d.actions[r[:, None] + torch.arange(H)[None]])
            with torch.no_grad():
                cond, state = m._conditioning(ctx.history)
            delta = (self.latents[r[:, None] + torch.arange(1, H + 1)[None]] - cur[:, None]) / m.delta_scale
            loss = F.mse_loss(m.first_mean_net(cond[:, -C:], ctx.actions, state[:, -4:]), delta)
            return loss, lambda: {"first_mean/mse": loss.item()}

        self._run(self.opt_first, s.first_mean_steps, "world model: first window's mean head", step_fn,
                  log_offset=s.vae_steps + s.reader_steps + s.mean_steps)
        m.first_mean_net.eval()

    def _predicted_state_loss(self, pred: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """``mean_state_weight``'s term: the state head's read of predicted latent frames ``(B, H, ...)``
        of the windows starting at rows ``r`` against the recorded frames' states, heading weighted
        as the state reader's (:data:`HEADING_WEIGHT`)."""
        m, H = self.model, self.model.window
        read = m.state_head(m._unnorm(pred.flatten(0, 1))).view(len(r), H, 4)
        target = self.data.targets[r[:, None] + torch.arange(1, H + 1)[None]]
        return ((read - target) ** 2 * HEADING_WEIGHT).mean()

    def _mean_rollout_loss(self, r: torch.Tensor, K: int) -> torch.Tensor:
        """The mean head's squared error (units of ``delta_scale``) over ``K`` consecutive windows from
        rows ``r``, each window conditioned on the last frame the head predicted for the one before."""
        m = self.model
        hist = self._history(r)
        losses = []
        for k in range(K):
            recorded, fut = self._windows(r + k * m.window)
            # (with motion_actions the recorded context's previous_actions are the rollout's window before's)
            pred = hist[:, -1:] + m.delta_scale * m.window_mean(replace(recorded, history=hist), first_head=False)
            losses.append((((pred - fut) / m.delta_scale) ** 2).mean())
            hist = m.next_history(hist, pred, self.data.actions[(r + k * m.window)[:, None] + torch.arange(m.window)[None]])
            hist = hist.latents if isinstance(hist, TinyHistory) else hist
        return torch.stack(losses).mean()

    @torch.no_grad()
    def _fit_residual_scale(self) -> None:
        """Std of the windows' change around the mean head's prediction (1 without a mean head)."""
        m, d = self.model, self.data
        if m.mean_net is None or len(d.window_starts) == 0:
            return
        g = torch.Generator().manual_seed(self.fit_seeds[1234])
        r = d.window_starts[torch.randint(len(d.window_starts), (min(4096, 8 * len(d.window_starts)),), generator=g)]
        ctx, fut = self._windows(r)
        res = (fut - ctx.history[:, -1:]) / m.delta_scale - m.window_mean(ctx)
        m.residual_scale.copy_(res.std().clamp_min(1e-3) / m.spec.sigma_data)

    def _train_denoiser(self) -> None:
        m, s, d = self.model, self.s, self.data
        H = m.window
        ws = d.window_starts
        if len(ws) == 0:
            raise ValueError(f"no episode is longer than the window ({H} + 1 frames); lower world_model.window")
        sched = m.sigmas()[:-1]
        m.denoiser.train()

        def step_fn(step: int):
            B = s.denoiser_batch_size
            r = ws[torch.randint(len(ws), (B,), generator=self.gen)]
            ctx, fut = self._windows(r, s.motion_dropout, s.context_noise)
            with torch.no_grad():
                x0 = m.to_x(fut, ctx)
            # half log-normal (EDM), half the sampler's own noise levels
            sig = edm.sample_training_sigmas(B, self.gen, p_mean=-0.4, p_std=1.4)
            pick = sched[torch.randint(len(sched), (B,), generator=self.gen)]
            sig = torch.where(torch.rand(B, generator=self.gen) < 0.5, sig, pick)
            noise = torch.randn(x0.shape, generator=self.gen)
            xn = x0 + sig[:, None, None, None, None] * noise
            pred = m.denoise(xn, sig, ctx)
            w = edm.loss_weight(sig, m.spec.sigma_data)
            loss = (w[:, None, None, None, None] * (pred - x0) ** 2).mean()
            return loss, lambda: {"denoiser/loss": loss.item(), "denoiser/lr": self.opt_den.param_groups[0]["lr"]}

        @torch.no_grad()
        def ema() -> None:
            for pe, pm in zip(self.ema.parameters(), m.denoiser.parameters()):
                pe.lerp_(pm, 1 - s.ema)
            for be, bm in zip(self.ema.buffers(), m.denoiser.buffers()):
                be.copy_(bm)

        self._run(self.opt_den, s.denoiser_steps, "world model: denoiser", step_fn,
                  log_offset=s.vae_steps + s.reader_steps + s.mean_steps
                  + (s.first_mean_steps if self.opt_first is not None else 0), clip=1.0,
                  params=list(m.denoiser.parameters()), after_step=ema)
        m.denoiser.eval()


def training_data(cfg, frames: Frames):
    """``(train_eps, held_eps, data, spec)`` of ``stage=train_world_model`` on ``frames``: the run
    seed's held-out split, the training windows and the network's spec; a one-line error where
    the episodes are too short for the config's windows."""
    from pipeline.errors import UserError
    from pipeline.world_models.tiny import TinySpec

    wm = cfg.world_model
    train_eps, held_eps = split_episodes(frames.num_episodes, wm.train.holdout_fraction, cfg.seed)
    data = make_train_data(frames, train_eps, wm.window, wm.train.mean_rollout_windows, wm.motion_context)
    if len(data.window_starts) == 0:
        raise UserError(
            f"no wm_train episode is longer than world_model.window={wm.window} frames; lower the window "
            "or raise simulate.wm_train_horizon"
        )
    K = wm.train.mean_rollout_windows
    if data.rollout_starts is not None and len(data.rollout_starts) == 0:
        raise UserError(
            f"no wm_train episode is longer than world_model.train.mean_rollout_windows={K} windows "
            f"({K * wm.window} frames); lower it or raise simulate.wm_train_horizon"
        )
    spec = TinySpec.from_config(wm, action_dim=int(frames.action.shape[1]), action_scale=cfg.sim.max_omega,
                                bound=cfg.sim.bound)
    return train_eps, held_eps, data, spec


def fit(cfg, ctx) -> dict:
    """``stage=train_world_model world_model=tiny_latent_diffusion``: train the VAE + state head,
    the state reader, the mean head and the EDM denoiser on ``wm_train`` (resumable in
    ``ctx.resume_dir``), then measure the model (:mod:`pipeline.world_models.metrics`); writes
    ``model.pt``, ``metrics.json``, ``train_log.parquet`` and ``samples.png`` into ``ctx.out``."""
    import time

    import numpy as np
    import pandas as pd
    import torch

    from pipeline.data.frames import load_frames
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import save_state
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import CHECKPOINT
    from pipeline.world_models import metrics as M
    from pipeline.world_models.tiny import TinyLatentDiffusion

    t0 = time.perf_counter()
    wm = cfg.world_model
    if cfg.sim.image_size % wm.image_size:
        raise UserError(
            f"world_model.image_size={wm.image_size} must divide sim.image_size={cfg.sim.image_size}; "
            "choose a divisor (e.g. world_model.image_size=32)"
        )
    sim_dir = ctx.inputs["simulate"]
    frames = load_frames(sim_dir / "wm_train", size=wm.image_size)
    train_eps, held_eps, data, spec = training_data(cfg, frames)
    train_seed = cfg.seed if wm.train.seed is None else wm.train.seed  # (split and metrics: the run's seed)
    torch.manual_seed(train_seed)
    model = TinyLatentDiffusion(spec)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"world_model": wm, "seed": cfg.seed})
    curve: list[dict] = []

    def on_log(metrics: dict, step: int) -> None:
        tracker.log(metrics, step=step)
        curve.extend({"step": step, "name": k, "value": float(v)} for k, v in metrics.items())

    trainer = TinyTrainer(model, data, wm.train, train_seed, ctx.resume_dir, on_log=on_log)
    if trainer.try_resume():
        print(f"[train_world_model] resuming from {trainer.resumed_from['phase']} step {trainer.resumed_from['step']}")
        curve.extend(trainer.history)
    trainer.history = curve
    trainer.train()
    model.eval()
    save_state(ctx.out / CHECKPOINT, model.checkpoint())
    train_time = time.perf_counter() - t0

    ev = wm.eval
    metrics: dict = {"noise_dim": model.noise_dim(None), "window": wm.window, "image_size": wm.image_size,
                     "latent_frame_shape": list(model.latent_frame_shape), "train_episodes": len(train_eps),
                     "heldout_episodes": len(held_eps), "resumed_from": trainer.resumed_from}
    frames = M.inside_frames(frames, cfg.sim.bound)  # (the metrics read cars inside the arena)
    det = load_frames(sim_dir / "detection_eval", size=wm.image_size)
    gt = pd.read_parquet(sim_dir / "ground_truth" / "detection.parquet").sort_values("episode_index")
    metrics.update(M.measure(model, frames, held_eps, det, gt["p_fail"].to_numpy(), cfg.sim, ev, cfg.seed))
    M.sample_strip(model, frames, held_eps, ctx.out / "samples.png", cfg.seed, steps=min(20, ev.open_loop))
    metrics["train_time_s"] = round(train_time, 2)
    metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
    metrics = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in metrics.items()}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    write_parquet(pd.DataFrame(curve, columns=["step", "name", "value"]), ctx.out / "train_log.parquet")
    tracker.summary(metrics)
    tracker.finish()
    print(
        f"[train_world_model] noise_dim {metrics['noise_dim']}, window position error "
        f"{_fmt(metrics.get('window_position_error'))} m (median {_fmt(metrics.get('window_position_error_median'))} m, "
        f"no car drawn in {_fmt(metrics.get('window_position_car_absent_share'))} of the end frames; "
        f"copy-last-frame {_fmt(metrics.get('copy_last_frame_error'))} m), "
        f"coverage ratio {_fmt(metrics.get('coverage_ratio'))} (95% over pairs {_fmt(metrics.get('coverage_ratio_low'))}"
        f"-{_fmt(metrics.get('coverage_ratio_high'))}; read from the latent {_fmt(metrics.get('coverage_ratio_latent'))}; "
        f"position {_fmt(metrics.get('position_spread_ratio'))}), "
        f"reader error {_fmt(metrics.get('readout_error_real_frames'))} m, fail-prob corr {_fmt(metrics.get('fail_prob_corr'))}"
    )
    keys = ("noise_dim", "window_position_error", "copy_last_frame_error", "coverage_ratio", "fail_prob_corr",
            "wall_time_s")
    return {k: metrics.get(k) for k in keys}


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"
