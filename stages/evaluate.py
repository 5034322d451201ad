"""``stage=evaluate``: closed-loop rollouts of the fine-tuned policy in the true stochastic dynamics.

``evaluate.episodes`` cars (vectorised) start from the goal-reaching task's start states
and drive under fresh naughty flips; success = reaching ``x >= goal_x`` within
``sim.max_steps`` without entering the disc or leaving the bounds. The episodes (start
states, flips, policy noise) come from ``evaluate.seed``, the same for every compared
policy. Writes:

- ``metrics.json``: success_rate, ci_low, ci_high (Wilson, ``evaluate.confidence``), n,
  successes, the failure-mode breakdown (collision / out_of_bounds / timeout), seed;
- ``episodes.parquet``: one row per rollout (outcome, success, steps, min_margin, start state);
- ``videos/rollout_XXX.mp4``: the first ``evaluate.videos`` rollouts.
"""

from __future__ import annotations

import time


def run(cfg, ctx) -> dict:
    import numpy as np
    import pandas as pd
    from tqdm.auto import tqdm

    from pipeline.data import is_simulated_dataset
    from pipeline.data.cards import load_card
    from pipeline.errors import UserError
    from pipeline.evaluation import load_policy, rollout, wilson_interval
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.sim.datasets import IMAGE_KEY
    from pipeline.sim.dubins import OUTCOME_NAMES
    from pipeline.training.tracking import Tracker
    from pipeline.video import write_mp4

    t0 = time.perf_counter()
    if not is_simulated_dataset(cfg):
        raise UserError("stage=evaluate rolls policies out in the embedded simulator; with your own dataset "
                        "evaluate on your robot (the fine-tuned checkpoint is in finetune/policy)")
    ev = cfg.evaluate
    p = cfg.sim.params()
    policy, pre, post = load_policy(ctx.inputs["finetune"] / "policy")
    with tqdm(total=p.max_steps, desc=f"evaluate ({ev.episodes} rollouts)", leave=False) as bar:
        r = rollout(policy, pre, post, p, IMAGE_KEY, cfg.sim.image_size, ev.episodes, ev.seed, videos=ev.videos,
                    progress=bar, task=load_card(cfg.dataset.card).task)
    starts = r.starts
    k, n = int(r.success.sum()), int(ev.episodes)
    lo, hi = wilson_interval(k, n, ev.confidence)
    df = pd.DataFrame({
        "episode": np.arange(n), "outcome": [OUTCOME_NAMES[int(c)] for c in r.outcome], "success": r.success,
        "steps": r.steps, "min_margin": r.min_margin, "final_x": r.final_x,
        "start_x": starts[:, 0], "start_y": starts[:, 1], "start_theta": starts[:, 2],
    })
    write_parquet(df, ctx.out / "episodes.parquet")
    videos = []
    if len(r.frames):
        (ctx.out / "videos").mkdir()
        for i, clip in enumerate(r.frames):
            name = f"videos/rollout_{i:03d}_{df['outcome'][i]}.mp4"
            write_mp4(ctx.out / name, clip.repeat(4, axis=1).repeat(4, axis=2), fps=round(1 / p.dt))
            videos.append(name)
    breakdown = r.breakdown()
    metrics = {
        "success_rate": k / n, "ci_low": lo, "ci_high": hi, "n": n, "successes": k,
        "confidence": float(ev.confidence), "seed": int(ev.seed),
        "failure_modes": {m: c for m, c in breakdown.items() if m != "success"},
        "mean_steps_success": float(r.steps[r.success].mean()) if k else None,
        "policy_seed": int(cfg.seed if cfg.policy.seed is None else cfg.policy.seed),
        "weighting": cfg.weighting.name, "videos": videos,
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    atomic_write_json(ctx.out / "metrics.json", metrics)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"evaluate": ev, "weighting": cfg.weighting,
                                                            "policy": cfg.policy})
    tracker.summary({"success_rate": metrics["success_rate"], "ci_low": lo, "ci_high": hi, "n": n,
                     **{f"failure/{m}": c for m, c in metrics["failure_modes"].items()}})
    tracker.finish()
    modes = ", ".join(f"{m} {c}" for m, c in metrics["failure_modes"].items())
    print(f"[evaluate] success {k}/{n} = {k / n:.3f} ({ev.confidence:.0%} Wilson interval {lo:.3f}-{hi:.3f}); "
          f"failures: {modes}")
    return {k_: metrics[k_] for k_ in ("success_rate", "ci_low", "ci_high", "n")}
