"""Typed config schemas behind the hydra YAML, registered in hydra's ConfigStore.

``configs/config.yaml`` composes the top-level :class:`Config` with one option per
component group (``dataset``, ``world_model``, ``critic``, ``steering``, ``policy``,
``weighting``) and a ``profile`` that scales sizes. Each group option's YAML starts from
its schema here (``defaults: [<name>_schema]``), so a mistyped key or a value of the
wrong type fails at composition, and the ``__post_init__`` checks below fail before
any heavy work.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from pipeline.errors import suggest
from pipeline.fields import added_option
from pipeline.sim.dubins import DubinsParams
from pipeline.steering.options import SteerOptions


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _one_of(name: str, value: Any, choices: tuple) -> None:
    _check(value in choices, f"{name} must be one of {list(choices)}, got {value!r}")


@dataclass
class SimConfig(DubinsParams):
    """The naughty Dubins car (paper Sec. 5, Appendix D): the simulator's physical constants
    (:class:`~pipeline.sim.dubins.DubinsParams`: speed, dt, max_omega, flip_prob, disc_radius,
    bound, max_steps, goal_x) and the rendered frames.

    Args:
        image_size: rendered RGB images are image_size x image_size (paper: 128).
    """

    image_size: int = 64

    def __post_init__(self) -> None:
        _check(0.0 <= self.flip_prob <= 1.0, f"sim.flip_prob must be in [0, 1], got {self.flip_prob}")
        _check(self.disc_radius > 0, f"sim.disc_radius must be > 0, got {self.disc_radius}")
        _check(self.bound > self.disc_radius, "sim.bound must exceed sim.disc_radius")
        _check(self.dt > 0 and self.speed > 0, "sim.dt and sim.speed must be > 0")
        _check(self.max_steps >= 1, f"sim.max_steps must be >= 1, got {self.max_steps}")
        _check(8 <= self.image_size <= 512 and self.image_size % 8 == 0,
               f"sim.image_size must be a multiple of 8 in [8, 512], got {self.image_size}")
        _check(-self.bound < self.goal_x < self.bound, "sim.goal_x must lie inside the bounds")

    @property
    def fps(self) -> int:
        return int(round(1.0 / self.dt))

    def params(self) -> DubinsParams:
        """The physical constants alone (a plain :class:`~pipeline.sim.dubins.DubinsParams`)."""
        from dataclasses import fields

        return DubinsParams(**{f.name: getattr(self, f.name) for f in fields(DubinsParams)})


@dataclass
class SimulateConfig:
    """Sizes of the three simulated datasets (scaled by ``profile``).

    Args:
        wm_train_episodes: random-action trajectories for world-model training (paper: 4,000).
        wm_train_horizon: their maximum length in steps (paper: 100).
        wm_train_task_starts: fraction of them that start where the demos start (the goal
            task's start states near the left edge, heading +x: uniform starts never put
            the car there, and a world model cannot imagine a demo from a state it never saw).
        wm_train_saturated: share of their action segments held at a full turn (+-max_omega)
            instead of a uniform value: the experts turn at full rate most of the time, which
            uniform actions do only at the edge of their range.
        wm_train_exit_frames: steps each of them keeps past its last state inside the arena (0: cut
            at the edge, as in the paper's data). Cut there, no training window carries a car out of
            the picture, and near the edge the imagined car stalls or vanishes (``bench/edge_exit.py``).
            The world model's metrics read the frames inside the arena only. At 5 every bin of the
            detection pairs got worse (docs/results.md, 2026-12-24).
        demos_robust / demos_risky: successful expert demos of each kind (paper: 40 in all).
        robust_max_p_collision: null (every successful robust demo is kept; ``profile=smoke``
            and ``paper``) or a screen (``profile=default``: 0.02, chosen from
            ``experiment=demo_design``): keep a robust demo only when its recorded actions, replayed open loop
            under ``screen_samples`` fresh draws of the flips, enter the disc in at most this
            share of them (so that the robust kind is robust by the event the critic scores;
            ``bench/demo_design.py`` measures both designs).
        screen_samples: replays per screened demo.
        risky_clearance: how near the risky expert passes the disc: it hard-tracks a line
            ``risky_clearance`` to ``risky_clearance + 0.05`` m below the disc's edge (default 0.05).
            Nearer lines make its demos riskier (the default's 20 risky demos: mean ``p_collision``
            0.32 at 0.05, 0.38 at 0; ``experiment=demo_design`` sweeps it, docs/results.md).
        detection_pairs: (initial state, action sequence) pairs (paper: 5,000).
        detection_horizon: length of their action sequences in steps.
        mc_samples: Monte Carlo samples of the flips per ground-truth estimate (paper: 10,000).
    """

    wm_train_episodes: int = 1000
    wm_train_horizon: int = 50
    wm_train_task_starts: float = 0.3
    wm_train_saturated: float = added_option(0.0)
    wm_train_exit_frames: int = added_option(0)
    demos_robust: int = 20
    demos_risky: int = 20
    robust_max_p_collision: Optional[float] = added_option(None)
    screen_samples: int = added_option(200)
    risky_clearance: float = added_option(0.05)
    detection_pairs: int = 500
    detection_horizon: int = 50
    mc_samples: int = 2000

    def __post_init__(self) -> None:
        for k in ("wm_train_episodes", "wm_train_horizon", "detection_pairs", "detection_horizon", "mc_samples"):
            _check(getattr(self, k) >= 1, f"simulate.{k} must be >= 1, got {getattr(self, k)}")
        _check(self.demos_robust >= 0 and self.demos_risky >= 0, "simulate.demos_robust/demos_risky must be >= 0")
        _check(self.demos_robust + self.demos_risky >= 1, "simulate needs at least one demo")
        _check(0.0 <= self.wm_train_task_starts <= 1.0,
               f"simulate.wm_train_task_starts must be in [0, 1], got {self.wm_train_task_starts}")
        _check(0.0 <= self.wm_train_saturated <= 1.0,
               f"simulate.wm_train_saturated must be in [0, 1], got {self.wm_train_saturated}")
        _check(self.wm_train_exit_frames >= 0,
               f"simulate.wm_train_exit_frames must be >= 0, got {self.wm_train_exit_frames}")
        _check(self.robust_max_p_collision is None or 0.0 <= self.robust_max_p_collision < 1.0,
               f"simulate.robust_max_p_collision must be null or in [0, 1), got {self.robust_max_p_collision}")
        _check(self.screen_samples >= 1, f"simulate.screen_samples must be >= 1, got {self.screen_samples}")
        _check(0.0 <= self.risky_clearance <= 1.0,
               f"simulate.risky_clearance must be in [0, 1] m (the risky line's distance below the disc), "
               f"got {self.risky_clearance}")


@dataclass
class DatasetConfig:
    """Which LeRobot dataset the pipeline labels.

    Args:
        root: local folder of a LeRobot v3.0 dataset; null means the demos that
            ``stage=simulate`` writes into this run directory.
        repo_id: hub id (downloaded when online; also the name lerobot records).
        card: a data card name from ``data_cards/`` or a path to a card file.
    """

    name: str = MISSING
    root: Optional[str] = None
    repo_id: Optional[str] = None
    card: str = MISSING


@dataclass
class WorldModelTrainConfig:
    """Training sizes of a world model (scaled by ``profile``).

    Args:
        vae_steps: autoencoder + state-head steps (batch ``batch_size``). At 3,000 the phase ends
            before it converges for some training seeds (``seed``), and every world-model metric
            downstream follows the autoencoder; 6,000 converges for every seed tried and makes the
            imagination better on average, but puts the default's world model and critic past their
            12-minute budget on a 2-core CPU, so 3,000 stays the default and ``profile=precise``
            sets 6,000 (docs/results.md, "The autoencoder's phase twice as long").
        batch_size: frames per autoencoder step (the state reader draws twice as many). 64
            instead of 32 makes the autoencoder at 3,000 steps depend less on the seed but, on the
            default, trades item 4 of the faithful-imagination issue for item 3;
            ``profile=precise`` sets 64 with its 6,000 steps (docs/results.md, "The autoencoder's
            batch doubled", "`profile=precise` with the autoencoder's batch doubled").
        reader_steps: steps of the state reader that reads states back from frames (batch 2 x ``batch_size``).
        reader: train that learned state reader. It is a diagnostic: the metrics read frames with the
            fitted renderer and steering reads them with the critic, so only
            ``learned_reader_error_real_frames`` reads it (None when it is not trained). False:
            its phase still draws its ``reader_steps`` batches from the trainer's generator, without
            training, so the mean head, denoiser and everything downstream are the ones training it
            gives (``profile=default`` sets False: about a minute less).
        mean_steps: steps of the mean head (``world_model.mean_head``; batch ``denoiser_batch_size``).
            9,000 (from 3,000 on 2026-12-16): its loss still fell at 3,000, and on the default
            profile the extra steps (an MLP, about a minute on a CPU) cut the window position
            error from 0.052 to 0.032 m and the failure-probability MAE from 0.113 to 0.095.
        denoiser_steps: diffusion denoiser steps (batch ``denoiser_batch_size``).
        lr: peak Adam learning rate (warm-up, cosine decay).
        state_loss_weight: weight of the state head's loss, which ties the latent to the state.
        foreground_weight: extra reconstruction weight on pixels that differ from the static scene.
        kl_weight: VAE KL weight.
        ema: EMA decay of the denoiser weights used for sampling.
        checkpoint_every: steps between resumable checkpoints.
        holdout_fraction: episodes of ``wm_train`` held out for the metrics.
        spread_windows: training windows the sampler's spread gains are fitted on
            (``world_model.spread_correction``).
        mean_rollout_windows: windows the mean head is also trained on in its own rollout: each
            step adds a batch of ``mean_rollout_windows`` consecutive windows, each conditioned on
            the last frame the head itself predicted (back-propagated through the rollout), to the
            one-window loss on recorded contexts. 1 (the default): recorded contexts only. Aimed
            at the imagination's compounding error; at 5 on the default profile it made the one-window
            and 20-step errors worse (0.062 and 0.214 m against 0.023 and 0.172), left the false
            failures of the 50-frame p = 0 pairs where they were (0.063) and took 2.2x as long
            (docs/results.md, "The mean head trained on its own rollouts").
        motion_dropout: with ``world_model.motion_context``, the share of training windows (mean
            head and denoiser) whose earlier frame is replaced by their own, as the imagination's
            first window has it (otherwise only the windows in an episode's first frames train
            that case). Ignored without ``motion_context``.
        context_noise: history noise augmentation (Ctrl-World trains with it): each training
            window of the mean head and the denoiser has Gaussian noise of std
            ``context_noise * |N(0, 1)|`` (a level per window, in units of the normalised latent)
            added to its history frames, the frame the window's change starts from included, so
            the dynamics learn to continue from frames a little off the encoder's, as the
            imagination's own frames are. 0 (the default): recorded frames as they are, and no
            draws from the trainer's generator. On the embedded model (2026-12-22, 500 pairs)
            0.1 cut the one-window error from recorded frames by a quarter but made the
            deterministic path turn less and raised the rare bin (0.053 to 0.090); 0.3,
            Ctrl-World's level, made every world-model metric and the rare bin worse
            (docs/results.md, "History noise augmentation").
        mean_state_weight: weight of a state loss on the mean head's predicted frames: the frozen
            state head reads ``[px, py, cos, sin]`` from each predicted latent frame of the window,
            and its squared error against the recorded frames' states (heading weighted 4x, as
            the state reader's) is added to the head's latent loss. The latent loss weighs the car's
            orientation little (a few latent values of a 32x32 sprite): from recorded frames the
            default's predicted last frame carries 0.88 of the window's expected turn
            (``bench/window_turn.py``). At 1 on the default profile (2026-12-23) the frame carried
            0.96 of it, but the rollout turned as little as before and the 20-step error rose from
            0.163 to 0.228 m (docs/results.md, "The window before's actions"). 0 (the default): the
            latent loss alone, as before.
        seed: the training's own seed: the initial weights, every phase's batches and the draws
            that fit the spread gains and the residual scale. None (the default): the run's
            ``seed``, as before. Set it to train the same recipe on the same data again, so that
            two trainings' differences can be told from a lever's (the held-out split, the metrics'
            draws and the critic's seed stay the run's; the critic, which trains on the
            autoencoder's reconstructions, retrains on the new autoencoder's).
        first_mean_steps: steps of the first window's mean head (``world_model.first_window_head``;
            batch ``denoiser_batch_size``; its batches are drawn from a generator of its own, so
            the other heads' batches are the ones a model without it draws).
    """

    vae_steps: int = 3000
    reader_steps: int = 900
    mean_steps: int = 9000
    denoiser_steps: int = 3000
    batch_size: int = 32
    denoiser_batch_size: int = 256
    lr: float = 1e-3
    state_loss_weight: float = 1.0
    foreground_weight: float = 30.0
    kl_weight: float = 1e-6
    ema: float = 0.995
    checkpoint_every: int = 200
    holdout_fraction: float = 0.05
    spread_windows: int = 256
    mean_rollout_windows: int = added_option(1)
    motion_dropout: float = added_option(0.5)
    reader: bool = added_option(True)
    context_noise: float = added_option(0.0)
    mean_state_weight: float = added_option(0.0)
    first_mean_steps: int = added_option(9000)
    seed: Optional[int] = added_option(None)

    def __post_init__(self) -> None:
        _check(self.mean_state_weight >= 0.0,
               f"world_model.train.mean_state_weight must be >= 0, got {self.mean_state_weight}")
        _check(0.0 <= self.motion_dropout <= 1.0,
               f"world_model.train.motion_dropout must be in [0, 1], got {self.motion_dropout}")
        _check(self.context_noise >= 0.0,
               f"world_model.train.context_noise must be >= 0, got {self.context_noise}")
        _check(self.mean_rollout_windows >= 1,
               f"world_model.train.mean_rollout_windows must be >= 1, got {self.mean_rollout_windows}")
        _check(self.spread_windows >= 1, f"world_model.train.spread_windows must be >= 1, got {self.spread_windows}")
        for k in ("vae_steps", "reader_steps", "mean_steps", "first_mean_steps", "denoiser_steps"):
            _check(getattr(self, k) >= 0, f"world_model.train.{k} must be >= 0, got {getattr(self, k)}")
        for k in ("batch_size", "denoiser_batch_size", "checkpoint_every"):
            _check(getattr(self, k) >= 1, f"world_model.train.{k} must be >= 1, got {getattr(self, k)}")
        _check(self.lr > 0, f"world_model.train.lr must be > 0, got {self.lr}")
        _check(0 <= self.ema < 1, f"world_model.train.ema must be in [0, 1), got {self.ema}")
        _check(0 < self.holdout_fraction < 1, f"world_model.train.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")


@dataclass
class WorldModelEvalConfig:
    """Sizes of the metrics computed after training (``metrics.json``).

    Args:
        coverage_pairs / coverage_samples: turning (state, action chunk) windows and noises per window.
        detection_pairs / detection_samples: ``detection_eval`` pairs and nominal imaginations per pair.
        open_loop: steps of the open-loop position error.
        latent_probe_steps: steps of the latent heading probe (:func:`pipeline.world_models.metrics.heading_probe`)
            that reads the coverage windows' end headings from the latent frames as well
            (``coverage_ratio_latent``); 0: not fitted, those keys absent. A measurement only (the
            weights and every other figure are the ones without it), so it is left out of the stage
            config at its default and finished stages do not rerun for it. 2,000 takes about 16 s
            on a 2-core CPU; 6,000 (37 s) read the default's truth at 1.015 of its spread against
            1.005 and its model at 0.90 against 0.90 (docs/results.md, "The heading read from the latent").
    """

    coverage_pairs: int = 32
    coverage_samples: int = 64
    detection_pairs: int = 100
    detection_samples: int = 16
    open_loop: int = 20
    latent_probe_steps: int = added_option(2000)

    def __post_init__(self) -> None:
        _check(self.latent_probe_steps >= 0,
               f"world_model.eval.latent_probe_steps must be >= 0, got {self.latent_probe_steps}")


@dataclass
class WorldModelConfig:
    """Common fields of every world model.

    Args:
        window: frames predicted per imagination window from as many actions (H).
        image_size: frames are resized to image_size x image_size (null: the model's own size).
    """

    name: str = MISSING
    window: int = 5
    image_size: Optional[int] = None
    train: WorldModelTrainConfig = field(default_factory=WorldModelTrainConfig)
    eval: WorldModelEvalConfig = field(default_factory=WorldModelEvalConfig)

    def __post_init__(self) -> None:
        _check(self.window >= 1, f"world_model.window must be >= 1, got {self.window}")


@dataclass
class TinyArchitecture:
    """The embedded world model's network and sampler: the fields of
    ``world_model=tiny_latent_diffusion`` that its checkpoint keeps
    (:class:`~pipeline.world_models.tiny.TinySpec` adds what the training data decides).

    Args:
        denoiser_arch: ``mlp`` (residual MLP, ``denoiser_width`` x ``denoiser_blocks``; the
            default: fast on a CPU) or ``unet`` (widths ``denoiser_hidden``, the paper's table).
        mean_head: a deterministic head regresses each window's conditional mean change and
            the diffusion models the residual around it (scaled to unit variance).
        spread_correction: after training, fit the gain that restores the spread of the converged
            ODE to the ``sampling_steps``-step Euler sampler (5-step Euler keeps about half of it)
            and apply it to every sample, around the first clean estimate; false: the raw sampler.
        vae_downsamplings: stride-2 stages of the autoencoder: a latent frame is
            ``image_size / 2**vae_downsamplings`` on a side (3: 32x32 frames give 4x4 latents).
            4 on 64x64 frames did not learn (2026-12-20: its decoder drew no car after 3,000
            steps; docs/results.md, "64x64 frames").
        motion_context: each window is also conditioned on the frame one window earlier (the
            first window, which has none, on its own frame twice), so the denoiser and the mean
            head see where the car came from: at 32x32 one frame gives its heading only to a
            median 0.05 rad, with a tail past 0.5 rad (``bench/deterministic_drift.py``). On the
            default profile (with ``train.motion_dropout`` 0.5) the p = 0 pairs' false failures
            fell from 0.013 to 0.009 and the 0 < p <= 0.01 pairs' from 0.111 to 0.083
            (docs/results.md, "Each window also conditioned on the frame one window earlier").
            On by default since 2026-12-21 (a plain field, always in the stage config, so run
            directories trained before retrain); false: the one-frame model of before.
        motion_actions: with ``motion_context``, each window is also conditioned on the actions of
            the window before (zeros where it has none), so it need not take its heading from the
            chord between its two frames, which lags the heading by about half of the earlier
            window's turn: on the default model a window's direction errs by -0.17 x the earlier
            window's turn (``bench/window_turn.py``). On the default profile (2026-12-23) the
            deterministic path's under-turn fell from -0.335 to -0.070 of the true turn, the 20-step
            error from 0.163 to 0.105 m (where the imagined car is drawn, 0.095 and 0.105 m: the
            model before lost it in 4 of 324 rollouts; docs/results.md, "What decides
            window_position_error") and the demos' ``demo_fail_prob_mae`` from 0.077 to 0.056;
            no bin of the 1,000 pairs moved significantly (docs/results.md, "The window before's
            actions"), and on the 1,000 pairs the joint steerer's detection held (TPR 0.95, TNR
            0.82, against 0.96 and 0.80). On by default since 2026-12-23 (a plain field, always in
            the stage config, so run directories trained before retrain); ignored without
            ``motion_context``; false: the window's own actions.
        first_window_head: with ``mean_head`` and ``motion_context``, a second mean head of its
            own for the imagination's first window, which has one frame and no window before: it
            sees that frame, the state read from it and the window's actions, and trains on every
            training window conditioned that way (``train.first_mean_steps``). The other windows
            keep the motion-context mean head. The denoiser is shared (it models the residual
            around whichever head the window has). A window is a first window when its two
            history frames are equal, so with ``train.context_noise`` the noised own-frame
            training windows go to the other head. Ignored without ``mean_head`` and
            ``motion_context``. On the default profile (2026-12-24) no bin of 3,000 pairs improved
            and the p = 0 pairs failed more often (docs/results.md, "The first window's own mean
            head"); off by default.
    """

    latent_channels: int = 4
    vae_base_channels: int = 32
    vae_downsamplings: int = added_option(3)
    denoiser_arch: str = "mlp"
    denoiser_hidden: list[int] = field(default_factory=lambda: [32, 64, 128])
    denoiser_width: int = 256
    denoiser_blocks: int = 3
    sampling_steps: int = 5
    mean_head: bool = True
    spread_correction: bool = True
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    motion_context: bool = True
    motion_actions: bool = True
    first_window_head: bool = added_option(False)


@dataclass
class TinyLatentDiffusionConfig(WorldModelConfig, TinyArchitecture):
    """Embedded latent diffusion world model (paper Appendix D): its
    :class:`TinyArchitecture`, the common world-model fields and its training."""

    image_size: Optional[int] = 32

    def __post_init__(self) -> None:
        super().__post_init__()
        _one_of("world_model.denoiser_arch", self.denoiser_arch, ("mlp", "unet"))
        _check(self.image_size is not None and self.image_size % 32 == 0 and self.image_size >= 32,
               f"world_model.image_size must be a multiple of 32, got {self.image_size}")
        _check(self.vae_downsamplings >= 2 and self.image_size % 2 ** self.vae_downsamplings == 0
               and self.image_size // 2 ** self.vae_downsamplings >= 2,
               f"world_model.vae_downsamplings={self.vae_downsamplings} must be >= 2 and leave latent frames of at "
               f"least 2x2 (world_model.image_size={self.image_size}); e.g. 3 for 32x32, 4 for 64x64")
        _check(self.sampling_steps >= 1, f"world_model.sampling_steps must be >= 1, got {self.sampling_steps}")
        _check(0 < self.sigma_min < self.sigma_max, "world_model.sigma_min must be in (0, sigma_max)")


@dataclass
class CtrlWorldFinetuneConfig:
    """Fine-tuning Ctrl-World on the task's LeRobot data (``stage=train_world_model``; paper
    Appendix E.1: lr 1e-6, global batch 64, 10,000 iterations).

    Args:
        steps: optimiser steps (0: no fine-tuning; the loaded checkpoint is used as it is).
        batch_size: the global batch, split over the processes (kept constant across counts).
        mode: full (UNet + pose encoder) | lora (peft LoRA on the UNet's attention projections,
            merged at the end; the pose encoder is trained fully).
        precision: auto (bf16 autocast on a GPU, fp32 on the CPU) | bf16 | fp16 (autocast with loss
            scaling) | fp32; the trained weights stay fp32.
        holdout_fraction: episodes held out for the before/after evaluation.
        eval_windows: held-out clips of the denoising loss; eval_episodes / eval_frames: nominal
            imaginations compared with the recorded frames.
        video_every: steps between held-out nominal imagination videos (0: none).
        latent_cache: folder of the VAE latent cache (null: ~/.cache/stressdream/ctrl_world_latents).
    """

    steps: int = 10000
    batch_size: int = 64
    lr: float = 1e-6
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    mode: str = "full"
    lora_rank: int = 16
    lora_alpha: float = 16.0
    precision: str = "auto"
    gradient_checkpointing: bool = True
    holdout_fraction: float = 0.1
    eval_windows: int = 32
    eval_episodes: int = 4
    eval_frames: int = 8
    checkpoint_every: int = 500
    video_every: int = 1000
    latent_cache: Optional[str] = None

    def __post_init__(self) -> None:
        _check(self.steps >= 0, f"world_model.finetune.steps must be >= 0, got {self.steps}")
        _check(self.batch_size >= 1 and self.checkpoint_every >= 1,
               "world_model.finetune.batch_size and checkpoint_every must be >= 1")
        _check(self.lr > 0, f"world_model.finetune.lr must be > 0, got {self.lr}")
        _one_of("world_model.finetune.mode", self.mode, ("full", "lora"))
        _one_of("world_model.finetune.precision", self.precision, ("auto", "bf16", "fp16", "fp32"))
        _check(0.0 <= self.holdout_fraction < 1.0,
               f"world_model.finetune.holdout_fraction must be in [0, 1), got {self.holdout_fraction}")


@dataclass
class CtrlWorldArchitecture:
    """Ctrl-World's sizes and sampling settings (defaults: the released rollout): the fields of
    ``world_model=ctrl_world`` that its checkpoint keeps (:class:`~pipeline.world_models.ctrl_world.CtrlWorldSpec`
    adds what the data card decides: views, action dimension, task, pose percentiles).

    Args:
        height / width: each camera view's size (192x320); views stack along latent height.
        sampling_steps: EulerDiscrete steps (50); guidance_min / guidance_max: the per-frame
            classifier-free guidance ramp (1.0 -> 2.0).
        fps / motion_bucket_id / noise_aug_strength: SVD's added-time ids (the released rollout's).
        decode_chunk: frames the VAE decodes at once.
        action_hidden: width of the pose MLP (1024).
        pose_stats: the 1st / 99th percentiles that map poses to [-1, 1]: ``droid`` (DROID's, the
            statistics the released checkpoint was trained with; the default) or ``dataset`` (the
            ingested dataset's own, for fine-tuning; refused with a checkpoint and ``finetune.steps=0``,
            as the released weights expect DROID's).
            Recorded in ``train_world_model/model.pt`` (``docs/ctrl_world.md``).
        history_index: where the 6 history frames come from in the buffer of generated frames
            (0: the first frame, -1: the current one; one frame is kept per window of 4): the
            release's policy rollout ``[0, 0, -12, -9, -6, -3]`` (its replay uses ``[0, 0, -8, -6, -4, -2]``).
    """

    height: int = 192
    width: int = 320
    sampling_steps: int = 50
    guidance_min: float = 1.0
    guidance_max: float = 2.0
    fps: int = 7
    motion_bucket_id: int = 127
    noise_aug_strength: float = 0.02
    decode_chunk: int = 7
    action_hidden: int = 1024
    pose_stats: str = "droid"
    history_index: list[int] = field(default_factory=lambda: [0, 0, -12, -9, -6, -3])


@dataclass
class CtrlWorldConfig(WorldModelConfig, CtrlWorldArchitecture):
    """Ctrl-World on diffusers' SVD components (real scale; ``pipeline/world_models/ctrl_world.py``):
    its :class:`CtrlWorldArchitecture`, where its weights are, and its fine-tuning.

    Args:
        window: latent frames generated per window (5; the first re-creates the current frame,
            so a window adds 4).
        checkpoint: the released ``checkpoint-10000.pt`` state dict (null: the UNet starts from
            SVD's weights and the action encoder from scratch).
        svd_model / clip_model: local folders (or hub ids) of
            stabilityai/stable-video-diffusion-img2vid and openai/clip-vit-base-patch32.
        finetune: fine-tuning on the task's data (:class:`CtrlWorldFinetuneConfig`).
    """

    checkpoint: Optional[str] = None
    svd_model: str = "stabilityai/stable-video-diffusion-img2vid"
    clip_model: str = "openai/clip-vit-base-patch32"
    finetune: CtrlWorldFinetuneConfig = field(default_factory=CtrlWorldFinetuneConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.window >= 2, f"world_model.window must be >= 2 for ctrl_world (frame 0 is the current frame), got {self.window}")
        _check(self.height % 8 == 0 and self.width % 8 == 0,
               f"world_model.height/width must be multiples of 8, got {self.height}x{self.width}")
        _check(self.sampling_steps >= 1, f"world_model.sampling_steps must be >= 1, got {self.sampling_steps}")
        _one_of("world_model.pose_stats", self.pose_stats, ("droid", "dataset"))
        _check(not (self.pose_stats == "dataset" and self.checkpoint is not None and self.finetune.steps == 0),
               "world_model.pose_stats=dataset needs fine-tuning (world_model.finetune.steps > 0): the checkpoint "
               "was trained on DROID's pose statistics; use world_model.pose_stats=droid")
        hist = list(self.history_index)
        _check(len(hist) >= 1 and all(-24 <= int(i) <= 0 for i in hist),
               f"world_model.history_index entries must be in [-24, 0] (0: the first frame, -1: the current one), "
               f"got {hist}")


@dataclass
class CriticTrainConfig:
    """Training sizes of a critic the project trains.

    Args:
        reconstruction_fraction: share of each batch drawn from the embedded world model's
            reconstructions (decode(encode(frame))) instead of the recorded frames, so that
            the critic reads the world model's decoded imaginations as it reads real frames
            (then ``train_critic`` runs after ``train_world_model``); 0 trains on recorded
            frames only.
    """

    steps: int = 1500
    batch_size: int = 128
    lr: float = 1e-3
    holdout_fraction: float = 0.05
    checkpoint_every: int = 250
    reconstruction_fraction: float = 0.5

    def __post_init__(self) -> None:
        _check(self.steps >= 0, f"critic.train.steps must be >= 0, got {self.steps}")
        _check(self.batch_size >= 1 and self.checkpoint_every >= 1, "critic.train.batch_size/checkpoint_every must be >= 1")
        _check(self.lr > 0, f"critic.train.lr must be > 0, got {self.lr}")
        _check(0.0 <= self.reconstruction_fraction <= 1.0,
               f"critic.train.reconstruction_fraction must be in [0, 1], got {self.reconstruction_fraction}")


@dataclass
class CriticConfig:
    """Common fields of every critic.

    Args:
        train: training sizes, for critics the project trains (the embedded safety margin).
    """

    name: str = MISSING
    train: CriticTrainConfig = field(default_factory=CriticTrainConfig)


@dataclass
class MarginArchitecture:
    """The embedded safety-margin critic's network and rule: the fields of
    ``critic=safety_margin`` that its checkpoint keeps (:class:`~pipeline.critics.safety_margin.MarginSpec`
    adds the simulator's geometry and the fitted spread bound).

    Args:
        threshold: a video fails when its score exceeds this.
        image_size: frames are resized to this before the network (differentiably).
        channels: CNN width.
        margin_scale: m^2 of margin per unit of score.
        margin_clip: targets above this margin are clipped (far from the disc only the sign matters).
        head: ``keypoint`` (the car's position by spatial soft-argmax, the margin computed from
            it; sub-pixel precise) or ``margin`` (a strided CNN regresses the margin).
    """

    threshold: float = 0.0
    image_size: int = 32
    channels: int = 16
    margin_scale: float = 0.05
    margin_clip: float = 0.5
    head: str = "keypoint"


@dataclass
class SafetyMarginCriticConfig(CriticConfig, MarginArchitecture):
    """Learned safety-margin head of the embedded default (paper's Dubins setup): its
    :class:`MarginArchitecture` and training.

    Regresses l(s) = px^2 + py^2 - r^2 per frame from pixels; the score of a video is
    ``-min_t l_t / margin_scale``: positive when some frame is inside the disc.

    Args:
        locate: keypoint head: after training, bound the heat maps' spread by the widest seen on
            recorded training frames (and their reconstructions) with the car in the picture; a
            frame beyond it does not locate the car (an imagined car that faded or split into
            ghosts) and reads as clear of the disc instead of as the image centre, inside it.
    """

    locate: bool = True

    def __post_init__(self) -> None:
        _check(self.head in ("keypoint", "margin"), f"critic.head must be keypoint or margin, got {self.head!r}")
        _check(self.image_size >= 8 and self.image_size % 8 == 0,
               f"critic.image_size must be a multiple of 8, got {self.image_size}")
        _check(self.margin_scale > 0, f"critic.margin_scale must be > 0, got {self.margin_scale}")


@dataclass
class XClipCriticConfig(CriticConfig):
    """X-CLIP (paper Appendix C.3): ``cos(video, positive) - mean cos(video, negatives)``.

    Args:
        model: hub id or local folder of an X-CLIP model and its processor.
        positive: the description of the failure event (score > 0: the video looks like it).
        negatives: the alternative descriptions.
        scale: factor on the cosine difference.
    """

    model: str = "microsoft/xclip-base-patch32"
    positive: Optional[str] = None
    negatives: list = field(default_factory=list)
    scale: float = 1.0

    def __post_init__(self) -> None:
        _check(bool(self.positive) and len(self.negatives) >= 1,
               "critic=xclip needs critic.positive='<the failure event>' and "
               "'critic.negatives=[<an alternative>, ...]'")


@dataclass
class QwenVLCriticConfig(CriticConfig):
    """Qwen-VL yes/no log-odds (paper Sec. 4.1); the question and the answer that means
    failure come from the data card (``failure.prompt``, ``failure.failure_answer``).

    Args:
        model: hub id or local folder of a Qwen3-VL / Qwen2.5-VL model and its processor.
        frames: frames per view shown to the model, sampled evenly over the video (paper: the
            five-frame window).
        views: view labels' names, in the world model's view order (empty: the data card's
            camera view names); each view is introduced by "<name> camera view:".
        yes_token / no_token: the answer words; each must be one token of the model's tokenizer.
        scale: factor on the log-odds.
        dtype: auto (bf16, or fp16 without bf16 support, on a GPU; fp32 on the CPU) | float32 |
            bfloat16 | float16.
        gradient_checkpointing: recompute the model's layers in the backward pass (memory).
    """

    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    threshold: float = 0.0
    frames: int = 5
    views: list = field(default_factory=list)
    yes_token: str = "Yes"
    no_token: str = "No"
    scale: float = 1.0
    dtype: str = "auto"
    gradient_checkpointing: bool = True

    def __post_init__(self) -> None:
        _check(self.frames >= 1, f"critic.frames must be >= 1, got {self.frames}")
        _check(self.dtype in ("auto", "float32", "bfloat16", "float16"),
               f"critic.dtype={self.dtype!r}: choose auto, float32, bfloat16 or float16")
        _check(bool(self.yes_token) and bool(self.no_token) and self.yes_token != self.no_token,
               "critic.yes_token and critic.no_token must be two different non-empty words")


@dataclass
class SteeringConfig(SteerOptions):
    """StressDream noise optimisation (paper Algorithm 1) and its baselines.

    The default group file ``steering=stressdream`` is the paper's Dubins preset
    (Appendix D); ``stressdream_ctrl_world`` / ``stressdream_vista`` hold the paper's
    other presets and ``stressdream_released`` the released code's variant.

    Its optimiser's fields are :class:`~pipeline.steering.options.SteerOptions` (documented
    there); the stage's own:

    Args:
        batch_size: episodes steered together (a unit of resumption and sharding).
        videos: episodes with an mp4 of nominal vs worst case (null: all).
        fail_prob_samples: on the simulator's dataset (where a ground truth exists to compare with),
            independent nominal imaginations per episode whose failing share is the episode's
            imagined failure probability (``steer/episodes.parquet``: ``nominal_fail_prob``; compared
            with the ground truth in ``label/metrics.json``); 0: not computed. User datasets: never.
            ``profile=default`` sets 16 (its time budget); ``precise`` and ``fidelity`` 64, the
            faithful-imagination issue's imaginations per demo (about a minute more of steer).
    """

    name: str = MISSING
    batch_size: int = 16
    videos: Optional[int] = None
    fail_prob_samples: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()  # validates the optimiser's fields
        _check(self.batch_size >= 1, f"steering.batch_size must be >= 1, got {self.batch_size}")
        _check(self.fail_prob_samples >= 0,
               f"steering.fail_prob_samples must be >= 0, got {self.fail_prob_samples}")

    def settings(self, seed: int, **override):
        """The optimiser's :class:`~pipeline.steering.steerer.SteerSettings`."""
        from dataclasses import fields

        from pipeline.steering.steerer import SteerSettings

        kw = {f.name: getattr(self, f.name) for f in fields(SteerOptions)}
        kw.update(seed=seed, **override)
        return SteerSettings(**kw)


@dataclass
class DetectConfig:
    """The paper's Dubins detection experiment (Sec. 5), ``stage=detect``.

    Args:
        pairs: detection_eval pairs classified (paper: 5,000).
        methods: steerers compared; names of ``steering.method`` plus the variants
            ``stressdream_approx`` (approximate gradient), ``stressdream_joint`` (joint windows),
            ``stressdream_optimistic`` and ``stressdream_noreg_unclipped`` (no regulariser and no
            clamp or norm clip on the step).
        ood_steps / ood_frames: training steps and training latents of the flow-matching
            density surrogate behind the latent OOD score (Appendix D.3).
        batch_size: pairs steered together (the unit of resumption and sharding).
    """

    pairs: int = 100
    batch_size: int = 50
    methods: list[str] = field(default_factory=lambda: [
        "nominal", "best_of_n", "stressdream", "stressdream_noreg", "stressdream_no_norm", "stressdream_no_iso",
        "stressdream_no_spec", "classifier_guidance", "stressdream_approx"])
    ood_steps: int = 2000
    ood_frames: int = 20000

    def __post_init__(self) -> None:
        _check(self.pairs >= 1, f"detect.pairs must be >= 1, got {self.pairs}")
        _check(self.batch_size >= 1, f"detect.batch_size must be >= 1, got {self.batch_size}")
        from pipeline.steering.methods import STEERERS

        for m in self.methods:
            _check(m in STEERERS, f"detect.methods: unknown method {m!r}: {suggest(str(m), STEERERS.names())}")


@dataclass
class PolicyConfig:
    """What every fine-tuned policy shares (the training loop, pipeline/training/finetune.py).

    Args:
        chunk / execute: actions predicted per call / executed open loop before re-planning.
        steps, batch_size, lr: fine-tuning (Adam, warm-up then cosine decay). ``batch_size``
            is the global batch: with N processes each takes ``batch_size / N`` of it, so a
            run's batches, and its result, do not depend on the process count.
        loss_normalization: ``weight_sum`` (sum of w_i l_i / sum of w_i, LeRobot's: weights act
            only within a batch) or ``batch_size`` (sum of w_i l_i / B: a batch of risky
            samples counts less).
        checkpoint_every: steps between checkpoints in LeRobot's layout
            (``checkpoints/<step>/pretrained_model`` + ``training_state``); a killed run resumes
            from the last one, and ``resume=true`` continues a finished run (e.g. with more
            ``policy.steps``).
        keep_checkpoints: how many of the latest checkpoints to keep (null: all).
        seed: training seed (initialisation, sampler, flow noise); null: the top-level
            ``seed``. Experiments sweep this one, so that the stages upstream of
            fine-tuning (world model, critic, steering) are shared by every seed.
        grad_accumulation: micro-batches per optimiser step; each step still draws
            ``batch_size`` samples and normalises by the whole batch (so 2 micro-batches of
            B/2 give the step of one batch of B), with a fraction of the activation memory.
        precision: ``fp32`` or ``bf16`` (autocast of the forward pass; weights and optimiser
            stay fp32).
        loader: ``memory`` (every frame read through lerobot once at the start, batches
            gathered in memory: fastest while the dataset fits) or ``lerobot`` (each batch's
            frames read through lerobot's ``LeRobotDataset`` items, images or videos, by
            ``num_workers`` prefetching worker processes: large datasets). The same batches.
        num_workers: DataLoader worker processes of ``loader=lerobot`` (0: in the training process).
    """

    name: str = MISSING
    chunk: int = 16
    execute: int = 8
    steps: int = 1500
    batch_size: int = 64
    lr: float = 1e-3
    loss_normalization: str = "weight_sum"
    checkpoint_every: int = 250
    keep_checkpoints: Optional[int] = 3
    seed: Optional[int] = None
    grad_accumulation: int = 1
    precision: str = "fp32"
    loader: str = "memory"
    num_workers: int = 2

    def __post_init__(self) -> None:
        _check(1 <= self.execute <= self.chunk, f"policy.execute must be in [1, policy.chunk], got {self.execute}")
        _one_of("policy.precision", self.precision, ("fp32", "bf16"))
        _one_of("policy.loader", self.loader, ("memory", "lerobot"))
        _check(self.num_workers >= 0, f"policy.num_workers must be >= 0, got {self.num_workers}")
        _check(1 <= self.grad_accumulation <= self.batch_size,
               f"policy.grad_accumulation must be in [1, policy.batch_size], got {self.grad_accumulation}")
        _one_of("policy.loss_normalization", self.loss_normalization, ("weight_sum", "batch_size"))
        _check(self.steps >= 0 and self.batch_size >= 1 and self.checkpoint_every >= 1,
               "policy.steps must be >= 0, policy.batch_size and policy.checkpoint_every >= 1")
        _check(self.keep_checkpoints is None or self.keep_checkpoints >= 1,
               f"policy.keep_checkpoints must be >= 1 or null (all), got {self.keep_checkpoints}")


@dataclass
class FlowMatchingPolicyConfig(PolicyConfig):
    """The embedded flow-matching action-chunk policy (LeRobot type ``tiny_flow``): image +
    state, a residual MLP of ``width`` x ``blocks`` on ``image_size`` frames."""

    image_size: int = 32
    width: int = 256
    blocks: int = 3


@dataclass
class LeRobotPolicyConfig(PolicyConfig):
    """A LeRobot VLA policy fine-tuned with the weights: ``policy=pi05``, ``pi0`` or ``smolvla``.

    Args:
        type: the LeRobot policy type (``pi05``, ``pi0``, ``smolvla``).
        pretrained_path: a hub id or local folder of a LeRobot checkpoint to start from
            (``lerobot/pi05_base``); null: LeRobot's default initialisation of the type.
        lerobot: fields of LeRobot's config class of the type, set as given
            (one ``+`` override per field: ``+policy.lerobot.freeze_vision_encoder=true``,
            ``+policy.lerobot.vlm_model_name=PATH``).
        tokenizer: the tokenizer of pi0 / pi05 (LeRobot's processor names
            ``google/paligemma-3b-pt-224``): a local folder on an offline cluster.
        sizes: (``+policy.sizes.vlm={width: 32, ...}``) transformer sizes that replace the hard-coded Gemma / SigLIP ones of pi0 / pi05
            (keys ``vlm``, ``expert``: width, depth, mlp_dim, num_heads, num_kv_heads, head_dim;
            ``vision``: hidden_size, num_hidden_layers, num_attention_heads, intermediate_size,
            patch_size); empty: the standard sizes. Only for tiny models (tests, CPU smoke runs):
            a released checkpoint has the standard sizes.
        trainer: ``pipeline`` (the pipeline's loop, pipeline/training/finetune.py) or
            ``lerobot`` (LeRobot's own ``lerobot-train``, with the weights as
            ``sample_weighting.type=static``: its checkpoints, optimiser presets, logs and
            options; pipeline/training/lerobot_finetune.py).
    """

    type: str = "pi05"
    pretrained_path: Optional[str] = None
    lerobot: dict = field(default_factory=dict)
    tokenizer: Optional[str] = None
    sizes: dict = field(default_factory=dict)
    trainer: str = "pipeline"

    def __post_init__(self) -> None:
        super().__post_init__()
        _one_of("policy.type", self.type, lerobot_policy_types())
        _one_of("policy.trainer", self.trainer, ("pipeline", "lerobot"))


def lerobot_policy_types() -> tuple[str, ...]:
    """The LeRobot policy types registered in :data:`pipeline.policies.POLICIES` (``policy.type``)."""
    return tuple(t for n in POLICIES.names() if (t := POLICIES.get(n).meta.get("lerobot_type")))


#: weighting.ground_truth -> the column of simulate/ground_truth/demos.parquet it compares with
GROUND_TRUTH_COLUMNS = {"collision": "p_collision", "task": "p_fail"}


@dataclass
class WeightingConfig:
    """How labels become weights.

    Args:
        robust_weight / risky_weight: weights of robust and risky episodes (paper 1.0 / 0.1).
        threshold: an episode is risky when its steered score exceeds this (null: the data
            card's ``failure.threshold``; VLM log-odds 0).
        loss: apply the weights in the loss.
        sampling: apply the weights in the sampler.
        oracle_p_fail: simulated datasets only: the ground-truth label of a demo for
            ``label/metrics.json`` is "Monte Carlo failure probability > oracle_p_fail".
        labels: ``steered`` (risky when the steered imagination fails: the method) or
            ``oracle`` (simulated datasets only: risky when the ground-truth failure
            probability > ``oracle_p_fail``; the ceiling row of the policy-improvement experiment).
        ground_truth: simulated datasets only: which ground-truth failure probability the
            labels are compared with (and the oracle labels from): ``collision`` (entering the
            disc, ``p_collision``: the event the safety-margin critic scores, the default) or
            ``task`` (``p_fail``: also leaving the arena and time-outs, which no critic scores).
    """

    name: str = MISSING
    robust_weight: float = 1.0
    risky_weight: float = 0.1
    threshold: Optional[float] = None
    loss: bool = True
    sampling: bool = True
    oracle_p_fail: float = 0.1
    labels: str = "steered"
    ground_truth: str = "collision"

    def __post_init__(self) -> None:
        import math

        _one_of("weighting.labels", self.labels, ("steered", "oracle"))
        _one_of("weighting.ground_truth", self.ground_truth, tuple(GROUND_TRUTH_COLUMNS))

        for k in ("robust_weight", "risky_weight"):
            v = getattr(self, k)
            _check(math.isfinite(v), f"weighting.{k} must be a finite number, got {v}")
            _check(v >= 0, f"weighting.{k} must be >= 0, got {v}")
        _check(self.robust_weight + self.risky_weight > 0,
               "weighting.robust_weight and weighting.risky_weight cannot both be 0; give robust demos a weight > 0")
        _check(self.threshold is None or math.isfinite(self.threshold),
               f"weighting.threshold must be a finite number or null, got {self.threshold}")


@dataclass
class LabelConfig:
    """``stage=label`` beyond the weighting.

    Args:
        overrides: null, or a CSV file with columns ``episode_index, risky`` (``risky``:
            true/false/1/0, any case) in which a reviewer corrects the verdicts: each listed
            episode gets that label (``source`` ``override`` in ``label/labels.parquet``) and
            the weight that goes with it. A missing file or column, a value that is not a
            boolean, or (when the stage runs) an episode the dataset does not have stops with
            one line, exit 2, before anything is written.
    """

    overrides: Optional[str] = None

    def __post_init__(self) -> None:
        if self.overrides is not None:
            from pipeline.label_overrides import read_overrides

            read_overrides(self.overrides)  # ValueError (one line) on a bad file


@dataclass
class EvaluateConfig:
    """Closed-loop evaluation of the fine-tuned policy in the simulator (``stage=evaluate``).

    Args:
        episodes: rollouts (vectorised).
        seed: the evaluation seed. It fixes the start states, the flips of the true dynamics
            and the policy's sampling noise, and it is deliberately not the training seed:
            every compared policy meets the same episodes (a paired comparison).
        videos: rollouts written as mp4 (the first ones).
        confidence: level of the Wilson interval of the success rate.
    """

    episodes: int = 200
    seed: int = 10_000
    videos: int = 4
    confidence: float = 0.95

    def __post_init__(self) -> None:
        _check(self.episodes >= 1, f"evaluate.episodes must be >= 1, got {self.episodes}")
        _check(self.videos >= 0, f"evaluate.videos must be >= 0, got {self.videos}")
        _check(0 < self.confidence < 1, f"evaluate.confidence must be in (0, 1), got {self.confidence}")


#: the settings of ``simulate`` that change only the demos (an ``experiment.designs`` entry sets these)
DEMO_SETTINGS = ("demos_robust", "demos_risky", "robust_max_p_collision", "screen_samples", "risky_clearance")


@dataclass
class ExperimentConfig:
    """An experiment: a hydra sweep of jobs over a shared base run (``experiment=NAME``).

    Args:
        name: null (a plain run) or the experiment (``policy_improvement``, ``detection``).
        methods: row name -> the hydra overrides that make it (applied after the command
            line's, so a row's own settings win).
        seeds: values of ``policy.seed`` swept for every method.
        rows: the methods to run (null: all of them, in order).
        method: set per job by the sweep (the row being run).
        designs: ``experiment=demo_design``: design name -> the demo settings that make it
            (``simulate.demos_robust=30``, ...); every row and seed runs at every design, on
            the base run's world model and critic (trained once: they do not read the demos).
            Add one with ``+experiment.designs.NAME=[...]``.
        run_designs: the designs to run (null: all of them, in order).
    """

    name: Optional[str] = None
    methods: dict[str, list[str]] = field(default_factory=dict)
    rows: Optional[list[str]] = None
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    method: Optional[str] = None
    designs: dict[str, list[str]] = field(default_factory=dict)
    run_designs: Optional[list[str]] = None

    def __post_init__(self) -> None:
        _check(len(set(self.seeds)) == len(self.seeds), f"experiment.seeds has repeats: {self.seeds}")
        bad = [m for m in self.methods if not m.replace("_", "").isalnum()]
        _check(not bad, f"experiment.methods: names must be letters, digits and _, got {bad}")
        unknown = [r for r in (self.rows or []) if r not in self.methods]
        _check(not unknown, f"experiment.rows: unknown rows {unknown}; choose from {list(self.methods)}")
        bad = [d for d in self.designs if not d.replace("_", "").isalnum()]
        _check(not bad, f"experiment.designs: names must be letters, digits and _, got {bad}")
        unknown = [d for d in (self.run_designs or []) if d not in self.designs]
        _check(not unknown, f"experiment.run_designs: unknown designs {unknown}; choose from {list(self.designs)}")
        for d, overrides in self.designs.items():
            for o in overrides:
                key = o.split("=", 1)[0]
                _check(key.split(".")[-1] in DEMO_SETTINGS and key.startswith("simulate."),
                       f"experiment.designs.{d}: '{o}' is not a demo setting; a design sets only "
                       f"{', '.join('simulate.' + k for k in DEMO_SETTINGS)} (the world model and critic are "
                       "trained once, on data that does not depend on the demos)")


@dataclass
class LogConfig:
    """Experiment tracking.

    Args:
        wandb: ``offline`` (run files under ``<run_dir>/wandb``), ``online`` or ``disabled``.
        project / entity / group: wandb names (group defaults to the run directory's name).
        name: the wandb run name's prefix (null: the run directory's name); the stage is appended.
        tags: wandb tags (experiments tag each job with its method and weighting).
    """

    wandb: str = "offline"
    project: str = "pipeline-stressdream"
    entity: Optional[str] = None
    group: Optional[str] = None
    name: Optional[str] = None
    tags: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        _one_of("log.wandb", self.wandb, ("offline", "online", "disabled"))


@dataclass
class Config:
    """Top-level config.

    Args:
        stage: the stage to run (null: the whole DAG).
        run_dir: the run directory; one folder per stage inside it.
        force: rerun the selected stage even if its inputs and config are unchanged.
        resume: ``stage=finetune`` continues from the last checkpoint of the finished run in
            ``<run_dir>/finetune/checkpoints`` even though its config changed (e.g. more
            ``policy.steps``). A killed stage resumes by itself, without this flag.
        device: ``auto`` (a GPU when one is visible: ``cuda:LOCAL_RANK``), ``cpu``, ``cuda`` or
            ``cuda:N``; asking for a GPU where there is none exits 2 before any work.
        seed: global seed; every stage derives its own streams from it.
        profile_name: set by the ``profile`` group (smoke / default / precise / fidelity / paper).
    """

    stage: Optional[str] = None
    run_dir: str = "outputs/default"
    force: bool = False
    resume: bool = False
    device: str = "auto"
    seed: int = 0
    profile_name: str = "default"
    sim: SimConfig = field(default_factory=SimConfig)
    simulate: SimulateConfig = field(default_factory=SimulateConfig)
    log: LogConfig = field(default_factory=LogConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    dataset: Any = MISSING
    world_model: Any = MISSING
    critic: Any = MISSING
    steering: Any = MISSING
    policy: Any = MISSING
    weighting: Any = MISSING

    def __post_init__(self) -> None:
        _one_of("profile_name", self.profile_name, ("smoke", "default", "precise", "fidelity", "paper"))


def _registered_schemas(registry) -> dict[str, type]:
    """name -> config dataclass of every component of ``registry`` that names its ``schema``."""
    from pipeline.registry import resolve

    entries = (registry.get(name) for name in registry.names())
    return {c.name: resolve(c.meta["schema"]) for c in entries if "schema" in c.meta}


from pipeline.critics import CRITICS  # noqa: E402  (torch-free: the registrations name classes as strings)
from pipeline.policies import POLICIES  # noqa: E402
from pipeline.world_models import WORLD_MODELS  # noqa: E402

#: group -> schema name -> dataclass; a world model's, critic's or policy's comes from its registration
GROUP_SCHEMAS: dict[str, dict[str, type]] = {
    "dataset": {"dataset": DatasetConfig},
    "world_model": _registered_schemas(WORLD_MODELS),
    "critic": _registered_schemas(CRITICS),
    "steering": {"steering": SteeringConfig},
    "policy": _registered_schemas(POLICIES),
    "weighting": {"weighting": WeightingConfig},
}


def register_configs() -> None:
    """Store the schemas: ``pipeline_schema`` and ``<group>/<name>_schema``."""
    cs = ConfigStore.instance()
    cs.store(name="pipeline_schema", node=Config)
    for group, schemas in GROUP_SCHEMAS.items():
        for name, node in schemas.items():
            cs.store(group=group, name=f"{name}_schema", node=node)


register_configs()
