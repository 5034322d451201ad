"""Helpers shared by the benchmarks: interleaved timing, peak memory, the embedded models."""

from __future__ import annotations

import ctypes
import gc
import math
import statistics
import time
from collections.abc import Callable

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, device=torch.device("cpu"),
                warmup: int = 1) -> dict[str, float]:
    """Median seconds of each function, the functions run in turn (order reversed every other
    round) so that the machine's noise hits them alike."""
    for _ in range(warmup):
        for f in fns.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(repeats):
        order = list(fns) if r % 2 == 0 else list(reversed(fns))
        for k in order:
            sync(device)
            t = time.perf_counter()
            fns[k]()
            sync(device)
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def peak_memory_mb(fn: Callable[[], object], device=torch.device("cpu")) -> float:
    """Peak memory ``fn`` adds, in MB: on a GPU torch's peak allocation above what was allocated
    before; on the CPU the process's peak resident size (Linux VmHWM, reset through
    /proc/self/clear_refs) above its resident size before (freed heap trimmed first)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - before) / 2**20
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_kb("VmRSS")
    fn()
    return max(0.0, (_status_kb("VmHWM") - before) / 1024)


def fit_exponent(xs, ys) -> float:
    """Slope of log(y) against log(x) (least squares)."""
    import numpy as np

    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def embedded_models(device, run_dir: str | None = None):
    """The embedded world model and critic: those of a trained run, else freshly built ones of
    the default sizes (the cost does not depend on the weights). Frozen, eval mode."""
    if run_dir:
        from pipeline.critics import load_critic
        from pipeline.world_models import load_world_model

        model = load_world_model(f"{run_dir}/train_world_model")
        critic = load_critic(f"{run_dir}/train_critic")
    else:
        from pipeline.critics.safety_margin import MarginSpec, SafetyMarginCritic
        from pipeline.world_models.tiny import TinyLatentDiffusion, TinySpec

        torch.manual_seed(0)
        model, critic = TinyLatentDiffusion(TinySpec(mean_head=False, spread_correction=False)), SafetyMarginCritic(MarginSpec())
    for m in (model, critic):
        m.to(device).eval()
        for p in m.parameters():
            p.requires_grad_(False)
    return model, critic


def episode_batch(model, B: int, T: int, device, seed: int = 0):
    """``B`` episodes of ``T`` random actions from random first frames (a steering Batch)."""
    from pipeline.steering.steerer import Batch

    g = torch.Generator().manual_seed(seed)
    S = model.spec.image_size
    with torch.no_grad():
        first = model.encode_frames(torch.rand(B, 3, S, S, generator=g).to(device))[:, None]
    acts = (torch.rand(B, T, model.spec.action_dim, generator=g) * 2 - 1).to(device)
    return Batch(first, acts, torch.full((B,), T, device=device), list(range(B)))


def sub_batch(batch, i: int):
    from pipeline.steering.steerer import Batch

    return Batch(batch.first_latents[i:i + 1], batch.actions[i:i + 1], batch.lengths[i:i + 1], [batch.seeds[i]])


def ceil_div(a: int, b: int) -> int:
    return math.ceil(a / b)


def run_dir_parser(pairs: int, samples: int, description: str | None = None):
    """The arguments every run-directory diagnostic takes: ``--run-dir``, ``--pairs``,
    ``--samples``, ``--seed`` and ``--json`` (where the result goes)."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--pairs", type=int, default=pairs)
    ap.add_argument("--samples", type=int, default=samples)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the result here")
    ap.add_argument("--model-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="set a field of the loaded world model's spec, e.g. reproject_context=true (repeatable)")
    return ap


def apply_model_set(model, assignments: list[str]) -> None:
    """``--model-set FIELD=VALUE``: change a sampling-time field of a loaded model's spec."""
    for item in assignments:
        key, sep, raw = item.partition("=")
        if not sep or not hasattr(model.spec, key):
            raise SystemExit(f"--model-set {item!r}: expected FIELD=VALUE with FIELD one of the spec's fields")
        cur = getattr(model.spec, key)
        if isinstance(cur, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--model-set {item!r}: {key} takes true or false")
            val = raw.lower() in ("true", "1")
        else:
            val = type(cur)(raw)
        setattr(model.spec, key, val)


def detection_run(args):
    """A trained run's detection inputs for the diagnostics: ``(R, model, frames, gt)``: the
    run directory, its world model (``--model-set`` applied), the ``detection_eval`` frames at the
    model's size and their ground truth (sorted by episode)."""
    from pathlib import Path

    import pandas as pd

    from pipeline.data.frames import load_frames
    from pipeline.world_models import load_world_model

    torch.manual_seed(args.seed)
    R = Path(args.run_dir)
    model = load_world_model(R / "train_world_model")
    apply_model_set(model, args.model_set)
    frames = load_frames(R / "simulate" / "detection_eval", size=model.spec.image_size)
    gt = pd.read_parquet(R / "simulate" / "ground_truth" / "detection.parquet").sort_values("episode_index")
    return R, model, frames, gt


def run_sim(R):
    """The run's ``sim`` config, as its ``simulate`` stage recorded it (its renderer reads the
    imagined frames; its constants are the true dynamics)."""
    from pipeline.config import SimConfig
    from pipeline.rundir import RunDir

    manifest = RunDir(R).manifest("simulate")
    if manifest is None:
        raise SystemExit(f"{R} has no finished simulate stage: run `pipeline run stage=train_critic run_dir={R}` first")
    return SimConfig(**manifest["config"]["sim"])


def trained_run(run_dir, seed=None):
    """A trained run's world-model inputs for the diagnostics, as its ``train_world_model`` stage
    had them: a namespace of ``R`` (the run directory), ``cfg`` (the stage's config), ``wm`` (its
    ``world_model`` section), ``seed`` (``seed``, or the run's), ``model`` (eval mode; the global
    generator seeded with ``seed`` first), ``sim`` (:func:`run_sim`), ``frames`` (``wm_train`` at the
    model's size) and the stage's ``train`` / ``held`` episode split."""
    import json
    from pathlib import Path
    from types import SimpleNamespace

    from pipeline.data.frames import load_frames
    from pipeline.world_models import load_world_model
    from pipeline.world_models.train_tiny import split_episodes

    R = Path(run_dir)
    cfg = json.loads((R / "train_world_model" / "manifest.json").read_text())["config"]
    wm = cfg["world_model"]
    seed = cfg["seed"] if seed is None else seed
    torch.manual_seed(seed)
    model = load_world_model(R / "train_world_model").eval()
    sim = run_sim(R)
    frames = load_frames(R / "simulate" / "wm_train", size=model.spec.image_size)
    train, held = split_episodes(frames.num_episodes, wm["train"]["holdout_fraction"], seed)
    return SimpleNamespace(R=R, cfg=cfg, wm=wm, seed=seed, model=model, sim=sim, frames=frames, train=train, held=held)


def clearance_of_states(states, p):
    """``(N, T, 3)`` simulated states -> ``(N,)`` closest approach to the disc's edge (m) over the
    steps before the car first leaves the arena (the label's horizon; inf for a path that starts
    outside it); negative: it enters."""
    import numpy as np

    from pipeline.sim.dubins import out_of_bounds

    d = np.linalg.norm(states[..., :2], axis=-1) - p.disc_radius
    left = np.cumsum(out_of_bounds(states, p), axis=1) > 0
    return np.where(left, np.inf, d).min(axis=1)


def bootstrap_mean_ci(values, boot: int = 2000, seed: int = 0, rng=None) -> tuple[float, float]:
    """95% bootstrap interval of the mean of ``values`` (resampled with replacement ``boot``
    times, from its own generator seeded with ``seed``, or from ``rng`` where given): how much a
    bin's share depends on which pairs it holds."""
    import numpy as np

    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed) if rng is None else rng
    means = v[rng.integers(0, len(v), size=(boot, len(v)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def write_json(path, obj) -> None:
    """``--json``: write ``obj`` there (nothing when ``path`` is None)."""
    import json

    if path is not None:
        path.write_text(json.dumps(obj, indent=2) + "\n")
        print(f"wrote {path}")


def strip_png(path, imagined: torch.Tensor, simulated: torch.Tensor, last: int = 12) -> None:
    """Two rows of frames ``(T, 3, s, s)`` in [0, 1] (the last ``last``), imagined above simulated,
    upscaled 4x."""
    from PIL import Image

    rows = [torch.cat(list(v[-last:].clamp(0, 1)), dim=2) for v in (imagined, simulated)]
    img = (torch.cat(rows, dim=1) * 255).round().byte().permute(1, 2, 0).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).resize((img.shape[1] * 4, img.shape[0] * 4), Image.NEAREST).save(path)


def steer_truth_parser(description: str):
    """The arguments of the diagnostics that read a steered run's episodes table beside the
    simulator's ground truth of its demos: ``--steer``, ``--ground-truth`` and ``--json``."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--steer", type=Path, required=True, help="steer/episodes.parquet")
    ap.add_argument("--ground-truth", type=Path, required=True, help="simulate/ground_truth/demos.parquet")
    ap.add_argument("--json", type=Path, default=None)
    return ap


def with_ground_truth(steer, truth):
    """``steer/episodes.parquet`` rows joined with their demos' ground truth on ``episode_index``;
    a steered episode without one is an error (the ground truth of another dataset)."""
    d = steer.merge(truth, on="episode_index", how="inner")
    if len(d) != len(steer):
        raise ValueError(f"{len(steer) - len(d)} steered episodes have no ground truth: "
                         "pass the ground truth of the dataset that was steered")
    return d


def finish(res: dict, steer_path, json_path, indent: int = 1) -> dict:
    """Print a diagnostic's result (with the episodes table it read) and write it to ``--json``."""
    import json

    res["steer"] = str(steer_path)
    print(json.dumps(res, indent=indent))
    write_json(json_path, res)
    return res
