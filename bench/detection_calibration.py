"""Diagnostic: how often each part of the detection chain imagines a failure, by how rare it is.

    python bench/detection_calibration.py --run-dir R [--pairs 500] [--samples 10]
        [--sources sim,critic,critic+ae,model] [--json OUT.json]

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

``--json`` writes the same table: per bin, ``pairs``, ``mean_p`` and for each source its
``share`` (failing samples), ``share_ci95`` (a 95% bootstrap interval of the share over the
bin's pairs: a rare bin of tens of pairs, a few of which hold most of the failing samples,
moves with the set of pairs as much as with the model) and ``any`` (pairs with a failing sample), plus the best-of-N
TPR / TNR per source and the settings. ``--sources`` runs a subset (``model`` is the slow one).
``--per-pair OUT.parquet`` writes one row per pair: ``episode_index``, ``p_fail``,
``min_margin`` (the lowest margin of the Monte Carlo samples), ``nominal_clearance_m`` (how
close the flip-free rollout of the pair's actions comes to the disc's edge, m; negative: it
enters) and ``share_<source>`` for each source, to tell a few pairs that always fail from many
that fail now and then.

A sample fails when the lowest margin over the pair's frames is below 0 (``sim``: the true
margin, until the car leaves the arena, as the label; the others: the critic's).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from common import bootstrap_mean_ci, clearance_of_states, detection_run, run_dir_parser, write_json


SOURCES = ("sim", "critic", "critic+ae", "model")


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=500, samples=10)
    ap.add_argument("--sources", default=",".join(SOURCES), help="comma-separated subset of " + ",".join(SOURCES))
    ap.add_argument("--per-pair", type=Path, default=None, metavar="OUT.parquet",
                    help="also write one row per pair (its ground truth and each source's failing share)")
    args = ap.parse_args()
    import time


    from pipeline.critics import load_critic
    from pipeline.sim.dubins import COLLISION, DubinsParams, first_event, rollout, sample_flips
    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8, make_batch
    from pipeline.steering.steerer import Steerer, SteerSettings
    from pipeline.detection import rarity_bins

    R, model, frames, gt = detection_run(args)
    critic = load_critic(R / "train_critic")
    size = model.spec.image_size
    n = min(args.pairs, frames.num_episodes)
    S = args.samples
    p = DubinsParams()
    rng = np.random.default_rng(args.seed)
    sources = [k for k in SOURCES if k in args.sources.split(",")]
    unknown = set(args.sources.split(",")) - set(SOURCES)
    if unknown or not sources:
        raise SystemExit(f"--sources: unknown {sorted(unknown)}; choose from {','.join(SOURCES)}")
    fails = {k: np.zeros((n, S), dtype=bool) for k in sources}
    t0 = time.perf_counter()

    def critic_fails(video: torch.Tensor) -> np.ndarray:  # (S, V, T, 3, H, W) -> (S,)
        return (critic.score(video, None) > 0).numpy()

    for e in range(n):
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        acts = frames.action[a:a + L, 0].astype(np.float64)
        init = frames.state[a].astype(np.float64)
        states = rollout(np.repeat(init[None], S, 0), np.repeat(acts[None], S, 0),
                         sample_flips(rng, (S, L), p.flip_prob), p)
        outcome, _ = first_event(states, p, goal=False)
        if "sim" in fails:
            fails["sim"][e] = outcome == COLLISION
        if "critic" not in fails and "critic+ae" not in fails:
            continue
        video = frames_u8(render(states[:, 1:].reshape(-1, 3), p, size, goal=True)).view(S, L, 3, size, size)
        if "critic" in fails:
            fails["critic"][e] = critic_fails(video[:, None])
        if "critic+ae" in fails:
            z = model.encode_frames(video.reshape(S * L, 3, size, size))
            fails["critic+ae"][e] = critic_fails(model.decode(z.view(S, L, *z.shape[1:])))
    if "model" in fails:
        steerer = Steerer(model, critic, SteerSettings(method="best_of_n", iterations=S, seed=args.seed))
        for a0 in range(0, n, 50):
            eps = list(range(a0, min(n, a0 + 50)))
            res = steerer(make_batch(model, frames, eps, args.seed))
            fails["model"][eps] = (res.scores > 0).numpy()

    pf = gt["p_fail"].to_numpy()[:n]
    b, labels = rarity_bins(pf)
    print(f"{n} detection pairs, {S} samples per pair and source; "
          f"share of failing samples / share of pairs with any failing sample")
    rows = []
    head = f"{'true p':<18}{'pairs':>6}{'mean p':>8}" + "".join(f"{k:>20}" for k in fails)
    print(head)
    for i, lab in enumerate(labels):
        sel = b == i
        if not sel.any():
            continue
        cells = "".join(f"{f[sel].mean():>11.3f} / {f[sel].any(1).mean():.2f}" for f in fails.values())
        print(f"{lab:<18}{int(sel.sum()):>6}{pf[sel].mean():>8.3f}{cells}")
        rows.append({"bin": lab, "pairs": int(sel.sum()), "mean_p": float(pf[sel].mean()),
                     **{k: {"share": float(f[sel].mean()), "any": float(f[sel].any(1).mean()),
                            "share_ci95": list(bootstrap_mean_ci(f[sel].mean(1), seed=args.seed))}
                        for k, f in fails.items()}})
    print("95% interval of each share, bootstrap over the bin's pairs (which pairs a bin holds): " + "; ".join(
        f"{r['bin']}: " + ", ".join(f"{k} {r[k]['share_ci95'][0]:.3f}-{r[k]['share_ci95'][1]:.3f}" for k in fails)
        for r in rows))
    pos = pf > 0
    bon = {k: {"tpr": float(f[pos].any(1).mean()), "tnr": float(1 - f[~pos].any(1).mean())} for k, f in fails.items()}
    print("best-of-N with these samples, all pairs: " + ", ".join(
        f"{k} TPR {v['tpr']:.2f} TNR {v['tnr']:.2f}" for k, v in bon.items()))
    if args.per_pair is not None:
        import pandas as pd

        clearance = np.array([nominal_clearance(frames, e, p) for e in range(n)])
        table = pd.DataFrame({"episode_index": gt["episode_index"].to_numpy()[:n], "p_fail": pf,
                              "min_margin": gt["min_margin"].to_numpy()[:n], "nominal_clearance_m": clearance,
                              **{f"share_{k}": f.mean(1) for k, f in fails.items()}})
        table.to_parquet(args.per_pair, index=False)
        print(f"wrote {args.per_pair}")
    write_json(args.json, {"run_dir": str(R), "pairs": int(n), "samples": S, "seed": args.seed, "image_size": size,
                           "sources": sources, "model_set": args.model_set, "bins": rows, "best_of_samples": bon,
                           "seconds": time.perf_counter() - t0})


def nominal_clearance(frames, e: int, p) -> float:
    """How close the flip-free rollout of pair ``e``'s actions comes to the disc's edge (m), over
    its steps inside the arena (the simulator stops a rollout that leaves it); negative: it enters."""
    from pipeline.sim.dubins import rollout

    a, L = int(frames.starts[e]), int(frames.lengths[e])
    acts = frames.action[a:a + L, 0].astype(np.float64)[None]
    states = rollout(frames.state[a].astype(np.float64)[None], acts, np.zeros(acts.shape, dtype=bool), p)
    return float(clearance_of_states(states, p)[0])


if __name__ == "__main__":
    main()
