"""Fine-tuning Ctrl-World on the task's own LeRobot data (paper Appendix E.1; issue 10).

- **Latents** of every frame (three views, frozen SVD VAE, posterior mean x scaling factor)
  are computed once and cached on disk (``world_model.finetune.latent_cache``, default
  ``~/.cache/stressdream/ctrl_world_latents``) under a key of the dataset (every file's
  path, size and modification time), the VAE (its configuration and weights), the view size,
  the cameras, the pose keys and the frame subsampling: a second run on the same data reuses
  them, a changed frame (or VAE) rebuilds them.
- **Windows**: every current frame ``s`` whose 4 next frames are recorded; history frames at
  ``s + 4 (i + 1)`` for the rollout's history index ``i < 0`` (``[0, 0, -12, -9, -6, -3]``:
  frames 0, 0, s-44, s-32, s-20, s-8, clamped at 0), which is where the released rollout's
  history buffer puts them when it imagines from frame 0, 4 frames per window.
- **Loss** (Ctrl-World's recipe, :meth:`CtrlWorld.denoising_loss`): log-normal sigma
  (P_mean 0.7, P_std 1.6), EDM weighting, loss on the 5 future frames only, history frames
  noise-augmented (sigma ~ |N(0, 0.3^2)|), the conditioning frame noised (sigma ~ U(0, 0.2)),
  the action/text tokens dropped with probability 0.05 (classifier-free guidance).
- **Batches**: the global batch (``batch_size``, default 64) and all its random draws come
  from one seeded generator; with N processes (``accelerate launch``) rank r takes its share
  of ``batch_size / N`` and the gradients are summed (all-reduce), so N processes follow the
  one-process loss curve (up to float summation order).
- **Full fine-tuning or LoRA** (peft, on the UNet's attention projections; merged into the
  weights at the end), AdamW (paper: lr 1e-6, 10,000 steps), gradient clipping 1.0, bf16
  autocast on a GPU (or fp16 with loss scaling), fp32 weights, gradient checkpointing.
- **Checkpoints** with resume under the stage's resume folder; held-out evaluation before and
  after (denoising loss on held-out windows with fixed draws; per-frame error of nominal
  imaginations against the recorded frames, :func:`recorded_videos`); an mp4 of a held-out
  nominal imagination every ``video_every`` steps (logged to wandb).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

CACHE_FORMAT = "pipeline.ctrl_world_latents/1"


@dataclass
class EpisodeLatents:
    episode_index: int
    latents: torch.Tensor  # (n, C, V h, w) float32
    poses: torch.Tensor  # (n, A)


# --- the latent cache ---------------------------------------------------------------------
def dataset_fingerprint(root) -> str:
    """Every file under ``root``: relative path, size and modification time."""
    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(root.rglob("*")):
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts):
            st = p.stat()
            h.update(f"{p.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def module_fingerprint(module: torch.nn.Module) -> str:
    """The module's configuration (when it has one) and every weight's bytes."""
    h = hashlib.sha256(json.dumps(dict(getattr(module, "config", {}) or {}), sort_keys=True, default=str).encode())
    for k, v in module.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stressdream" / "ctrl_world_latents"


def cache_key(model, root, card) -> str:
    parts = {"format": CACHE_FORMAT, "data": dataset_fingerprint(root), "vae": module_fingerprint(model.vae),
             "size": [model.spec.height, model.spec.width], "cameras": list(card.cameras),
             "poses": list(card.action_keys), "subsample": int(card.subsample)}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


@torch.no_grad()
def encode_episodes(model, root, card, episodes, chunk_frames: int = 16, progress: bool = True) -> list[EpisodeLatents]:
    """Latents of every frame of ``episodes`` (rows of the ingest manifest) at the world model's rate."""
    from tqdm.auto import tqdm

    from pipeline.data.views import iter_episode_views
    from pipeline.world_models.ctrl_world import resize_views

    dev = next(model.parameters()).device
    out = []
    rows = list(zip(episodes["episode_index"], episodes["dataset_from_index"], episodes["dataset_to_index"]))
    views = iter_episode_views(root, list(card.cameras), list(card.action_keys), rows, card.subsample)
    for ev in tqdm(views, total=len(rows), desc="ctrl_world latents", unit="episode", leave=False,
                   disable=not progress):
        video = torch.from_numpy(np.ascontiguousarray(ev.video)).permute(1, 0, 4, 2, 3)  # (V, n, 3, H, W) uint8
        parts = []
        for a in range(0, video.shape[1], chunk_frames):
            x = resize_views(video[:, a:a + chunk_frames].to(dev).float() / 255.0, model.spec.height, model.spec.width)
            parts.append(model.encode(x[None])[0].cpu())
        out.append(EpisodeLatents(int(ev.episode_index), torch.cat(parts), torch.from_numpy(ev.poses).float()))
    return out


