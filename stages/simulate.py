"""``stage=simulate``: the embedded default's three LeRobot datasets.

- ``wm_train``: random-action trajectories (successes and failures) for the world model.
- ``demos``: successful expert demos, robust and risky mixed, with the task string.
- ``detection_eval``: (initial state, action sequence) pairs of the detection experiment.

Ground truth that only evaluation may use goes to ``ground_truth/*.parquet``.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    from pipeline.sim.datasets import simulate_all

    result = simulate_all(ctx.out, cfg.sim, cfg.simulate, cfg.seed)
    d = result["demos"]["mean_p_fail"]
    print("[simulate] demos' ground-truth failure probability (open-loop replay): "
          + ", ".join(f"{k} {v:.3f}" for k, v in sorted(d.items())))
    return result
