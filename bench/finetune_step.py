"""Benchmark: step time of weighted vs uniform fine-tuning of the same tiny_flow policy.

    python bench/finetune_step.py [--blocks 12] [--steps 50] [--batch 64]

Times the real training loop (pipeline/training/finetune.py ``train``: sampler, batch
assembly, LeRobot preprocessor, forward, weighted loss, backward, Adam) on synthetic frames,
weighted (``weighting=robust``: half the frames 0.1, in loss and sampling) and uniform
(``weighting=uniform``) runs of ``--steps`` steps alternated ``--blocks`` times in one process
so that machine noise hits both alike; prints the median step times and their ratio
(target <= 1.03) and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch



def measure(blocks: int = 12, steps: int = 50, batch: int = 64, frames: int = 4000) -> dict:
    """The ``weighting_overhead`` result: median step times and their ratio."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from pipeline.config import FlowMatchingPolicyConfig, WeightingConfig
    from pipeline.distributed import Dist
    from pipeline.policies import TinyFlowConfig, TinyFlowPolicy
    from pipeline.policies.tiny_flow import make_tiny_flow_pre_post_processors
    from pipeline.training.finetune import Trainee, train

    N, H = frames, 16
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (N, 3, 32, 32), generator=g, dtype=torch.uint8)
    state, action = torch.randn(N, 3, generator=g), torch.randn(N, 1, generator=g)
    rows = np.minimum(np.arange(N)[:, None] + np.arange(H)[None], N - 1)
    weights = np.where(np.arange(N) % 2 == 0, 1.0, 0.1)
    cfg = TinyFlowConfig(input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                         "observation.state": PolicyFeature(FeatureType.STATE, (3,))},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))}, chunk_size=H,
                         device="cpu")
    stats = {"observation.state": {"mean": state.mean(0), "std": state.std(0)},
             "action": {"mean": action.mean(0), "std": action.std(0)}}
    pre, post = make_tiny_flow_pre_post_processors(cfg, stats)

    def make(mi):
        return {"observation.image": images[mi].float() / 255.0, "observation.state": state[mi],
                "action": action[rows[mi]], "action_is_pad": torch.zeros(len(mi), H, dtype=torch.bool)}

    pc = FlowMatchingPolicyConfig(name="flow_matching", steps=steps, batch_size=batch)
    kinds = {"uniform": WeightingConfig(name="uniform", loss=False, sampling=False),
             "weighted": WeightingConfig(name="robust")}
    per_step: dict[str, list[float]] = {k: [] for k in kinds}
    for b in range(blocks + 1):
        order = list(kinds) if b % 2 == 0 else list(reversed(kinds))
        for kind in order:
            torch.manual_seed(0)
            trainee = Trainee(TinyFlowPolicy(cfg), pre, post, make, noise_shape=(H, 1))
            t = time.perf_counter()
            train(trainee, weights, pc, kinds[kind], seed=0, ckpt_root=None, dist=Dist(),
                  device=torch.device("cpu"), progress=False)
            if b:  # block 0 warms up
                per_step[kind].append((time.perf_counter() - t) / steps)
    u, w = statistics.median(per_step["uniform"]), statistics.median(per_step["weighted"])
    return {"name": "weighting_overhead", "ratio": round(w / u, 4), "target": 1.03, "ok": w / u <= 1.03,
            "uniform_ms": round(u * 1000, 3), "weighted_ms": round(w * 1000, 3), "blocks": blocks, "steps": steps,
            "batch": batch}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--blocks", type=int, default=12)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--frames", type=int, default=4000)
    args = ap.parse_args()
    r = measure(args.blocks, args.steps, args.batch, args.frames)
    print(f"uniform  step {r['uniform_ms']:.2f} ms (median of {args.blocks} blocks of {args.steps})")
    print(f"weighted step {r['weighted_ms']:.2f} ms")
    print(f"ratio weighted / uniform = {r['ratio']:.3f} (target <= 1.03)")
    print(json.dumps(r))


if __name__ == "__main__":
    main()
