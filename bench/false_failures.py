"""Diagnostic: what the critic sees when the imagination fails a pair that cannot fail.

    python bench/false_failures.py --run-dir R [--pairs 500] [--samples 10] [--json OUT.json]
        [--strips DIR] [--model-set FIELD=VALUE]

On the ``detection_eval`` pairs whose true failure probability is 0, imagines ``--samples``
outcomes per pair (independent noises, the nominal sampler, as ``bench/detection_calibration.py``'s
``model`` source) and scores every frame with the run's critic. For each imagined failure (the
critic's margin below 0 on some frame) it reads the frame where the margin is lowest three ways:

- ``critic_xy``: the critic's own reading (the keypoint head's position);
- ``head_xy``: the world model's state head on the latent frame;
- ``fit_xy`` / ``fit_residual``: the simulator's renderer fitted to the decoded frame
  (:func:`pipeline.sim.fit.fit_states`, exact on recorded frames);

and the simulator's closest approach to the disc at that step over ``--samples`` fresh-flip
rollouts, and whether the simulated car has left the arena by then (every / some rollout).

It classes each failure (in this order):

- ``after_exit``: every simulated rollout has left the arena by that step (the ground truth
  stops counting there; the imagination goes on);
- ``imagined_entry``: the fitted car is inside the disc (the imagination drove it there), or
  the fit finds no car (a car blurred past recognition) and the state head reads it inside;
- ``critic_misread``: neither reading puts the car inside the disc, the critic does;

and writes the counts, the shares among all p = 0 samples and the first 50 failures.
``--strips`` writes, for the first 6 of each kind, the imagined frames up to the failure (top) beside a
simulated rollout (bottom).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from common import detection_run, run_dir_parser, strip_png, write_json


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=500, samples=10)
    ap.add_argument("--strips", type=Path, default=None, help="PNG strips of the first 12 failures")
    args = ap.parse_args()
    from pipeline.critics import load_critic
    from pipeline.sim.dubins import DubinsParams, rollout, sample_flips
    from pipeline.sim.fit import fit_states
    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8

    t0 = time.perf_counter()
    R, model, frames, gt = detection_run(args)
    critic = load_critic(R / "train_critic")
    size, H = model.spec.image_size, model.window
    pf = gt["p_fail"].to_numpy()
    n = min(args.pairs, frames.num_episodes)
    zero = [e for e in range(n) if pf[e] == 0]
    S, p = args.samples, DubinsParams()
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    reads_keypoint = getattr(critic.spec, "head", None) == "keypoint"
    failures, counts = [], {"after_exit": 0, "imagined_entry": 0, "critic_misread": 0}
    for e in zero:
        a, T = int(frames.starts[e]), int(frames.lengths[e])
        z0 = model.encode_frames(torch.from_numpy(frames.images[a:a + 1]).permute(0, 3, 1, 2).float() / 255)
        A = torch.from_numpy(frames.action[a:a + T]).float()[None].repeat(S, 1, 1)
        noise = torch.randn(S, -(-T // H), *model.noise_shape(), generator=gen)
        lat = model.imagine(z0[None].repeat(S, 1, 1, 1, 1), A, noise)
        video = model.decode(lat)  # (S, 1, T, 3, s, s)
        margins = critic.margins(video)  # (S, T)
        bad = (margins.min(dim=1).values < 0).nonzero().flatten().tolist()
        if not bad:
            continue
        states = rollout(np.repeat(frames.state[a][None].astype(np.float64), S, 0),
                         np.repeat(frames.action[a:a + T, 0][None].astype(np.float64), S, 0),
                         sample_flips(rng, (S, T), p.flip_prob), p)[:, 1:]
        out = (np.abs(states[..., :2]) > p.bound).any(-1).cumsum(1) > 0  # (S, T): left the arena by t
        for s in bad:
            t = int(margins[s].argmin())
            frame = video[s, 0, t][None]
            fit, res = fit_states(frame, p, 64)
            fit_xy = fit[0, :2]
            head_xy = model.read_latent_state(lat[s:s + 1, t:t + 1])[0, 0, :2]
            critic_xy = critic.positions_frames(frame)[0] if reads_keypoint else None
            if out[:, t].all():
                kind = "after_exit"
            elif float(fit_xy.norm()) < p.disc_radius or (float(fit_xy.norm()) > p.bound * 2
                                                          and float(head_xy.norm()) < p.disc_radius):
                kind = "imagined_entry"
            else:
                kind = "critic_misread"
            counts[kind] += 1
            failures.append({"pair": int(e), "sample": int(s), "step": t, "kind": kind,
                             "critic_margin": float(margins[s, t]),
                             "critic_xy": None if critic_xy is None else critic_xy.tolist(),
                             "head_xy": head_xy.tolist(), "fit_xy": fit_xy.tolist(),
                             "fit_residual": float(res[0]),
                             "sim_min_dist_at_step": float(np.linalg.norm(states[:, t, :2], axis=-1).min()),
                             "sim_out_of_arena_every": bool(out[:, t].all()),
                             "sim_out_of_arena_some": bool(out[:, t].any())})
            if args.strips is not None and sum(f["kind"] == kind for f in failures) <= 6:
                sim_video = frames_u8(render(states[0, :t + 1], p, 64, goal=True))
                sim_video = torch.nn.functional.avg_pool2d(sim_video, 64 // size)
                strip_png(args.strips / f"pair{e:03d}_sample{s:02d}_step{t:02d}_{kind}.png", video[s, 0, :t + 1],
                       sim_video)
    total = len(zero) * S
    result = {"run_dir": str(R), "pairs": n, "p0_pairs": len(zero), "samples": S, "seed": args.seed,
              "model_set": args.model_set, "p0_failing_samples": len(failures),
              "p0_failing_share": len(failures) / max(1, total),
              "by_kind": {k: {"count": v, "share_of_p0_samples": v / max(1, total)} for k, v in counts.items()},
              "failures": failures[:50], "seconds": time.perf_counter() - t0}
    print(f"{len(zero)} pairs with p = 0, {S} imagined samples each: {len(failures)} imagined failures "
          f"(share {result['p0_failing_share']:.3f})")
    for k, v in counts.items():
        print(f"  {k:<16}{v:>5}  ({v / max(1, total):.3f} of the samples)")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
