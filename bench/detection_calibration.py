"""Diagnostic: how often each part of the detection chain imagines a failure, by how rare it is.

    python bench/detection_calibration.py --run-dir R [--pairs 500] [--samples 10]

On the ``detection_eval`` pairs of a trained run (``stage=detect``'s inputs), draws
``--samples`` outcomes per pair from four sources and prints, by bin of the true failure
probability p (the stage's 2,000-sample Monte Carlo), the mean share of failing samples and
the share of pairs where any of them fails (what best-of-N with that many samples flags):

- ``sim``: the simulator, fresh flips (a perfect world model and a perfect critic);
- ``critic``: the critic on the rendered frames of those same rollouts (a perfect world
  model, the trained critic);
- ``critic+ae``: the same frames through the world model's autoencoder first (encode, decode);
- ``model``: the world model's own imaginations from independent noises (the sampler
  ``stage=detect`` uses), scored by the critic.

A sample fails when the lowest margin over the pair's frames is below 0 (``sim``: the true
margin, until the car leaves the arena, as the label; the others: the critic's).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--pairs", type=int, default=500)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import pandas as pd

    from pipeline.critics import load_critic
    from pipeline.data.frames import load_frames
    from pipeline.sim.dubins import COLLISION, DubinsParams, first_event, rollout, sample_flips
    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8, make_batch
    from pipeline.steering.steerer import Steerer, SteerSettings
    from pipeline.world_models import load_world_model
    from stages.detect import rarity_bins

    torch.manual_seed(args.seed)
    R = Path(args.run_dir)
    model = load_world_model(R / "train_world_model")
    critic = load_critic(R / "train_critic")
    size = model.spec.image_size
    frames = load_frames(R / "simulate" / "detection_eval", size=size)
    gt = pd.read_parquet(R / "simulate" / "ground_truth" / "detection.parquet").sort_values("episode_index")
    n = min(args.pairs, frames.num_episodes)
    S = args.samples
    p = DubinsParams()
    rng = np.random.default_rng(args.seed)
    fails = {k: np.zeros((n, S), dtype=bool) for k in ("sim", "critic", "critic+ae", "model")}

    def critic_fails(video: torch.Tensor) -> np.ndarray:  # (S, V, T, 3, H, W) -> (S,)
        return (critic.score(video, None) > 0).numpy()

    for e in range(n):
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        acts = frames.action[a:a + L, 0].astype(np.float64)
        init = frames.state[a].astype(np.float64)
        states = rollout(np.repeat(init[None], S, 0), np.repeat(acts[None], S, 0),
                         sample_flips(rng, (S, L), p.flip_prob), p)
        outcome, _ = first_event(states, p, goal=False)
        fails["sim"][e] = outcome == COLLISION
        video = frames_u8(render(states[:, 1:].reshape(-1, 3), p, size, goal=True)).view(S, L, 3, size, size)
        fails["critic"][e] = critic_fails(video[:, None])
        z = model.encode_frames(video.reshape(S * L, 3, size, size))
        fails["critic+ae"][e] = critic_fails(model.decode(z.view(S, L, *z.shape[1:])))
    steerer = Steerer(model, critic, SteerSettings(method="best_of_n", iterations=S, seed=args.seed))
    for a0 in range(0, n, 50):
        eps = list(range(a0, min(n, a0 + 50)))
        res = steerer(make_batch(model, frames, eps, args.seed))
        fails["model"][eps] = (res.scores > 0).numpy()

    pf = gt["p_fail"].to_numpy()[:n]
    b, labels = rarity_bins(pf)
    print(f"{n} detection pairs, {S} samples per pair and source; "
          f"share of failing samples / share of pairs with any failing sample")
    head = f"{'true p':<18}{'pairs':>6}{'mean p':>8}" + "".join(f"{k:>20}" for k in fails)
    print(head)
    for i, lab in enumerate(labels):
        sel = b == i
        if not sel.any():
            continue
        cells = "".join(f"{f[sel].mean():>11.2f} / {f[sel].any(1).mean():.2f}" for f in fails.values())
        print(f"{lab:<18}{int(sel.sum()):>6}{pf[sel].mean():>8.3f}{cells}")
    pos = pf > 0
    print("best-of-N with these samples, all pairs: " + ", ".join(
        f"{k} TPR {f[pos].any(1).mean():.2f} TNR {1 - f[~pos].any(1).mean():.2f}" for k, f in fails.items()))


if __name__ == "__main__":
    main()