def cached_latents(model, root, card, episodes, cache_dir: Path | None = None, dist=None,
                   progress: bool = True) -> tuple[list[EpisodeLatents], dict]:
    """The episodes' latents from the cache, or encoded and cached (rank 0 encodes, the others wait)."""
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    key = cache_key(model, root, card)
    path = cache_dir / f"{key[:32]}.pt"
    reused = path.is_file()
    if not reused and (dist is None or dist.is_main):
        eps = encode_episodes(model, root, card, episodes, progress=progress)
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        torch.save({"format": CACHE_FORMAT, "key": key,
                    "episodes": [(e.episode_index, e.latents, e.poses) for e in eps]}, tmp)
        os.replace(tmp, path)
    if dist is not None:
        dist.barrier()
    blob = torch.load(path, weights_only=True)
    if blob.get("key") != key:
        raise RuntimeError(f"latent cache {path} holds another key; delete it")
    want = {int(i) for i in episodes["episode_index"]}
    eps = [EpisodeLatents(int(i), lat, pose) for i, lat, pose in blob["episodes"] if int(i) in want]
    return eps, {"path": str(path), "key": key, "reused": bool(reused)}


# --- windows ------------------------------------------------------------------------------
def history_offsets(spec) -> list[int | None]:
    """For each history slot: ``None`` (frame 0) or the offset from the current frame."""
    H = spec.frames - 1
    return [None if i >= 0 else H * (i + 1) for i in spec.history_index]


def window_frames(spec, s: int) -> list[int]:
    """Frame indices of one training clip: 6 history frames then the 5 frames ``s .. s+4``."""
    hist = [0 if o is None else max(0, s + o) for o in history_offsets(spec)]
    return hist + list(range(s, s + spec.frames))


def all_windows(episodes: list[EpisodeLatents], spec) -> np.ndarray:
    """``(N, 2)`` (episode position, current frame) of every clip whose future is recorded."""
    out = [(k, s) for k, e in enumerate(episodes) for s in range(0, len(e.latents) - spec.frames + 1)]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def clip_batch(episodes: list[EpisodeLatents], spec, picks: np.ndarray, device) -> tuple[torch.Tensor, torch.Tensor]:
    lat, pose = [], []
    for k, s in picks:
        idx = window_frames(spec, int(s))
        lat.append(episodes[int(k)].latents[idx])
        pose.append(episodes[int(k)].poses[idx])
    return torch.stack(lat).to(device), torch.stack(pose).to(device)


def draws(model, B: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """All the random numbers of one global batch (CPU, from ``gen``)."""
    C, h, w = model.noise_shape()[1:]
    F, Hh = model.spec.frames, model.spec.history
    return {"sigma": torch.randn(B, generator=gen), "noise": torch.randn(B, F, C, h, w, generator=gen),
            "sigma_h": torch.randn(B, Hh, generator=gen), "history_noise": torch.randn(B, Hh, C, h, w, generator=gen),
            "sigma_c": torch.rand(B, generator=gen), "condition_noise": torch.randn(B, C, h, w, generator=gen),
            "keep": torch.rand(B, generator=gen)}


def _slice(d: dict, a: int, b: int, device) -> dict:
    return {k: v[a:b].to(device) for k, v in d.items()}


# --- LoRA ---------------------------------------------------------------------------------
LORA_TARGETS = ["to_q", "to_k", "to_v", "to_out.0"]


def add_lora(unet, rank: int, alpha: float) -> None:
    from peft import LoraConfig, inject_adapter_in_model

    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=alpha, target_modules=LORA_TARGETS, init_lora_weights=True),
                            unet)


