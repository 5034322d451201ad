"""Benchmark ``loader_vs_step``: LeRobot loading per batch against the model step in fine-tuning.

    python bench/loader.py [--quick]

Writes a LeRobot dataset with the simulator (``stage=simulate``/``ingest``, smoke world-model
data, 40 demonstrations), builds the fine-tuning trainee the way ``stage=finetune`` does
(``policy=flow_matching``) with each loader (``policy.loader=memory``; ``policy.loader=lerobot``
in the training process and with the default ``policy.num_workers``), and runs the real
training loop ``train()`` with each, alternated in one process. ``train()`` reports the time
it waited for raw batches; the ratio is that wait per batch over the rest of the step.
Prints one JSON line.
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
        dev = torch.device(device)
        steps = 20 if quick else 60
        blocks = 2 if quick else 4
        default_workers = FlowMatchingPolicyConfig(name="flow_matching").num_workers
        kinds = {"memory": dict(loader="memory"), "lerobot_in_process": dict(loader="lerobot", num_workers=0),
                 "lerobot": dict(loader="lerobot", num_workers=default_workers)}
        built, load_s = {}, {}
        for name, kw in kinds.items():
            pc = FlowMatchingPolicyConfig(name="flow_matching", steps=steps, **kw)  # the stage's defaults (batch 64)
            t = time.perf_counter()
            trainee, index = trainees.tiny_flow(pc, card, info["root"], 0, str(dev))
            load_s[name] = time.perf_counter() - t
            built[name] = (pc, trainee)
        weight = np.where(np.arange(len(index)) % 3 == 0, 0.1, 1.0)
        res: dict[str, dict[str, list[float]]] = {k: {"wait": [], "step": []} for k in kinds}
        for b in range(blocks + 1):
            for name in (list(kinds) if b % 2 == 0 else list(reversed(kinds))):
                pc, trainee = built[name]
                out = train(trainee, weight, pc, WeightingConfig(name="robust"), seed=0, ckpt_root=None, dist=Dist(),
                            device=dev, progress=False)
                if b:  # the first block warms up
                    res[name]["wait"].append(out["loader_s"] / steps)
                    res[name]["step"].append((out["train_s"] - out["loader_s"]) / steps)
        med = {k: {q: statistics.median(v) for q, v in r.items()} for k, r in res.items()}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    ratio = {k: m["wait"] / m["step"] for k, m in med.items()}
    return {"name": "loader_vs_step", "ratio": round(ratio["lerobot"], 3), "target": 0.5, "ok": ratio["lerobot"] < 0.5,
            "loader": f"policy.loader=lerobot, {default_workers} workers (the default)",
            "ratios": {k: round(v, 3) for k, v in ratio.items()},
            "wait_ms_per_batch": {k: round(m["wait"] * 1000, 3) for k, m in med.items()},
            "step_ms_without_wait": {k: round(m["step"] * 1000, 3) for k, m in med.items()},
            "build_s": {k: round(v, 2) for k, v in load_s.items()}, "frames": int(len(index)), "batch": 64,
            "steps": steps, "quantity": "time the training loop waits for a batch / the rest of its step"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    print(json.dumps(measure(args.quick, args.device)))


if __name__ == "__main__":
    main()
