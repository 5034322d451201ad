"""Diagnostic: where the imagination of the demos departs from the simulator, and the actions
that drive it.

    python bench/demo_imagination.py --run-dir R [--samples 32] [--json OUT.json]

For each demo of a trained run (simulator's dataset), imagines ``--samples`` nominal outcomes
(independent noises) and replays the demo's actions ``--samples`` times in the simulator (fresh
flips). Per demo it writes the kind (robust / risky, from the ground truth), the imagined and
simulated share entering the disc (the critic on imagined frames, the true margin in the
simulator), and at steps 25 and 50 the distance between the imagined mean position (the world
model's state head) and the simulated mean. Over all demos: histograms of the step of the first
entry, imagined and simulated; and per dataset (``wm_train``, each demo kind) the share of
steps turning at full rate (``|a| > 0.96 max_omega``) and the mean ``|a|``.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from common import apply_model_set, run_dir_parser, write_json


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=0, samples=32)
    args = ap.parse_args()
    from pathlib import Path

    import pandas as pd

    from pipeline.critics import load_critic
    from pipeline.data.frames import load_frames
    from pipeline.sim.dubins import DubinsParams, rollout, sample_flips
    from pipeline.world_models import load_world_model

    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    R = Path(args.run_dir)
    model = load_world_model(R / "train_world_model")
    apply_model_set(model, args.model_set)
    critic = load_critic(R / "train_critic")
    H, S, p = model.window, args.samples, DubinsParams()
    demos = load_frames(R / "simulate" / "demos", size=model.spec.image_size)
    truth = pd.read_parquet(R / "simulate" / "ground_truth" / "demos.parquet").set_index("episode_index")
    kinds = truth["kind"]
    gen = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    rows, first_model, first_sim = [], [], []
    for e in range(demos.num_episodes):
        a, T = int(demos.starts[e]), int(demos.lengths[e])
        z0 = model.encode_frames(torch.from_numpy(demos.images[a:a + 1]).permute(0, 3, 1, 2).float() / 255)
        A = torch.from_numpy(demos.action[a:a + T]).float()[None].repeat(S, 1, 1)
        lat = model.imagine(z0[None].repeat(S, 1, 1, 1, 1), A, torch.randn(S, -(-T // H), *model.noise_shape(),
                                                                           generator=gen))
        inside_model = critic.margins(model.decode(lat)) < 0  # (S, T)
        states = rollout(np.repeat(demos.state[a][None].astype(np.float64), S, 0),
                         np.repeat(demos.action[a:a + T, 0][None].astype(np.float64), S, 0),
                         sample_flips(rng, (S, T), p.flip_prob), p)[:, 1:]
        inside_sim = (states[..., 0] ** 2 + states[..., 1] ** 2) < p.disc_radius ** 2
        first_model += [int(f.nonzero()[0]) for f in inside_model if f.any()]
        first_sim += [int(np.flatnonzero(f)[0]) for f in inside_sim if f.any()]
        head = model.read_latent_state(lat)[..., :2].numpy()
        gap = {f"mean_gap_step{t + 1}": float(np.linalg.norm(head[:, t].mean(0) - states[:, t, :2].mean(0)))
               for t in (24, 49) if t < T}
        rows.append({"episode_index": e, "kind": str(kinds.get(e, "")), "length": T,
                     "imagined_fail": float(inside_model.any(1).float().mean()),
                     "simulated_fail": float(inside_sim.any(1).mean()), **gap})
    bins = [0, 20, 40, 60, 80, 100]

    def turning(actions: np.ndarray) -> dict:
        a = np.abs(actions[:, 0])
        return {"full_turn_share": float((a > 0.96 * p.max_omega).mean()), "mean_abs_action": float(a.mean())}

    wm = load_frames(R / "simulate" / "wm_train", size=model.spec.image_size)
    actions = {"wm_train": turning(wm.action)}
    for kind in sorted(set(r["kind"] for r in rows)):
        idx = np.concatenate([np.arange(demos.starts[r["episode_index"]],
                                        demos.starts[r["episode_index"]] + demos.lengths[r["episode_index"]])
                              for r in rows if r["kind"] == kind])
        actions[f"demos_{kind}"] = turning(demos.action[idx])
    df = pd.DataFrame(rows)
    by_kind = df.groupby("kind")[[c for c in df.columns if c not in ("episode_index", "kind", "length")]].mean()
    # the imagined failure probability against the demos' ground truth (the label stage's keys,
    # from this script's imaginations)
    from pipeline.weighting.labels import fail_prob_agreement

    p_true = truth["p_collision"].reindex(df["episode_index"]).to_numpy(dtype=float)
    fit = {**fail_prob_agreement(df["imagined_fail"].to_numpy(), p_true),
           "nominal_fail_fraction": float(df["imagined_fail"].mean()), "true_mean_p": float(p_true.mean())}
    out = {"run_dir": str(R), "samples": S, "seed": args.seed, "model_set": args.model_set, **fit, "demos": rows,
           "by_kind": {k: {c: float(v) for c, v in r.items()} for k, r in by_kind.iterrows()},
           "first_entry_step_bins": bins,
           "first_entry_hist_imagined": np.histogram(first_model, bins=bins)[0].tolist(),
           "first_entry_hist_simulated": np.histogram(first_sim, bins=bins)[0].tolist(),
           "actions": actions, "seconds": time.perf_counter() - t0}
    print(by_kind.round(3).to_string())
    print(", ".join(f"{k} {v:.3f}" if v is not None else f"{k} n/a" for k, v in fit.items()))
    print("first entry step, bins", bins, "imagined", out["first_entry_hist_imagined"],
          "simulated", out["first_entry_hist_simulated"])
    for k, v in actions.items():
        print(f"{k:<14} full-turn share {v['full_turn_share']:.3f}  mean |a| {v['mean_abs_action']:.3f}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
