"""Benchmark: step time of weighted vs uniform fine-tuning of the same tiny_flow policy.

    python bench/finetune_step.py [--steps 200] [--batch 64]

One process, the two variants interleaved in blocks of 10 steps so that machine noise
hits both alike; prints the median step times and their ratio (target <= 1.03). Weighted:
the weighted frame sampler + per-sample loss times weight normalised by the weight sum;
uniform: the same sampler with equal weights and the plain mean loss.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--frames", type=int, default=4000)
    args = ap.parse_args()

    from lerobot.configs.types import FeatureType, PolicyFeature

    from pipeline.policies import TinyFlowConfig, TinyFlowPolicy
    from pipeline.weighting.sampler import WeightedFrameSampler

    N, H = args.frames, 16
    g = torch.Generator().manual_seed(0)
    images = torch.rand(N, 3, 32, 32, generator=g)
    state = torch.randn(N, 3, generator=g)
    action = torch.randn(N, H, 1, generator=g)
    weights = np.where(np.arange(N) % 2 == 0, 1.0, 0.1)
    cfg = TinyFlowConfig(input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                         "observation.state": PolicyFeature(FeatureType.STATE, (3,))},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))}, device="cpu")
    torch.manual_seed(0)
    policy = TinyFlowPolicy(cfg)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    samplers = {"uniform": WeightedFrameSampler(np.ones(N), args.batch, seed=0),
                "weighted": WeightedFrameSampler(weights, args.batch, seed=0)}
    times: dict[str, list[float]] = {"uniform": [], "weighted": []}
    step = {"uniform": 0, "weighted": 0}

    def one(kind: str) -> None:
        t = time.perf_counter()
        idx = samplers[kind].batch(step[kind]).numpy()
        step[kind] += 1
        batch = {"observation.image": images[idx], "observation.state": state[idx], "action": action[idx]}
        per, _ = policy(batch, reduction="none")
        if kind == "weighted":
            w = torch.from_numpy(weights[idx]).float()
            loss = (per * w).sum() / w.sum()
        else:
            loss = per.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times[kind].append(time.perf_counter() - t)

    for _ in range(5):  # warm-up
        one("uniform")
        one("weighted")
    times = {"uniform": [], "weighted": []}
    for b in range(args.steps // 10):
        order = ("uniform", "weighted") if b % 2 == 0 else ("weighted", "uniform")
        for kind in order:
            for _ in range(10):
                one(kind)
    u, w = statistics.median(times["uniform"]), statistics.median(times["weighted"])
    print(f"uniform  step {u * 1000:.2f} ms (median of {len(times['uniform'])})")
    print(f"weighted step {w * 1000:.2f} ms (median of {len(times['weighted'])})")
    print(f"ratio weighted / uniform = {w / u:.3f} (target <= 1.03)")


if __name__ == "__main__":
    main()
