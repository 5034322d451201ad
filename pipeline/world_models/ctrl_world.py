"""Ctrl-World (Guo et al. 2025) on diffusers' Stable Video Diffusion components, behind the
project's world-model interface (:mod:`pipeline.world_models.base`).

Architecture (what the released checkpoint holds; ``../shared/DESIGN.md``):

- ``unet``: :class:`CtrlWorldUNet`, diffusers' ``UNetSpatioTemporalConditionModel`` with
  8 input channels (noisy latent + conditioning latent) and frame-level conditioning: one
  cross-attention token per frame instead of one sequence shared by all frames.
- ``action_encoder``: an MLP on the 7-dim pose (xyz, euler xyz, gripper; normalised to
  [-1, 1] by 1st/99th percentiles, DROID's by default: :mod:`pipeline.world_models.pose_stats`)
  giving one ``cross_attention_dim`` token per frame, plus the CLIP text embedding of the
  task (repeated to that width).
- ``vae``: SVD's ``AutoencoderKLTemporalDecoder``; latents scaled by its
  ``scaling_factor`` (0.18215); the three camera views are encoded one by one and stacked
  along latent height (exterior_1_left, exterior_2_left, wrist_left).
- ``text_encoder``: CLIP ``CLIPTextModelWithProjection``; ``image_encoder``: SVD's CLIP
  vision tower when the SVD folder has one (held so the released state dict, whose
  ``image_encoder.*`` weights it holds, loads strictly; Ctrl-World does not use it).

One window: 6 history latent frames (picked from the frames generated so far at
``history_index``) and the current frame (the conditioning latent, repeated over all
frames along channels) predict ``frames = 5`` latent frames at the poses
``[current, next 4]``; frame 0 re-creates the current frame, so a window adds 4 new frames
(``window = 4``) and the next one continues from its last. The noise of one window is
``(5, 4, 3 * H/8, W/8)``: ``D = 57,600`` at 192x320. Sampling is SVD's EulerDiscrete
(v-prediction, Karras sigmas, 50 steps) with classifier-free guidance whose scale ramps
linearly over the 5 frames from ``guidance_min`` (1.0) to ``guidance_max`` (2.0); the
unconditional branch zeroes the action/text tokens.

Loading (:meth:`CtrlWorld.from_pretrained`): the released ``checkpoint-10000.pt`` state dict
plus local folders (or hub ids) of ``stabilityai/stable-video-diffusion-img2vid`` (with its
``image_encoder/``) and ``openai/clip-vit-base-patch32``; the state dict must fit exactly
(missing or unexpected keys and shape mismatches are reported by name; its key names and
shapes are tested against the released module's, ``tests/test_ctrl_world_release.py``).
Without a checkpoint the UNet starts from SVD's weights and the action encoder from scratch
(for fine-tuning). Where the project's rollout differs from the release's and why:
``docs/ctrl_world.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import UNetSpatioTemporalConditionModel

from pipeline.config import CtrlWorldArchitecture
from pipeline.world_models.base import WindowContext, WorldModel
from pipeline.world_models.pose_stats import droid_pose_stats, normalize_poses

FORMAT = "pipeline.ctrl_world/1"

#: the scheduler of stabilityai/stable-video-diffusion-img2vid (its scheduler_config.json)
SVD_SCHEDULER = {"beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
                 "interpolation_type": "linear", "num_train_timesteps": 1000, "prediction_type": "v_prediction",
                 "sigma_max": 700.0, "sigma_min": 0.002, "steps_offset": 1, "timestep_spacing": "leading",
                 "timestep_type": "continuous", "use_karras_sigmas": True}


@dataclass
class CtrlWorldSpec(CtrlWorldArchitecture):
    """The config's :class:`~pipeline.config.CtrlWorldArchitecture` and what the data card
    decides (stored in the checkpoint): camera ``views``, latent ``frames`` per window, the
    pose ``action_dim``, the ``task`` text and ``action_low`` / ``action_high``, the 1st / 99th
    pose percentiles of ``pose_stats``. ``history_index`` is a tuple here; the first frame is
    repeated ``history_buffer`` times before the generated ones."""

    history_index: tuple = (0, 0, -12, -9, -6, -3)
    views: int = 3
    frames: int = 5
    history_buffer: int = 24
    action_dim: int = 7
    task: str = ""
    action_low: list = field(default_factory=lambda: list(droid_pose_stats().q01))
    action_high: list = field(default_factory=lambda: list(droid_pose_stats().q99))

    @property
    def history(self) -> int:
        return len(self.history_index)

    def noise_shape(self, vae_factor: int = 8, latent_channels: int = 4) -> tuple[int, int, int, int]:
        """One window's noise: ``(frames, channels, views * H / f, W / f)``."""
        if self.height % vae_factor or self.width % vae_factor:
            raise ValueError(f"{self.height}x{self.width} frames are not multiples of the VAE's factor {vae_factor}")
        return (self.frames, latent_channels, self.views * self.height // vae_factor, self.width // vae_factor)

    def noise_dim(self, vae_factor: int = 8, latent_channels: int = 4) -> int:
        return math.prod(self.noise_shape(vae_factor, latent_channels))


class CtrlWorldUNet(UNetSpatioTemporalConditionModel):
    """SVD's spatio-temporal UNet with frame-level conditioning.

    ``encoder_hidden_states`` is ``(B, F, D)``: token f conditions frame f only (the stock
    model repeats one ``(B, S, D)`` sequence for every frame). Otherwise the forward pass is
    the stock one: time and added-time embeddings, frames flattened into the batch, the
    down / mid / up blocks with ``image_only_indicator`` zero, the output convolution.
    """

    def forward(self, sample, timestep, encoder_hidden_states, added_time_ids, return_dict: bool = False):
        B, Fr = sample.shape[:2]
        if encoder_hidden_states.shape[:2] != (B, Fr):
            raise ValueError(f"frame-level conditioning needs one token per frame: got {tuple(encoder_hidden_states.shape)} "
                             f"for {Fr} frames")
        t = timestep if torch.is_tensor(timestep) else torch.tensor([timestep], device=sample.device)
        t = t.to(sample.device).reshape(-1).expand(B)
        emb = self.time_embedding(self.time_proj(t).to(sample.dtype))
        added = self.add_time_proj(added_time_ids.flatten()).reshape(B, -1).to(emb.dtype)
        emb = (emb + self.add_embedding(added)).repeat_interleave(Fr, dim=0)
        context = encoder_hidden_states.reshape(B * Fr, 1, encoder_hidden_states.shape[-1])
        indicator = torch.zeros(B, Fr, dtype=sample.dtype, device=sample.device)
        h = self.conv_in(sample.flatten(0, 1))
        skips = (h,)
        for block in self.down_blocks:
            kw = {"encoder_hidden_states": context} if getattr(block, "has_cross_attention", False) else {}
            h, res = block(hidden_states=h, temb=emb, image_only_indicator=indicator, **kw)
            skips += res
        h = self.mid_block(hidden_states=h, temb=emb, encoder_hidden_states=context, image_only_indicator=indicator)
        for i, block in enumerate(self.up_blocks):
            res, skips = skips[-len(block.resnets):], skips[:-len(block.resnets)]
            size = skips[-1].shape[2:] if i < len(self.up_blocks) - 1 and skips else None
            kw = {"encoder_hidden_states": context} if getattr(block, "has_cross_attention", False) else {}
            h = block(hidden_states=h, temb=emb, res_hidden_states_tuple=res, upsample_size=size,
                      image_only_indicator=indicator, **kw)
        h = self.conv_out(self.conv_act(self.conv_norm_out(h)))
        out = h.reshape(B, Fr, *h.shape[1:])
        if not return_dict:
            return (out,)
        from diffusers.models.unets.unet_spatio_temporal_condition import UNetSpatioTemporalConditionOutput

        return UNetSpatioTemporalConditionOutput(sample=out)


class ActionEncoder(torch.nn.Module):
    """Pose -> one token per frame: ``Linear-SiLU-Linear-SiLU-Linear`` (+ the task's text embedding)."""

    def __init__(self, action_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.action_encode = torch.nn.Sequential(
            torch.nn.Linear(action_dim, hidden), torch.nn.SiLU(), torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
            torch.nn.Linear(hidden, out_dim))

    def forward(self, poses: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        tokens = self.action_encode(poses)  # (B, F, D)
        if text is not None:
            reps = tokens.shape[-1] // text.shape[-1]
            tokens = tokens + text.repeat(1, reps)[:, None].to(tokens.dtype)
        return tokens


@dataclass
class CtrlHistory:
    """What the next window is conditioned on: the generated latent frames kept so far
    ``(B, N, C, views*h, w)`` (one per window, the first frame repeated to fill the buffer)
    and their poses ``(B, N, action_dim)`` (raw)."""

    latents: torch.Tensor
    poses: torch.Tensor

    def detach(self) -> CtrlHistory:
        return CtrlHistory(self.latents.detach(), self.poses.detach())

    @property
    def shape(self):
        return self.latents.shape


@dataclass
class CtrlContext(WindowContext):
    """``history``: the 6 history latents; ``actions``: the 11 normalised poses (6 history +
    current + 4 future); ``condition``: the current latent frame; ``tokens``: the action/text
    tokens (B, 11, D)."""

    condition: torch.Tensor | None = None
    tokens: torch.Tensor | None = None


class CtrlWorld(WorldModel):
    name = "ctrl_world"

    def __init__(self, spec: CtrlWorldSpec, unet: CtrlWorldUNet, vae, text_encoder, tokenizer, scheduler,
                 image_encoder=None, sources: dict | None = None):
        super().__init__()
        self.spec = spec
        self.unet, self.vae, self.text_encoder = unet, vae, text_encoder
        if image_encoder is not None:
            self.image_encoder = image_encoder
        self.tokenizer, self.scheduler = tokenizer, scheduler
        self.action_encoder = ActionEncoder(spec.action_dim, spec.action_hidden, int(unet.config.cross_attention_dim))
        self.window = spec.frames - 1
        self.views = spec.views
        self.vae_factor = 2 ** (len(vae.config.block_out_channels) - 1)
        self.latent_channels = int(vae.config.latent_channels)
        self.scaling = float(vae.config.scaling_factor)
        lo = torch.tensor(list(spec.action_low), dtype=torch.float32)
        hi = torch.tensor(list(spec.action_high), dtype=torch.float32)
        if lo.numel() != spec.action_dim or hi.numel() != spec.action_dim:
            raise ValueError(f"action_low / action_high ({spec.pose_stats} pose statistics) need {spec.action_dim} "
                             f"values each, got {lo.numel()} / {hi.numel()}")
        # plain float32 tensors, not buffers: model.to(torch.bfloat16) would round DROID's roll range
        # 3.1375 to 3.1406 (normalize_poses moves them to the poses' device)
        self.action_low, self.action_high = lo, hi
        self.sources = dict(sources or {})
        self._text: dict[str, torch.Tensor] = {}
        for m in (self.vae, self.text_encoder, getattr(self, "image_encoder", None)):
            if m is not None:
                m.requires_grad_(False)
        self.eval()

    # --- building and loading ------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, spec: CtrlWorldSpec, svd_model: str, clip_model: str,
                        checkpoint: str | None = None, dtype: torch.dtype = torch.float32) -> CtrlWorld:
        from diffusers import AutoencoderKLTemporalDecoder, EulerDiscreteScheduler
        from transformers import AutoTokenizer, CLIPTextModelWithProjection, CLIPVisionModelWithProjection

        svd = str(svd_model)
        if checkpoint is None:
            unet = CtrlWorldUNet.from_pretrained(svd, subfolder="unet")
        else:
            unet = CtrlWorldUNet.from_config(CtrlWorldUNet.load_config(svd, subfolder="unet"))
        vae = AutoencoderKLTemporalDecoder.from_pretrained(svd, subfolder="vae")
        scheduler = EulerDiscreteScheduler.from_pretrained(svd, subfolder="scheduler")
        image_encoder = None
        if (Path(svd) / "image_encoder").is_dir() or not Path(svd).exists():
            image_encoder = CLIPVisionModelWithProjection.from_pretrained(svd, subfolder="image_encoder")
        text_encoder = CLIPTextModelWithProjection.from_pretrained(str(clip_model))
        tokenizer = AutoTokenizer.from_pretrained(str(clip_model))
        model = cls(spec, unet, vae, text_encoder, tokenizer, scheduler, image_encoder,
                    sources={"svd_model": svd, "clip_model": str(clip_model), "checkpoint": checkpoint})
        if checkpoint is not None:
            model.load_released(torch.load(checkpoint, map_location="cpu", weights_only=True, mmap=True), checkpoint)
        return model.to(dtype)

    def load_released(self, state: dict, where: str = "the checkpoint") -> None:
        """Load a Ctrl-World state dict strictly; ``ValueError`` naming what does not fit (the
        ``image_encoder.*`` weights, with the fix, when the SVD folder had no ``image_encoder/``)."""
        if "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))

        def names(keys: list[str]) -> str:
            return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")

        problems = []
        encoder = [k for k in unexpected if k.startswith("image_encoder.")]
        if encoder and not hasattr(self, "image_encoder"):
            problems.append(f"{len(encoder)} unexpected image_encoder.* key(s) (e.g. {encoder[0]}): the SVD folder "
                            f"{self.sources.get('svd_model', '')} has no image_encoder/ subfolder; copy "
                            "stabilityai/stable-video-diffusion-img2vid's image_encoder/ into it")
            unexpected = [k for k in unexpected if not k.startswith("image_encoder.")]
        if missing:
            problems.append(f"{len(missing)} missing key(s): {names(missing)}")
        if unexpected:
            problems.append(f"{len(unexpected)} unexpected key(s): {names(unexpected)}")
        if shapes:
            k = shapes[0]
            problems.append(f"{len(shapes)} shape mismatch(es), e.g. {k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}")
        if problems:
            raise ValueError(f"{where} does not fit this Ctrl-World: " + "; ".join(problems))
        self.load_state_dict(state, strict=True)

    def checkpoint(self) -> dict:
        return {"format": FORMAT, "spec": dataclasses.asdict(self.spec), **self.sources}

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> CtrlWorld:
        # model.pt files written before pose_stats was recorded hold the dataset's percentiles
        spec = CtrlWorldSpec(**{"pose_stats": "dataset", **ckpt["spec"],
                                "history_index": tuple(ckpt["spec"]["history_index"])})
        dtype = torch.bfloat16 if torch.cuda.is_available() else torch.float32
        weights = ckpt.get("checkpoint")
        if weights is not None and not Path(weights).is_absolute() and ckpt.get("folder"):
            weights = str(Path(ckpt["folder"]) / weights)
        return cls.from_pretrained(spec, ckpt["svd_model"], ckpt["clip_model"], weights, dtype=dtype)

    @property
    def dtype(self) -> torch.dtype:
        return next(self.unet.parameters()).dtype

    # --- diffusion ---------------------------------------------------------------------
    def noise_shape(self, context=None) -> tuple[int, ...]:
        return self.spec.noise_shape(self.vae_factor, self.latent_channels)

    def _scheduler(self, steps: int | None):
        import copy

        sch = copy.deepcopy(self.scheduler)
        sch.set_timesteps(int(steps or self.spec.sampling_steps), device="cpu")
        return sch

    def sigmas(self, steps: int | None = None) -> torch.Tensor:
        return self._scheduler(steps).sigmas.float()

    def initial_x(self, noise: torch.Tensor) -> torch.Tensor:
        """SVD scales the starting noise by the scheduler's ``init_noise_sigma``."""
        return noise * float(self._scheduler(None).init_noise_sigma)

    def guidance(self, device) -> torch.Tensor:
        """Per-frame guidance scale ``(frames,)``: linear from guidance_min to guidance_max."""
        return torch.linspace(self.spec.guidance_min, self.spec.guidance_max, self.spec.frames, device=device)

    def denoise(self, x: torch.Tensor, sigma: torch.Tensor, context: CtrlContext) -> torch.Tensor:
        """Clean estimate of the window ``x (B, frames, C, h, w)`` at noise ``sigma`` (v-prediction
        preconditioning, classifier-free guidance on the action/text tokens)."""
        B = x.shape[0]
        s = sigma.reshape(-1).to(x.device, torch.float32).expand(B).view(B, 1, 1, 1, 1)
        c_in, c_skip, c_out = 1 / (s ** 2 + 1).sqrt(), 1 / (s ** 2 + 1), -s / (s ** 2 + 1).sqrt()
        dt = self.dtype
        frames = torch.cat([context.history.to(dt), (c_in * x).to(dt)], dim=1)  # (B, 6 + 5, C, h, w)
        cond = (context.condition / self.scaling).to(dt)[:, None].expand(-1, frames.shape[1], -1, -1, -1)
        inp = torch.cat([frames, cond], dim=2)
        tokens = context.tokens.to(dt)
        guided = self.spec.guidance_max > 1.0
        if guided:
            inp = torch.cat([inp, inp])
            tokens = torch.cat([torch.zeros_like(tokens), tokens])
        ids = torch.tensor([self.spec.fps, self.spec.motion_bucket_id, self.spec.noise_aug_strength],
                           device=x.device, dtype=dt).expand(inp.shape[0], 3)
        c_noise = (s.reshape(B).log() / 4).to(dt)
        out = self.unet(inp, c_noise.repeat(2) if guided else c_noise, tokens, ids)[0][:, -self.spec.frames:].float()
        if guided:
            uncond, condi = out.chunk(2)
            out = uncond + self.guidance(x.device).view(1, -1, 1, 1, 1) * (condi - uncond)
        return c_skip * x + c_out * out

    def denoising_loss(self, latents: torch.Tensor, poses: torch.Tensor, d: dict) -> torch.Tensor:
        """Ctrl-World's training loss, per sample ``(b,)``.

        ``latents (b, 6 + 5, C, V h, w)``: history frames then the 5 frames from the current one;
        ``poses (b, 11, A)`` raw; ``d``: the sample's random draws (``train_ctrl_world.draws``):
        log-normal sigma (P_mean 0.7, P_std 1.6), history noise augmentation (sigma_h = 0.3 x
        N(0, 1)), conditioning-frame noise (sigma_c ~ U(0, 0.2)), token dropout 5%. The loss is
        the EDM-weighted squared error of the clean estimate on the 5 future frames."""
        Hh, Fr = self.spec.history, self.spec.frames
        hist, fut = latents[:, :Hh].float(), latents[:, Hh:].float()
        b = latents.shape[0]
        sigma = (d["sigma"] * 1.6 + 0.7).exp().view(b, 1, 1, 1, 1)
        c_in, c_skip, c_out = 1 / (sigma ** 2 + 1).sqrt(), 1 / (sigma ** 2 + 1), -sigma / (sigma ** 2 + 1).sqrt()
        noisy = fut + d["noise"] * sigma
        sh = (d["sigma_h"] * 0.3).view(b, Hh, 1, 1, 1)
        noisy_hist = (hist + sh * d["history_noise"]) / (sh ** 2 + 1).sqrt()
        sc = (d["sigma_c"] * 0.2).view(b, 1, 1, 1)
        cond = (fut[:, 0] + sc * d["condition_noise"]) / (sc ** 2 + 1).sqrt() / self.scaling
        frames = torch.cat([noisy_hist, c_in * noisy], dim=1)
        inp = torch.cat([frames, cond[:, None].expand(-1, Hh + Fr, -1, -1, -1)], dim=2)
        text = self.text_embedding(b, latents.device)
        tokens = self.action_encoder(self.normalize_actions(poses), text)
        tokens = tokens * (d["keep"] > 0.05).view(b, 1, 1).to(tokens.dtype)
        ids = torch.tensor([self.spec.fps, self.spec.motion_bucket_id, 0.0], device=latents.device).expand(b, 3)
        out = self.unet(inp, (sigma.view(b).log() / 4), tokens, ids)[0][:, Hh:].float()
        pred = c_skip * noisy + c_out * out
        weight = (sigma ** 2 + 1) / sigma ** 2
        return ((pred - fut) ** 2 * weight).mean(dim=(1, 2, 3, 4))

    def to_latents(self, x0: torch.Tensor, context) -> torch.Tensor:
        """The window's new frames: all but frame 0 (which re-creates the current frame)."""
        return x0[:, 1:]

    # --- actions, text and history -------------------------------------------------------
    def normalize_actions(self, poses: torch.Tensor) -> torch.Tensor:
        """Raw poses ``(..., A)`` -> [-1, 1] by the spec's percentiles (:func:`normalize_poses`)."""
        return normalize_poses(poses, self.action_low, self.action_high)

    def text_embedding(self, batch: int, device) -> torch.Tensor | None:
        task = self.spec.task
        if not task:
            return None
        if task not in self._text:
            enc = self.tokenizer([task], padding="max_length", truncation=True, return_tensors="pt")
            with torch.no_grad():
                emb = self.text_encoder(**{k: v.to(device) for k, v in enc.items()}).text_embeds
            self._text = {task: emb}
        return self._text[task].to(device).expand(batch, -1)

    def first_history(self, latents: torch.Tensor, poses: torch.Tensor) -> CtrlHistory:
        """The history of the first window: the observed frame ``(B, C, views*h, w)`` and its pose ``(B, A)``
        repeated over the buffer (as the released rollout starts)."""
        n = self.spec.history_buffer
        return CtrlHistory(latents[:, None].expand(-1, n, *latents.shape[1:]).clone(),
                           poses[:, None].expand(-1, n, poses.shape[-1]).clone())

    def context(self, history: CtrlHistory, actions: torch.Tensor) -> CtrlContext:
        """A window from the history and the window's next ``window`` raw poses ``(B, 4, A)``."""
        idx = list(self.spec.history_index)
        his_lat = history.latents[:, idx]
        poses = torch.cat([history.poses[:, idx], history.poses[:, -1:], actions], dim=1)  # 6 + 1 + 4
        norm = self.normalize_actions(poses)
        text = self.text_embedding(norm.shape[0], norm.device)
        tokens = self.action_encoder(norm.to(self.dtype), None if text is None else text.to(self.dtype))
        return CtrlContext(history=his_lat, actions=norm, condition=history.latents[:, -1], tokens=tokens)

    def next_history(self, history: CtrlHistory, window_latents: torch.Tensor, actions=None) -> CtrlHistory:
        """Append the window's last frame and pose (the released rollout keeps one frame per window)."""
        return CtrlHistory(torch.cat([history.latents, window_latents[:, -1:]], dim=1),
                           torch.cat([history.poses, actions[:, -1:].to(history.poses.dtype)], dim=1))

    # --- pixels ------------------------------------------------------------------------
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, V, T, 3, H, W)`` in [0, 1] -> ``(B, T, C, V*h, w)`` (the posterior mean, scaled)."""
        B, V, T = video.shape[:3]
        x = video.flatten(0, 2).to(self.dtype) * 2 - 1
        z = self.vae.encode(x).latent_dist.mode() * self.scaling
        z = z.view(B, V, T, *z.shape[1:]).float()
        return torch.cat(list(z.unbind(1)), dim=-2)  # views stacked along height

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """``(B, T, C, V*h, w)`` -> ``(B, V, T, 3, H, W)`` in [0, 1]; differentiable. Each view's frames
        are decoded as one clip (the temporal decoder), in chunks of ``decode_chunk`` frames."""
        B, T = latents.shape[:2]
        V = self.views
        z = torch.stack(latents.chunk(V, dim=-2), dim=1)  # (B, V, T, C, h, w)
        clips = z.flatten(0, 1) / self.scaling  # (B V, T, C, h, w)
        outs = []
        for c in clips:
            parts = [self.vae.decode(c[i:i + self.spec.decode_chunk].to(self.dtype),
                                     num_frames=len(c[i:i + self.spec.decode_chunk])).sample
                     for i in range(0, T, self.spec.decode_chunk)]
            outs.append(torch.cat(parts))
        video = torch.stack(outs).float()
        return (video / 2 + 0.5).clamp(0, 1).view(B, V, T, *video.shape[2:])

    # --- autoregressive imagination ------------------------------------------------------
    def imagine(self, first_latents, actions: torch.Tensor, noise: torch.Tensor, steps: int | None = None,
                grad: bool = False) -> torch.Tensor:
        if not isinstance(first_latents, CtrlHistory):
            raise TypeError("Ctrl-World imagines from a CtrlHistory (CtrlWorld.first_history(latent, pose))")
        return super().imagine(first_latents, actions, noise, steps, grad)


#: the SVD folder's subfolders Ctrl-World builds from (``image_encoder`` only for a state dict that holds it)
SVD_SUBFOLDERS = ("unet", "vae", "scheduler")


def checkpoint_keys(checkpoint: str) -> list[str] | None:
    """The state dict's key names, read without its weights (memory-mapped); None if unreadable so."""
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # not a zip-format torch file: from_pretrained reports it
        return None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    return list(state) if isinstance(state, dict) else None


def missing_svd_subfolders(svd_model: str, checkpoint: str | None) -> list[str]:
    """Subfolders a local SVD folder lacks: ``unet/``, ``vae/``, ``scheduler/``, and ``image_encoder/``
    when the checkpoint holds ``image_encoder.*`` weights (the released one does). A hub id (no
    such local path) is left to :meth:`CtrlWorld.from_pretrained`."""
    root = Path(svd_model)
    if not root.exists():
        return []
    need = list(SVD_SUBFOLDERS)
    keys = checkpoint_keys(checkpoint) if checkpoint is not None else None
    if keys and any(k.startswith("image_encoder.") for k in keys):
        need.append("image_encoder")
    return [d for d in need if not (root / d).is_dir()]


def resize_views(video: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``(..., 3, h, w)`` -> ``(..., 3, height, width)`` (bilinear, antialiased) when the sizes differ."""
    if tuple(video.shape[-2:]) == (height, width):
        return video
    lead = video.shape[:-3]
    x = F.interpolate(video.reshape(-1, *video.shape[-3:]), size=(height, width), mode="bilinear",
                      align_corners=False, antialias=True)
    return x.view(*lead, *x.shape[1:])