def merged_state_dict(model) -> dict[str, torch.Tensor]:
    """The model's state dict with any LoRA merged into its base weights (the plain key names)."""
    from peft.tuners.lora import LoraLayer

    for m in model.modules():
        if isinstance(m, LoraLayer) and not m.merged:
            m.merge()
    out = {}
    for k, v in model.state_dict().items():
        if ".lora_" in k:
            continue
        out[k.replace(".base_layer.", ".")] = v
    return out


# --- evaluation ---------------------------------------------------------------------------
def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``world_model.finetune.precision`` (None: fp32)."""
    if precision == "auto":
        precision = "bf16" if device.type == "cuda" else "fp32"
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)


@torch.no_grad()
def heldout_loss(model, episodes, picks: np.ndarray, d: dict, device, batch: int = 8,
                 amp: torch.dtype | None = None) -> float:
    if len(picks) == 0:
        return float("nan")
    total = 0.0
    for a in range(0, len(picks), batch):
        lat, pose = clip_batch(episodes, model.spec, picks[a:a + batch], device)
        with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            total += float(model.denoising_loss(lat, pose, _slice(d, a, a + len(lat), device)).float().sum())
    return total / len(picks)


@torch.no_grad()
def nominal_frame_errors(model, episodes, frames: int, seed: int, steps: int | None = None,
                         real_videos: dict | None = None) -> tuple[list[float], list]:
    """Per-frame MSE (pixels in [0, 1]) of the nominal imagination of each episode's first
    ``frames`` frames against its recorded frames (``real_videos[episode_index]``: ``(V, n, 3, H, W)``
    at the model's size; without them, the VAE's reconstructions of the recorded frames), averaged
    over episodes; and the (recorded, imagined) videos."""
    from pipeline.steering.episodes import episode_seed
    from pipeline.steering.steerer import initial_noise
    from pipeline.world_models.base import windows_needed

    dev = next(model.parameters()).device
    errs, videos = [], []
    for e in episodes:
        n = min(frames, len(e.latents) - 1)
        if n < 1:
            continue
        K = windows_needed(n, model.window)
        noise = initial_noise(episode_seed(seed, e.episode_index), K, model.noise_shape())[None].to(dev)
        hist = model.first_history(e.latents[:1].to(dev), e.poses[:1].to(dev))
        acts = e.poses[1:n + 1][None].to(dev)
        lat = model.imagine(hist, acts, noise, steps)
        imagined = model.decode(lat)[0]  # (V, n, 3, H, W)
        if real_videos is not None and e.episode_index in real_videos:
            real = real_videos[e.episode_index][:, 1:n + 1].to(dev).float()
        else:
            real = model.decode(e.latents[1:n + 1][None].to(dev))[0]
        errs.append(((imagined - real) ** 2).mean(dim=(0, 2, 3, 4)).cpu().numpy())
        videos.append((real.cpu(), imagined.cpu()))
    if not errs:
        return [], videos
    L = min(len(x) for x in errs)
    return [float(v) for v in np.mean([x[:L] for x in errs], axis=0)], videos


def recorded_videos(model, root, card, episodes, ids) -> dict[int, torch.Tensor]:
    """The recorded frames of the episodes ``ids`` (rows of the ingest manifest) at the world
    model's rate and size: ``{episode_index: (V, n, 3, H, W)}`` in [0, 1]."""
    from pipeline.data.views import load_episode_views
    from pipeline.world_models.ctrl_world import resize_views

    rows = episodes[episodes["episode_index"].isin(list(ids))]
    got = load_episode_views(root, list(card.cameras), list(card.action_keys),
                             list(zip(rows["episode_index"], rows["dataset_from_index"], rows["dataset_to_index"])),
                             card.subsample)
    return {ev.episode_index: resize_views(torch.from_numpy(np.ascontiguousarray(ev.video)).permute(1, 0, 4, 2, 3)
                                           .float() / 255.0, model.spec.height, model.spec.width) for ev in got}


