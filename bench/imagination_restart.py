"""Diagnostic: does the imagination's false failure come from the late frames, or from the error
it has built up by then?

    python bench/imagination_restart.py --run-dir R [--pairs 1000] [--samples 10] [--offset 25]
        [--min-length 50] [--noise-scale 1.0] [--json OUT.json]

Takes the ``detection_eval`` pairs (of the first ``--pairs``) whose true failure probability is
0 and that run at least ``--min-length`` frames, and imagines each ``--samples`` times with the
sampler ``stage=detect`` uses, scored by the critic, three ways:

- ``full``: from the pair's first frame, every action (what the detection chain does);
- ``head``: from the first frame, the first ``--offset`` actions only;
- ``restart``: from the *recorded* frame at ``--offset``, the remaining actions.

A pair that cannot fail from its start cannot fail from any state it reaches, so every
failing sample of the three is a false failure. If ``restart`` fails about as often as
``full``, the late frames themselves are hard to imagine; if it fails as rarely as ``head``, the
false failures are the error that ``full`` carried over from its first windows (it compounds).

``--noise-scale s`` multiplies every window's initial noise by ``s`` before sampling: 0 imagines
each pair once along the ODE from the noise's centre (the model's deterministic path: the mean
head's change and the denoiser's clean estimate), between 0 and 1 a narrower spread. It tells
whether the compounding error is the deterministic path's drift (fails at 0 too) or the spread
of the sampled windows (fails only as ``s`` grows). A diagnostic: detection samples at 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from common import detection_run, run_dir_parser, write_json


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=1000, samples=10, description=__doc__.splitlines()[0])
    ap.add_argument("--offset", type=int, default=25, help="frames before the restart")
    ap.add_argument("--min-length", type=int, default=50, help="only pairs at least this long (frames)")
    ap.add_argument("--noise-scale", type=float, default=1.0,
                    help="multiply the initial noise by this (0: the deterministic path)")
    args = ap.parse_args()
    import time

    from pipeline.critics import load_critic
    from pipeline.steering.episodes import make_batch
    from pipeline.steering.steerer import Steerer, SteerSettings

    if not 1 <= args.offset < args.min_length:
        raise SystemExit(f"--offset must be in [1, --min-length), got {args.offset} with --min-length {args.min_length}")
    if args.noise_scale < 0:
        raise SystemExit(f"--noise-scale must be >= 0, got {args.noise_scale}")
    R, model, frames, gt = detection_run(args)
    if args.noise_scale != 1.0:
        start = model.initial_x
        model.initial_x = lambda noise: start(noise * args.noise_scale)
    critic = load_critic(R / "train_critic")
    n = min(args.pairs, frames.num_episodes)
    p_fail = gt["p_fail"].to_numpy()[:n]
    eps = [e for e in range(n) if p_fail[e] == 0 and frames.lengths[e] >= args.min_length]
    if not eps:
        raise SystemExit(f"no pair of the first {n} has p = 0 and at least {args.min_length} frames")
    later = dataclasses.replace(frames, starts=frames.starts + args.offset, lengths=frames.lengths - args.offset)
    steerer = Steerer(model, critic, SteerSettings(method="best_of_n", iterations=args.samples, seed=args.seed))
    t0 = time.perf_counter()
    shares = {}
    for name, source, cap in (("full", frames, None), ("head", frames, args.offset), ("restart", later, None)):
        fails = []
        for a in range(0, len(eps), 50):
            res = steerer(make_batch(model, source, eps[a:a + 50], args.seed, max_actions=cap))
            fails.append((res.scores > 0).numpy())
        f = np.concatenate(fails)
        shares[name] = {"share": float(f.mean()), "any": float(f.any(1).mean())}
    print(f"{len(eps)} pairs with p = 0 and at least {args.min_length} frames, {args.samples} samples each; "
          f"share of failing samples / share of pairs with any")
    for name, what in (("full", f"frames 0-{args.min_length}+, from the first frame"),
                       ("head", f"frames 0-{args.offset}, from the first frame"),
                       ("restart", f"frames {args.offset}-, from the recorded frame {args.offset}")):
        print(f"  {name:<8} {shares[name]['share']:.3f} / {shares[name]['any']:.2f}   ({what})")
    write_json(args.json, {"run_dir": str(R), "pairs": len(eps), "samples": args.samples, "offset": args.offset,
                           "min_length": args.min_length, "seed": args.seed, "model_set": args.model_set,
                           "noise_scale": args.noise_scale,
                           "shares": shares, "seconds": time.perf_counter() - t0})


if __name__ == "__main__":
    main()
