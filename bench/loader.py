"""Benchmark ``loader_vs_step``: LeRobot loading per batch against the model step in fine-tuning.

    python bench/loader.py [--quick]

Writes a LeRobot dataset with the simulator (``stage=simulate``/``ingest``, smoke world-model
data, 40 demonstrations), builds the fine-tuning trainee the way ``stage=finetune`` does
(``policy=flow_matching``: the demonstrations read through lerobot), then times in one run,
alternated: the loader's work for a global batch (the raw LeRobot-layout batch of the
sampled rows and the policy's preprocessor) and whole training steps of ``train()`` (which
include that work). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def measure(quick: bool = False, device: str = "cpu") -> dict:
    from pipeline.config import FlowMatchingPolicyConfig, WeightingConfig
    from pipeline.data.cards import load_card
    from pipeline.distributed import Dist
    from pipeline.policies import trainees
    from pipeline.training.finetune import train
    from pipeline.weighting.sampler import WeightedFrameSampler

    root = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", "PYTHONPATH": str(REPO)}
    try:
        r = subprocess.run([sys.executable, "-m", "pipeline", "run", "stage=ingest", "profile=smoke",
                            f"run_dir={root}", "simulate.demos_robust=20", "simulate.demos_risky=20"],
                           cwd=REPO, env=env, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(r.stderr[-2000:])
        info = json.loads((root / "ingest" / "dataset.json").read_text())
        card = load_card("naughty_dubins")
        pc = FlowMatchingPolicyConfig(name="flow_matching")  # the stage's defaults (batch 64)
        dev = torch.device(device)
        t = time.perf_counter()
        trainee, index = trainees.tiny_flow(pc, card, info["root"], 0, str(dev))
        load_s = time.perf_counter() - t
        weight = np.where(np.arange(len(index)) % 3 == 0, 0.1, 1.0)
        steps = 20 if quick else 60
        blocks = 3 if quick else 6
        sampler = WeightedFrameSampler(weight, pc.batch_size, seed=0)

        def loader():
            for s in range(steps):
                batch = trainee.pre(trainee.make_batch(sampler.batch(s).numpy()))
                if dev.type == "cuda":
                    batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}

        def step():
            run = FlowMatchingPolicyConfig(name="flow_matching", steps=steps, batch_size=pc.batch_size)
            train(trainee, weight, run, WeightingConfig(name="robust"), seed=0, ckpt_root=None, dist=Dist(),
                  device=dev, progress=False)

        times = {"loader": [], "step": []}
        for b in range(blocks + 1):
            for name, fn in (("loader", loader), ("step", step)) if b % 2 == 0 else (("step", step), ("loader", loader)):
                t = time.perf_counter()
                fn()
                if b:  # the first block warms up
                    times[name].append((time.perf_counter() - t) / steps)
        lo, st = statistics.median(times["loader"]), statistics.median(times["step"])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    ratio = lo / st
    return {"name": "loader_vs_step", "ratio": round(ratio, 3), "target": 0.5, "ok": ratio < 0.5,
            "loader_ms_per_batch": round(lo * 1000, 3), "step_ms": round(st * 1000, 3),
            "load_dataset_s": round(load_s, 2), "frames": int(len(index)), "batch": int(pc.batch_size),
            "loader": "in memory (read once through lerobot at the start; batches are gathered in the training process)",
            "quantity": "loader time per global batch / whole training step (which includes it)"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    print(json.dumps(measure(args.quick, args.device)))


if __name__ == "__main__":
    main()
