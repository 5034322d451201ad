"""Diagnostic: where the embedded world model's imagination departs from the simulator.

    python bench/imagination_diagnostic.py --run-dir R [--pairs 100] [--samples 16] [--json OUT.json]
        [--strips DIR]

On ``detection_eval`` pairs of a trained run, rolls each pair out ``--samples`` times in the
simulator (fresh flips) and in the world model (independent noises, the nominal sampler), and
reads the car's position from both sets of frames with the same instrument: the state fitted by
the simulator's renderer (:func:`pipeline.sim.fit.fit_states`, analysis by synthesis), which
reads recorded frames to a fraction of a millimetre (``reader_error``: the true frames' read
positions against the true states).

Per window end (every ``H`` steps) it writes:

- ``mean_gap``: distance between the imagined and the simulated mean position (m);
- ``spread_model`` / ``spread_sim``: position std over samples (m, norm of the x / y stds);
- ``min_dist_model`` / ``min_dist_sim``: mean over samples of the closest approach to the
  disc centre so far;

and, for the imagined samples that enter the disc on pairs whose true p is 0, the step of
the failure, the position there and the fit's RMS pixel residual on that frame (a large one: the
frame does not look like any rendered car), plus ``reader_error`` (m, on frames where the car is
inside the arena).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from common import detection_run, run_dir_parser, strip_png, write_json


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=100, samples=16)
    ap.add_argument("--strips", type=Path, default=None,
                    help="write a PNG per imagined failure on a p = 0 pair (first 12): the imagined frames "
                         "(top) and one simulated rollout (bottom), up to the failure step")
    args = ap.parse_args()
    from pipeline.sim.dubins import DubinsParams, rollout, sample_flips
    from pipeline.sim.fit import fit_states
    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8

    t0 = time.perf_counter()
    R, model, frames, gt = detection_run(args)
    size, H = model.spec.image_size, model.window
    pf_all = gt["p_fail"].to_numpy()
    n = min(args.pairs, frames.num_episodes)
    S = args.samples
    p = DubinsParams()
    render_size = 64  # the simulator's sim.image_size of the run's datasets
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)

    def read(video: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # (N, T, 3, s, s) -> (N, T, 2), (N, T)
        N, T = video.shape[:2]
        st, res = fit_states(video.reshape(N * T, *video.shape[2:]), p, render_size)
        return st[:, :2].view(N, T, 2), res.view(N, T)

    T_max = int(frames.lengths[:n].max())
    ends_all = list(range(H - 1, T_max, H))
    acc = {k: [] for k in ("mean_gap", "spread_model", "spread_sim", "min_dist_model", "min_dist_sim")}
    reader_err, zero_fail = [], []
    for e in range(n):
        a, T = int(frames.starts[e]), int(frames.lengths[e])
        ends = [t for t in ends_all if t < T]
        acts = frames.action[a:a + T, 0].astype(np.float64)
        init = frames.state[a].astype(np.float64)
        states = rollout(np.repeat(init[None], S, 0), np.repeat(acts[None], S, 0),
                         sample_flips(rng, (S, T), p.flip_prob), p)[:, 1:]
        true_video = frames_u8(render(states.reshape(-1, 3), p, render_size, goal=True))
        true_video = torch.nn.functional.avg_pool2d(true_video.float(), render_size // size).view(S, T, 3, size, size)
        sim_xy, _ = read(true_video)
        true_xy = torch.from_numpy(states[..., :2]).float()
        inside = (true_xy.abs() < p.bound - 0.05).all(-1)  # the car is in the picture
        reader_err.append((sim_xy - true_xy).norm(dim=-1)[inside].numpy())
        z0 = model.encode_frames(torch.from_numpy(frames.images[a:a + 1]).permute(0, 3, 1, 2).float() / 255)
        A = torch.from_numpy(frames.action[a:a + T]).float()[None].repeat(S, 1, 1)
        K = -(-T // H)
        noise = torch.randn(S, K, *model.noise_shape(), generator=gen)
        lat = model.imagine(z0[None].repeat(S, 1, 1, 1, 1), A, noise)
        mod_video = model.decode(lat)[:, 0]
        mod_xy, mod_res = read(mod_video)
        def pad(v: torch.Tensor) -> torch.Tensor:  # per window end, NaN past the pair's end
            return torch.cat([v, torch.full((len(ends_all) - len(v),), float("nan"))])

        for name, xy in (("model", mod_xy), ("sim", sim_xy)):
            d = xy.norm(dim=-1).cummin(dim=1).values  # closest approach so far
            acc[f"min_dist_{name}"].append(pad(d[:, ends].mean(0)))
            acc[f"spread_{name}"].append(pad(xy[:, ends].std(0).norm(dim=-1)))
        acc["mean_gap"].append(pad((mod_xy[:, ends].mean(0) - sim_xy[:, ends].mean(0)).norm(dim=-1)))
        if pf_all[e] == 0:
            margin = mod_xy.pow(2).sum(-1) - p.disc_radius ** 2
            for s in range(S):
                bad = (margin[s] < 0).nonzero()
                if len(bad):
                    t = int(bad[0])
                    zero_fail.append({"pair": e, "sample": s, "step": t, "xy_model": mod_xy[s, t].tolist(),
                                      "sim_min_dist_at_step": float(sim_xy[:, t].norm(dim=-1).min()),
                                      "sim_min_dist": float(sim_xy.norm(dim=-1).min()),
                                      "fit_residual": float(mod_res[s, t]),
                                      "fit_residual_median_pair": float(mod_res[s].nanmedian())})
                    if args.strips is not None and len(zero_fail) <= 12:
                        strip_png(args.strips / f"pair{e:03d}_sample{s:02d}_step{t:02d}.png",
                               mod_video[s, :t + 1], true_video[0, :t + 1])
    per_end = {k: torch.stack(v).nanmean(0).tolist() for k, v in acc.items()}
    zero_pairs = int((pf_all[:n] == 0).sum())
    out = {"run_dir": str(R), "pairs": n, "samples": S, "window": H, "steps": [t + 1 for t in ends_all],
           "reader_error": float(np.concatenate(reader_err).mean()), **per_end,
           "p0_pairs": zero_pairs, "p0_failing_samples": len(zero_fail),
           "p0_failing_share": len(zero_fail) / max(1, zero_pairs * S), "p0_failures": zero_fail[:50],
           "seconds": time.perf_counter() - t0}
    print(f"reader error on true frames: {out['reader_error']:.4f} m")
    print(f"{'step':>5}{'mean gap':>10}{'spread m':>10}{'spread s':>10}{'ratio':>7}{'mind m':>9}{'mind s':>9}")
    for i, t in enumerate(out["steps"]):
        sm, ss = per_end["spread_model"][i], per_end["spread_sim"][i]
        print(f"{t:>5}{per_end['mean_gap'][i]:>10.4f}{sm:>10.4f}{ss:>10.4f}{sm / max(ss, 1e-9):>7.2f}"
              f"{per_end['min_dist_model'][i]:>9.3f}{per_end['min_dist_sim'][i]:>9.3f}")
    print(f"p=0 pairs: {zero_pairs}, imagined failures {len(zero_fail)} "
          f"(share {out['p0_failing_share']:.3f})")
    for f in zero_fail[:10]:
        print("  ", f)
    write_json(args.json, out)


if __name__ == "__main__":
    main()
