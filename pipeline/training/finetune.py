"""The weighted fine-tuning loop, shared by every policy (``stage=finetune``).

A :class:`Trainee` is what the loop needs from a policy family: the LeRobot policy, its
pre/post-processors, the raw batch of a set of frame rows, and its per-sample loss. The
loop owns everything the weights touch:

- **sampling**: global batch ``s`` is positions ``[s B, (s + 1) B)`` of one seeded weighted
  stream (:class:`pipeline.weighting.sampler.WeightedFrameSampler`); with N processes rank
  ``r`` takes its ``r``-th share of ``B / N``, so the processes together see exactly the
  one-process batches;
- **loss**: per-sample loss times weight, over the global batch's weight sum (or ``B``),
  so the gradients of the ranks add up (one all-reduce, SUM) to the one-process gradient;
  the flow noise and times of the tiny policy are drawn for the whole global batch, so a
  2-process run reproduces a 1-process run up to float summation order;
- **checkpoints** every ``policy.checkpoint_every`` steps in LeRobot's layout,
  ``checkpoints/<step:06d>/pretrained_model/`` (config.json, model.safetensors, processors)
  and ``training_state/`` (optimiser, sampler position, RNG, training_step.json), written
  to a temporary name and renamed, so a kill never leaves a checkpoint that looks whole.
  Only rank 0 logs and saves.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

STATE_FILE = "state.pt"


@dataclass
class Trainee:
    policy: Any  # a lerobot PreTrainedPolicy
    pre: Any
    post: Any
    make_batch: Callable[[np.ndarray], dict]  # raw (unprocessed) batch of frame rows
    noise_shape: tuple[int, int] | None = None  # (chunk, action_dim) when the loop draws the flow noise
    extra: dict = field(default_factory=dict)  # files written next to every saved policy
    rows: Any = None  # a pipeline.training.loader.LeRobotRows: batches read by DataLoader workers instead
    workers: int = 0  # of make_batch (policy.loader=lerobot, policy.num_workers)

    def per_sample_loss(self, batch: dict, noise, tau) -> torch.Tensor:
        if self.noise_shape is not None:
            per, _ = self.policy(batch, reduction="none", noise=noise, time=tau)
        else:
            per, _ = self.policy.forward(batch, reduction="none")
        return per

    def save(self, folder: Path) -> None:
        self.policy.save_pretrained(folder)
        self.pre.save_pretrained(folder)
        self.post.save_pretrained(folder)
        for name, obj in self.extra.items():
            (folder / name).write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


# --- checkpoints ------------------------------------------------------------------------------
def checkpoints(root: Path) -> list[Path]:
    """The complete checkpoints under ``root``, oldest first."""
    if not root.is_dir():
        return []
    done = [p for p in root.iterdir() if p.is_dir() and p.name.isdigit()
            and (p / "training_state" / "training_step.json").is_file()]
    return sorted(done, key=lambda p: int(p.name))


def resume_source(ctx, ckpt_root: Path) -> Path | None:
    """``stage=finetune resume=true``: the checkpoints of the finished run, hard-linked into this
    attempt's checkpoint folder ``ckpt_root`` (rank 0); the folder of the last one (None when
    this attempt was interrupted: its own checkpoints come first)."""
    from pipeline.errors import UserError

    if checkpoints(ckpt_root):
        return None
    done = ctx.run_dir.stage_dir("finetune") / "checkpoints"
    found = checkpoints(done)
    if not found:
        raise UserError(f"resume=true but {done} holds no checkpoint; run stage=finetune without resume=true first")
    if ctx.dist.is_main:
        shutil.rmtree(ckpt_root, ignore_errors=True)
        shutil.copytree(done, ckpt_root, symlinks=True, copy_function=os.link)
    ctx.dist.barrier()
    return found[-1]


def save_checkpoint(root: Path, step: int, trainee: Trainee, state: dict, keep: int | None) -> Path:
    import io

    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{step:06d}"
    tmp = root / f".{step:06d}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    trainee.save(tmp / "pretrained_model")
    ts = tmp / "training_state"
    ts.mkdir(parents=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    (ts / STATE_FILE).write_bytes(buf.getvalue())
    (ts / "training_step.json").write_text(json.dumps({"step": step}) + "\n")  # written last: the mark of a whole one
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link = root / "last"
    tmp_link = root / f".last.tmp-{os.getpid()}"
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(final.name)
    os.replace(tmp_link, link)
    if keep is not None:
        for old in checkpoints(root)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(folder: Path, trainee: Trainee) -> dict:
    """Load a checkpoint's weights into ``trainee.policy``; its training state (``ValueError``
    with the reason when it does not fit the policy)."""
    from safetensors.torch import load_model

    try:
        missing, unexpected = load_model(trainee.policy, folder / "pretrained_model" / "model.safetensors",
                                         strict=False)
    except RuntimeError as e:  # shape mismatch
        raise ValueError(f"the checkpoint {folder} does not fit this policy ({str(e).splitlines()[0][:160]})") from None
    if missing or unexpected:
        raise ValueError(f"the checkpoint {folder} does not fit this policy (missing {sorted(missing)[:3]}, "
                         f"unexpected {sorted(unexpected)[:3]})")
    return torch.load(folder / "training_state" / STATE_FILE, map_location="cpu", weights_only=False)


# --- the loop ---------------------------------------------------------------------------------
def chunk_rows(frames, H: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, pad)``, both ``(N, H)``: frame i's action chunk is rows i .. i+H-1 of its
    episode, the rows past the episode's end repeat its last action and are marked as padding."""
    N = len(frames.index)
    ends = np.zeros(N, dtype=np.int64)
    for e in range(frames.num_episodes):
        sl = frames.episode(e)
        ends[sl] = sl.stop
    rows = np.arange(N)[:, None] + np.arange(H)[None]
    pad = rows >= ends[:, None]
    return np.minimum(rows, ends[:, None] - 1), pad