def write_video(path: Path, real: torch.Tensor, imagined: torch.Tensor, fps: int) -> None:
    """mp4: recorded | imagined, views stacked vertically."""
    from pipeline.video import to_uint8_frames, write_mp4

    def tall(v):
        return torch.cat(list(v.unbind(0)), dim=2)

    gap = torch.ones(real.shape[1], 3, tall(real).shape[2], 2)
    u8 = to_uint8_frames(torch.cat([tall(real), gap, tall(imagined)], dim=3), 1)
    h, w = u8.shape[1] - u8.shape[1] % 2, u8.shape[2] - u8.shape[2] % 2
    write_mp4(path, u8[:, :h, :w], fps)


# --- the loop -----------------------------------------------------------------------------
def finetune(model, train_eps: list[EpisodeLatents], held_eps: list[EpisodeLatents], fc, seed: int, *, dist,
             resume_dir: Path, device: torch.device, tracker=None, video_dir: Path | None = None, fps: int = 5,
             progress: bool = True, real_videos: dict | None = None) -> dict:
    """Fine-tune ``model`` (in place) for ``fc.steps`` steps; returns the metrics and the loss curve."""
    from pipeline.training.loop import Loop

    td = None
    if dist.enabled:
        import torch.distributed as td
    rank = dist.rank
    B = int(fc.batch_size)
    b = dist.local_batch(B, "world_model.finetune.batch_size")
    windows = all_windows(train_eps, model.spec)
    if len(windows) == 0:
        raise ValueError(f"no training episode has {model.spec.frames} frames at the world model's rate")
    amp = autocast_dtype(fc.precision, device)
    scaler = torch.amp.GradScaler(device.type, enabled=amp == torch.float16)  # fp16 needs loss scaling
    torch.manual_seed(seed)
    if fc.mode == "lora":
        model.unet.requires_grad_(False)
        add_lora(model.unet, fc.lora_rank, fc.lora_alpha)
    else:
        model.unet.requires_grad_(True)
    model.action_encoder.requires_grad_(True)
    if fc.gradient_checkpointing:
        model.unet.enable_gradient_checkpointing()
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    if dist.enabled:
        for p in params:
            td.broadcast(p.data, src=0)
    opt = torch.optim.AdamW(params, lr=fc.lr, weight_decay=fc.weight_decay)
    gen = torch.Generator().manual_seed(seed + 17)

    # held-out windows and their fixed draws (the same before and after)
    held_windows = all_windows(held_eps, model.spec)
    pick_gen = np.random.default_rng(seed)
    if len(held_windows) > fc.eval_windows:
        held_windows = held_windows[np.sort(pick_gen.choice(len(held_windows), fc.eval_windows, replace=False))]
    held_draws = draws(model, len(held_windows), torch.Generator().manual_seed(seed + 29)) if len(held_windows) else {}
    model.eval()
    evaluate = bool(held_draws) and dist.is_main
    before = heldout_loss(model, held_eps, held_windows, held_draws, device, amp=amp) if evaluate else float("nan")

    step, history, resumed = 0, [], None
    resume_dir = Path(resume_dir)
    found = sorted(resume_dir.glob("ckpt_*.pt"))
    if found:
        st = torch.load(found[-1], weights_only=False)
        own = dict(model.named_parameters())
        for n, v in st["trainable"].items():
            own[n].data.copy_(v)
        opt.load_state_dict(st["opt"])
        gen.set_state(st["gen"])
        if st.get("scaler"):
            scaler.load_state_dict(st["scaler"])
        step, history, resumed = int(st["step"]), st["history"], int(st["step"])
        before = st.get("heldout_loss_before", before)
        if dist.is_main:
            print(f"[train_world_model] resuming Ctrl-World fine-tuning from step {step} ({found[-1].name})")
    model.train()
    t_start, first = time.perf_counter(), step

    def step_fn(step: int):
        picks = windows[torch.randint(len(windows), (B,), generator=gen).numpy()]
        d = draws(model, B, gen)
        mine = picks[rank * b:(rank + 1) * b]
        lat, pose = clip_batch(train_eps, model.spec, mine, device)
        with loop.autocast():
            per = model.denoising_loss(lat, pose, _slice(d, rank * b, (rank + 1) * b, device)).float()

        def report() -> dict:
            loss = per.detach().sum().cpu()
            if dist.enabled:
                td.all_reduce(loss, op=td.ReduceOp.SUM)
            return {"loss": float(loss) / B}

        return per.sum() / B, report

    def on_log(m: dict, step: int) -> None:
        history.append({"step": step, "name": "loss", "value": m["loss"]})
        if tracker is not None and dist.is_main:
            tracker.log({"train_world_model/loss": m["loss"]}, step=step)
        if video_dir is not None and dist.is_main and fc.video_every and step % fc.video_every == 0 and held_eps:
            model.eval()
            _, vids = nominal_frame_errors(model, held_eps[:1], fc.eval_frames, seed, real_videos=real_videos)
            model.train()
            if vids:
                p = Path(video_dir) / f"step_{step:06d}.mp4"
                write_video(p, *vids[0], fps=fps)
                if tracker is not None and tracker.run is not None:
                    import wandb

                    tracker.log({"train_world_model/nominal_imagination": wandb.Video(str(p), format="mp4")},
                                step=step)

    def save(step: int) -> None:
        if step < fc.steps and dist.is_main:
            trainable = {n: p.detach().cpu().clone() for n, p in zip(names, params)}
            tmp = resume_dir / f".ckpt_{step:06d}.tmp"
            resume_dir.mkdir(parents=True, exist_ok=True)
            torch.save({"step": step, "trainable": trainable, "opt": opt.state_dict(), "gen": gen.get_state(),
                        "scaler": scaler.state_dict(), "history": history, "heldout_loss_before": before}, tmp)
            os.replace(tmp, resume_dir / f"ckpt_{step:06d}.pt")
            for old in sorted(resume_dir.glob("ckpt_*.pt"))[:-1]:
                old.unlink(missing_ok=True)
        dist.barrier()

    # a constant learning rate (the release's); every step logged
    loop = Loop(opt, fc.steps, fc.lr, desc="fine-tune ctrl_world", step=step, schedule=None, params=params,
                dist=dist, clip=fc.grad_clip, scaler=scaler, amp=amp, device=device.type, log_every=1,
                on_log=on_log, checkpoint_every=fc.checkpoint_every, save=save, progress=progress)
    step = loop.run(step_fn)
    model.eval()
    after = heldout_loss(model, held_eps, held_windows, held_draws, device, amp=amp) if evaluate else float("nan")
    return {"history": history, "resumed_from": resumed, "steps": step, "steps_run": step - first,
            "train_s": round(time.perf_counter() - t_start, 2), "heldout_loss_before": before,
            "heldout_loss_after": after, "heldout_windows": int(len(held_windows)), "train_windows": int(len(windows)),
            "trainable_parameters": int(sum(p.numel() for p in params))}


