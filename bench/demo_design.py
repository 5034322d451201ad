"""Diagnostic: what the two experts' demos are, by the ground truth of the event the
safety-margin critic scores (entering the disc), for the default design and a screened one.

    python bench/demo_design.py [--max-p 0.02 ...] [--demos 20] [--mc-samples 2000] [--json OUT.json]

For each design it draws the demos as ``stage=simulate`` does (default profile sizes, seed 0:
the same demos as ``simulate/demos``) and replays each demo's recorded actions open loop from its
start under ``--mc-samples`` fresh draws of the flips (the simulator's Monte Carlo ground truth,
``simulate/ground_truth/demos.parquet``). Per kind: the mean, median and largest
``p_collision`` (entering the disc), the mean ``p_fail`` (also leaving the arena or timing out),
the mean length, the share of steps turning at full rate, and where the replays that enter
the disc first do (step, x, y; 500 replays per demo). The screened designs keep a robust
demo only when ``simulate.screen_samples`` replays enter the disc in at most ``--max-p`` of them
(``simulate.robust_max_p_collision``); the JSON gives how many successful robust demos each
screen tried.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import write_json


def design(max_p, n_robust: int, n_risky: int, mc_samples: int, screen_samples: int, seed: int) -> dict:
    from pipeline.sim.datasets import sim_streams
    from pipeline.sim.demonstrator import expert_demos, replay_screen
    from pipeline.sim.dubins import DubinsParams, monte_carlo

    p = DubinsParams()
    rng = sim_streams(seed)  # the streams stage=simulate draws the demos, their screen and ground truth from
    keep, tried = None, {"robust": 0}
    if max_p is not None:
        screen = replay_screen(max_p, screen_samples, p, rng["screen"])

        def counted(d):
            tried["robust"] += 1
            return screen(d)

        keep = {"robust": counted}
    demos = expert_demos(n_robust, n_risky, p, rng["demos"], keep=keep)
    gt = [monte_carlo(d.states[0], d.actions, p, mc_samples, rng["mc_demos"], goal=True) for d in demos]
    out: dict = {"robust_max_p_collision": max_p, "screen_samples": screen_samples if max_p is not None else None}
    if max_p is not None:
        out["robust_candidates_screened"] = tried["robust"]
        out["robust_acceptance"] = round(n_robust / max(tried["robust"], 1), 3)
    for kind in ("robust", "risky"):
        idx = [i for i, d in enumerate(demos) if d.kind == kind]
        if not idx:
            continue
        pc = np.array([gt[i]["p_collision"] for i in idx])
        out[kind] = {
            "demos": len(idx),
            "p_collision_mean": round(float(pc.mean()), 4),
            "p_collision_median": round(float(np.median(pc)), 4),
            "p_collision_max": round(float(pc.max()), 4),
            "p_fail_mean": round(float(np.mean([gt[i]["p_fail"] for i in idx])), 4),
            "p_out_of_bounds_mean": round(float(np.mean([gt[i]["p_out_of_bounds"] for i in idx])), 4),
            "length_mean": round(float(np.mean([len(demos[i].actions) for i in idx])), 1),
            "full_turn_share": round(float(np.mean(np.concatenate(
                [np.abs(demos[i].actions) > 0.96 * p.max_omega for i in idx]))), 3),
            "first_entry": first_entries([demos[i] for i in idx], p, np.random.default_rng(seed + 1)),
        }
    return out


def first_entries(demos, p, rng, replays: int = 500) -> dict:
    """Where the replays that enter the disc first do: quantiles (5, 50, 95%) of the step and
    of the car's x and y there, over ``replays`` open-loop replays of each demo."""
    from pipeline.sim.dubins import rollout, sample_flips

    steps, xs, ys = [], [], []
    for d in demos:
        a = np.repeat(d.actions[None].astype(np.float64), replays, 0)
        states = rollout(np.repeat(d.states[:1], replays, 0), a, sample_flips(rng, a.shape, p.flip_prob), p)
        inside = np.hypot(states[..., 0], states[..., 1]) <= p.disc_radius
        for i in np.flatnonzero(inside.any(1)):
            t = int(inside[i].argmax())
            steps.append(t), xs.append(states[i, t, 0]), ys.append(states[i, t, 1])
    if not steps:
        return {"replays_entering": 0}
    q = [5, 50, 95]
    return {"replays_entering": len(steps), "step_q05_q50_q95": np.percentile(steps, q).round(1).tolist(),
            "x_q05_q50_q95": np.percentile(xs, q).round(3).tolist(), "y_q05_q50_q95": np.percentile(ys, q).round(3).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-p", type=float, nargs="*", default=[0.02, 0.03],
                    help="screens to measure beside the default design (robust_max_p_collision)")
    ap.add_argument("--demos", type=int, default=20, help="demos of each kind (default profile: 20)")
    ap.add_argument("--mc-samples", type=int, default=2000, help="ground-truth replays per demo (default profile: 2000)")
    ap.add_argument("--screen-samples", type=int, default=200, help="simulate.screen_samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    t0 = time.perf_counter()
    designs = {"default": design(None, args.demos, args.demos, args.mc_samples, args.screen_samples, args.seed)}
    for m in args.max_p:
        designs[f"robust_max_p_collision={m:g}"] = design(m, args.demos, args.demos, args.mc_samples,
                                                          args.screen_samples, args.seed)
    for name, d in designs.items():
        r, k = d["robust"], d["risky"]
        print(f"{name}: robust p_collision mean {r['p_collision_mean']:.3f} (max {r['p_collision_max']:.3f}, "
              f"p_fail {r['p_fail_mean']:.3f}); risky {k['p_collision_mean']:.3f} (p_fail {k['p_fail_mean']:.3f})"
              + (f"; screen kept {d['robust_acceptance']:.0%} of {d['robust_candidates_screened']} robust demos"
                 if "robust_acceptance" in d else ""))
    out = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "designs": designs, "wall_time_s": round(time.perf_counter() - t0, 1)}
    write_json(args.json, out)


if __name__ == "__main__":
    main()