def check_per_sample_loss(per, n: int, name: str) -> None:
    """``UserError`` unless ``per`` is one loss per sample, shape ``(n,)``: a ``(n, chunk,
    action)`` loss would otherwise broadcast against the ``(n,)`` weights without an error."""
    shape = tuple(getattr(per, "shape", ()))
    if shape != (n,):
        from pipeline.errors import UserError

        raise UserError(f"policy={name}: forward(batch, reduction='none') returned a loss of shape {shape} for "
                        f"{n} samples; the loss weights need one loss per sample, shape ({n},)")


@contextlib.contextmanager
def flush_denormals(device: torch.device):
    """On the CPU, treat denormal floats as 0 while training: the small updates of
    down-weighted samples otherwise produce denormals, and CPU arithmetic on them is slow
    (bench/finetune_step.py: weighted / uniform step time 1.07 without, 1.00 with)."""
    on = device.type == "cpu" and torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if on:
            torch.set_flush_denormal(False)


def train(trainee: Trainee, weight: np.ndarray, pc, wcfg, seed: int, *, ckpt_root: Path | None, dist, tracker=None,
          device: torch.device, resume_from: Path | None = None, desc: str = "finetune",
          progress: bool = True) -> dict:
    """Fine-tune ``trainee.policy`` for ``pc.steps`` steps; ``{"history", "resumed_from"}``.

    ``weight`` is one weight per frame row. Resumes from the latest checkpoint under
    ``ckpt_root`` (or ``resume_from`` when given); ``ckpt_root=None``: no checkpoints,
    ``tracker=None``: no wandb logging (benchmarks, tests).
    """
    from pipeline.training.loop import Loop
    from pipeline.weighting.sampler import WeightedFrameSampler

    td = None
    if dist.enabled:
        import torch.distributed as td

    world, rank = dist.world_size, dist.rank
    B = int(pc.batch_size)
    b = dist.local_batch(B, "policy.batch_size")
    if b < pc.grad_accumulation:
        raise ValueError(f"policy.grad_accumulation={pc.grad_accumulation} is more than each process's "
                         f"{b} samples; lower it or raise policy.batch_size")
    policy = trainee.policy.to(device)
    params = [p for p in policy.parameters() if p.requires_grad]
    if dist.enabled:  # every rank starts from rank 0's weights
        for p in policy.parameters():
            td.broadcast(p.data, src=0)
    opt = torch.optim.Adam(params, lr=pc.lr)
    probs = weight if wcfg.sampling else np.ones(len(weight))
    # the one weighted stream, whole global batches; each rank slices its share below
    glob = WeightedFrameSampler(probs, B, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    step, history, resumed = 0, [], None
    found = checkpoints(ckpt_root) if ckpt_root is not None else []
    src = found[-1] if found else resume_from
    if src is not None:
        st = load_checkpoint(src, trainee)
        opt.load_state_dict(st["opt"])
        glob.batches_done = int(st["step"])
        gen.set_state(st["gen"])
        torch.set_rng_state(st["torch_rng"][rank % len(st["torch_rng"])])
        step, history, resumed = int(st["step"]), st["history"], int(st["step"])
        if dist.is_main:
            print(f"[finetune] resuming from step {step} ({src})")
    else:
        torch.manual_seed(seed * 1009 + rank)  # the VLA's own flow noise: a stream per rank
    robust_w = float(wcfg.robust_weight)
    w_t = torch.from_numpy(np.asarray(weight, dtype=np.float64)).float()
    amp = pc.precision == "bf16"
    parts = np.array_split(np.arange(b), pc.grad_accumulation)
    batches = None
    if trainee.rows is not None:  # the same rows, read ahead by worker processes
        from pipeline.training.loader import prefetch

        lists = (glob.batch(s)[rank * b:(rank + 1) * b].numpy()[part] for s in range(step, pc.steps) for part in parts)
        batches = prefetch(trainee.rows, lists, (pc.steps - step) * len(parts), trainee.workers)
    loader_s, t_start, first_step = 0.0, time.perf_counter(), step

    def step_fn(step: int):
        nonlocal loader_s
        gidx = glob.batch(step)
        idx = gidx[rank * b:(rank + 1) * b].numpy()
        glob.batches_done = step + 1
        wg = w_t[gidx]
        lw_g = wg if wcfg.loss else torch.ones_like(wg)
        denom = lw_g.sum().clamp_min(1e-12) if pc.loss_normalization == "weight_sum" else float(B)
        lw = lw_g[rank * b:(rank + 1) * b]
        noise = tau = None
        if trainee.noise_shape is not None:  # the global batch's noise, this rank's share
            noise = torch.randn((B, *trainee.noise_shape), generator=gen)[rank * b:(rank + 1) * b]
            tau = torch.rand(B, generator=gen)[rank * b:(rank + 1) * b]
        sums = torch.zeros(2)  # sum of l_i, sum of w_i l_i / denom over this rank's samples
        for part in parts:  # gradient accumulation: one backward per micro-batch
            t_load = time.perf_counter()
            raw = next(batches) if batches is not None else trainee.make_batch(idx[part])
            loader_s += time.perf_counter() - t_load
            batch = trainee.pre(raw)
            with loop.autocast():
                per = trainee.per_sample_loss(batch, None if noise is None else noise[part].to(device),
                                              None if tau is None else tau[part].to(device))
            check_per_sample_loss(per, len(part), pc.name)
            per = per.float()
            part_loss = (per * lw[part].to(device)).sum() / denom
            loop.backward(part_loss)
            sums += torch.stack([per.detach().sum().cpu(), part_loss.detach().cpu()])

        def report() -> dict:
            if dist.enabled:
                td.all_reduce(sums, op=td.ReduceOp.SUM)
            ess = float(wg.sum() ** 2 / (wg**2).sum().clamp_min(1e-12)) / B
            return {"loss": float(sums[0]) / B, "weighted_loss": float(sums[1]), "mean_weight": float(wg.mean()),
                    "effective_sample_size": ess, "risky_fraction": float((wg < robust_w).float().mean()),
                    "lr": opt.param_groups[0]["lr"]}

        return None, report

    def on_log(m: dict, step: int) -> None:
        history.extend({"step": step, "name": k, "value": v} for k, v in m.items())
        if dist.is_main and tracker is not None:
            tracker.log({f"finetune/{k}": v for k, v in m.items()}, step=step)

    def save(step: int) -> None:
        rngs = [torch.get_rng_state()]
        if dist.enabled:
            rngs = [None] * world
            td.all_gather_object(rngs, torch.get_rng_state())
        if dist.is_main:
            policy.eval()
            save_checkpoint(ckpt_root, step, trainee,
                            {"step": step, "opt": opt.state_dict(), "sampler": glob.state_dict(),
                             "gen": gen.get_state(), "torch_rng": rngs, "history": history}, pc.keep_checkpoints)
            policy.train()
        dist.barrier()

    loop = Loop(opt, pc.steps, pc.lr, desc=desc, step=step, params=params, dist=dist, clip=1.0,
                amp=torch.bfloat16 if amp else None, device=device.type, nan_guard=True, log_every=25,
                on_log=on_log, checkpoint_every=pc.checkpoint_every, save=save if ckpt_root is not None else None,
                save_last=True, progress=progress, postfix=lambda m: {"loss": m["loss"]})
    policy.train()
    with flush_denormals(device):
        step = loop.run(step_fn)
    policy.eval()
    # loader_s: time the loop waited for raw batches (reading, or workers not keeping up)
    return {"history": history, "resumed_from": resumed, "steps": step, "loader_s": loader_s,
            "train_s": time.perf_counter() - t_start, "steps_run": step - first_step}


def fit(cfg, ctx) -> dict:
    """``stage=finetune`` with ``policy.trainer=pipeline``: build the trainee of ``policy=<name>``,
    run :func:`train` with the labels' weights (several processes, checkpoints, resume) and
    write ``policy/``, ``checkpoints/``, ``train_log.parquet`` and ``metrics.json`` into ``ctx.out``."""
    import pandas as pd

    from pipeline.data.cards import load_card
    from pipeline.distributed import device as compute_device
    from pipeline.errors import UserError
    from pipeline.policies import POLICIES
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.tracking import Tracker
    from pipeline.weighting import load_weights

    t0 = time.perf_counter()
    pc, w, dist = cfg.policy, cfg.weighting, ctx.dist
    seed = cfg.seed if pc.seed is None else int(pc.seed)
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())
    dev = compute_device()
    try:
        table = load_weights(ctx.inputs["label"])
    except ValueError as e:
        raise UserError(f"{e}; rerun stage=label with force=true") from None
    build = POLICIES.get(pc.name).load("trainee")
    try:
        trainee, index = build(pc, card, info["root"], seed, str(dev))
    except (ValueError, OSError) as e:
        raise UserError(f"policy={pc.name}: {str(e).splitlines()[0]}") from None
    by_index = dict(zip(table["index"].astype(np.int64), table["weight"].astype(np.float64)))
    missing = [int(i) for i in index if int(i) not in by_index]
    if missing:
        raise UserError(f"label/weights.parquet has no weight for frames {missing[:5]}; rerun stage=label force=true")
    weight = np.array([by_index[int(i)] for i in index])

    ckpt_root = ctx.resume_dir / "checkpoints"
    resume_from = resume_source(ctx, ckpt_root) if cfg.resume else None
    tags = [f"weighting={w.name}", f"loss_weights={'on' if w.loss else 'off'}",
            f"sampling_weights={'on' if w.sampling else 'off'}"]
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name,
                      {"policy": pc, "weighting": w, "seed": seed, "processes": dist.world_size},
                      tags=tags) if dist.is_main else None  # only rank 0 logs
    try:
        out = train(trainee, weight, pc, w, seed, ckpt_root=ckpt_root, dist=dist, tracker=tracker, device=dev,
                    resume_from=resume_from, desc=f"finetune {pc.name} ({w.name})")
    except (ValueError, FloatingPointError) as e:
        raise UserError(str(e).splitlines()[0]) from None
    if not dist.is_main:
        return {}
    trainee.save(ctx.out / "policy")
    if ckpt_root.is_dir():  # hard links: the resume folder goes when the stage is committed
        shutil.copytree(ckpt_root, ctx.out / "checkpoints", symlinks=True, copy_function=os.link,
                        ignore=shutil.ignore_patterns(".*"))
    log = pd.DataFrame(out["history"], columns=["step", "name", "value"])
    write_parquet(log, ctx.out / "train_log.parquet")
    last = log.groupby("name")["value"].last().to_dict() if len(log) else {}
    metrics = {"policy": pc.name, "steps": int(pc.steps), "seed": seed, "resumed_from": out["resumed_from"],
               "weighting": w.name, "loss_weighted": bool(w.loss), "sampling_weighted": bool(w.sampling),
               "loss_normalization": pc.loss_normalization, "batch_size": int(pc.batch_size),
               "processes": dist.world_size, "grad_accumulation": int(pc.grad_accumulation),
               "precision": pc.precision, "device": str(dev), "frames": len(weight), "final": last,
               "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    tracker.summary({f"final/{k}": v for k, v in last.items()})
    tracker.finish()
    print(f"[finetune] {pc.name}: {pc.steps} steps on {dist.world_size} process(es) ({w.name}: loss weights "
          f"{'on' if w.loss else 'off'}, sampling weights {'on' if w.sampling else 'off'}), "
          f"final loss {last.get('loss', float('nan')):.4f}")
    return {"steps": int(pc.steps), "final_loss": last.get("loss"), "wall_time_s": metrics["wall_time_s"]}