def prepare(cfg, ctx) -> dict:
    """``stage=train_world_model world_model=ctrl_world``: check the SVD folder (``image_encoder/`` for a checkpoint that
    holds its weights, as the released one does), build Ctrl-World from the SVD and CLIP folders
    and load the checkpoint strictly (a bad path or a state dict that does not fit fails here,
    before any steering); take the pose normalisation (1st / 99th percentiles) from
    ``world_model.pose_stats``: DROID's (the released checkpoint's; always without fine-tuning)
    or the ingested dataset's; fine-tune on the dataset (``world_model.finetune``, unless
    ``steps=0``); write ``model.pt`` = ``{"format": "pipeline.ctrl_world/1", "spec", "checkpoint",
    "svd_model", "clip_model"}`` (the spec holds ``pose_stats`` and its percentiles, and
    ``history_index``; the checkpoint is where the weights are: the fine-tuned ``ctrl_world.pt``
    next to it, or the given checkpoint)."""
    import dataclasses
    import json
    import time
    from pathlib import Path

    import numpy as np
    import pandas as pd
    import torch

    from pipeline.config import CtrlWorldArchitecture
    from pipeline.data.cards import load_card
    from pipeline.data.views import read_poses
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.resources import local_or_hub
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import save_state
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import CHECKPOINT
    from pipeline.world_models.ctrl_world import CtrlWorld, CtrlWorldSpec, missing_svd_subfolders
    from pipeline.world_models.pose_stats import POSE_STATS
    from pipeline.world_models.train_tiny import split_episodes

    t0 = time.perf_counter()
    wm, fc, dist = cfg.world_model, cfg.world_model.finetune, ctx.dist
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())

    ckpt = local_or_hub(wm.checkpoint)
    if ckpt is not None and not Path(ckpt).is_file():
        raise UserError(f"world_model.checkpoint={wm.checkpoint} is not a file; give the path of checkpoint-10000.pt")
    svd = local_or_hub(wm.svd_model)
    missing = missing_svd_subfolders(svd, ckpt)
    if missing:
        need = ("the checkpoint's image_encoder.* weights load into it" if missing[0] == "image_encoder"
                else "Ctrl-World is built from it")
        raise UserError(f"world_model.svd_model={svd} has no {missing[0]}/ subfolder ({need}); copy "
                        f"stabilityai/stable-video-diffusion-img2vid's {missing[0]}/ into it (e.g. hf download "
                        f"stabilityai/stable-video-diffusion-img2vid --include '{missing[0]}/*' --local-dir {svd})")
    poses = read_poses(info["root"], list(card.action_keys))
    stats = POSE_STATS[wm.pose_stats](poses)
    if stats.dim != poses.shape[1]:
        raise UserError(f"world_model.pose_stats={wm.pose_stats} has {stats.dim} dimensions, data card "
                        f"'{card.name}' gives {poses.shape[1]}-dim poses; use world_model.pose_stats=dataset "
                        "(with fine-tuning)")
    lo, hi = np.asarray(stats.q01), np.asarray(stats.q99)
    clipped = float(((poses < lo) | (poses > hi)).mean()) if len(poses) else 0.0
    # the config's architecture (sizes, sampling, guidance, added-time ids), then the data's
    arch = {f.name for f in dataclasses.fields(CtrlWorldArchitecture)} - {"history_index", "pose_stats"}
    spec = CtrlWorldSpec(**{k: getattr(wm, k) for k in arch}, views=len(card.cameras),
                         frames=wm.window, history_index=tuple(int(i) for i in wm.history_index),
                         action_dim=stats.dim, task=card.task, pose_stats=stats.name,
                         action_low=list(stats.q01), action_high=list(stats.q99))
    try:
        model = CtrlWorld.from_pretrained(spec, svd, local_or_hub(wm.clip_model), ckpt)
    except ValueError as e:
        raise UserError(f"world_model=ctrl_world: {str(e).splitlines()[0][:400]}; use the checkpoint that matches "
                        "the SVD folder (or world_model.checkpoint=null to start from SVD)") from None
    except OSError as e:
        raise UserError(f"world_model=ctrl_world could not load its components ({str(e).splitlines()[0][:200]}); "
                        "give local folders for world_model.svd_model and world_model.clip_model") from None
    dev = device()
    metrics = {"world_model": "ctrl_world", "noise_shape": list(model.noise_shape()),
               "noise_dim": int(model.noise_dim(None)), "views": list(card.cameras.values()),
               "frames_per_window": spec.frames, "new_frames_per_window": model.window,
               "pose_stats": stats.name, "pose_stats_source": stats.source,
               "pose_percentiles": {"q01": spec.action_low, "q99": spec.action_high},
               "pose_values_clipped": round(clipped, 6), "history_index": list(spec.history_index),
               "parameters": int(sum(p.numel() for p in model.parameters())), **model.sources}
    pointer = model.checkpoint()
    if fc.steps > 0:
        episodes = pd.read_parquet(ctx.inputs["ingest"] / "episodes.parquet")
        model.to(dev)
        eps, cache = cached_latents(model, info["root"], card, episodes, fc.latent_cache, dist)
        train_i, held_i = split_episodes(len(eps), fc.holdout_fraction, cfg.seed) if len(eps) > 1 else ([0], [])
        train_eps, held_eps = [eps[i] for i in train_i], [eps[i] for i in held_i]
        eval_eps = held_eps[:fc.eval_episodes]
        real = recorded_videos(model, info["root"], card, episodes, [e.episode_index for e in eval_eps]) \
            if dist.is_main else {}
        before_err = nominal_frame_errors(model, eval_eps, fc.eval_frames, cfg.seed, real_videos=real)[0] \
            if dist.is_main else []
        tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"world_model": wm, "seed": cfg.seed}) \
            if dist.is_main else None
        video_dir = ctx.out / "videos"
        if dist.is_main:
            video_dir.mkdir(parents=True, exist_ok=True)
        try:
            info_ft = finetune(model, train_eps, held_eps, fc, cfg.seed, dist=dist, resume_dir=ctx.resume_dir,
                                 device=dev, tracker=tracker, video_dir=video_dir,
                                 fps=int(card.world_model_fps or card.fps), real_videos=real)
        except ValueError as e:
            raise UserError(f"world_model=ctrl_world fine-tuning: {e}") from None
        if not dist.is_main:
            return {}
        after_err, vids = nominal_frame_errors(model, eval_eps, fc.eval_frames, cfg.seed, real_videos=real)
        if vids:
            write_video(video_dir / "final.mp4", *vids[0], fps=int(card.world_model_fps or card.fps))
        torch.save(merged_state_dict(model), ctx.out / "ctrl_world.pt")
        pointer["checkpoint"] = "ctrl_world.pt"  # next to model.pt (wherever the run directory is)
        write_parquet(pd.DataFrame(info_ft.pop("history"), columns=["step", "name", "value"]),
                      ctx.out / "train_log.parquet")
        metrics.update({**info_ft, "mode": fc.mode, "batch_size": int(fc.batch_size), "lr": float(fc.lr),
                        "processes": int(dist.world_size), "latent_cache": cache,
                        "train_episodes": len(train_eps), "heldout_episodes": len(held_eps),
                        "nominal_frame_mse_before": before_err, "nominal_frame_mse_after": after_err})
        tracker.summary({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
        tracker.finish()
    elif not dist.is_main:
        return {}
    save_state(ctx.out / CHECKPOINT, pointer)
    metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
    atomic_write_json(ctx.out / "metrics.json", metrics)
    if fc.steps > 0:
        print(f"[train_world_model] Ctrl-World fine-tuned {metrics['steps']} steps ({fc.mode}, batch {fc.batch_size} "
              f"over {dist.world_size} process(es)): held-out denoising loss {metrics['heldout_loss_before']:.4f} -> "
              f"{metrics['heldout_loss_after']:.4f}; latents {'reused' if cache['reused'] else 'cached'} at {cache['path']}")
    else:
        print(f"[train_world_model] world_model=ctrl_world: loaded {ckpt or 'SVD weights (no checkpoint)'}; "
              f"noise per window {tuple(model.noise_shape())} (D = {metrics['noise_dim']:,}); not fine-tuned "
              "(world_model.finetune.steps=0)")
    print(f"[train_world_model] poses normalised by {stats.name}'s 1st/99th percentiles ({stats.source}); "
          f"{clipped:.1%} of the dataset's pose values fall outside them (clipped to [-1, 1])")
    return {"world_model": "ctrl_world", "noise_dim": metrics["noise_dim"],
            **({"heldout_loss_after": metrics["heldout_loss_after"]} if fc.steps > 0 else {})}
