"""Diagnostic: how much of ``demo_fail_prob_mae`` a perfect world model would score too.

    python bench/demo_fail_prob_floor.py --steer R/steer/episodes.parquet \
        --ground-truth R/simulate/ground_truth/demos.parquet [--samples 64 16] [--json OUT.json]

Reads only files (no model). ``demo_fail_prob_mae`` (``label/metrics.json``) compares each demo's
imagined failure probability, the failing share of ``N`` independent nominal imaginations
(``steering.fail_prob_samples``), with its ground truth ``p`` (``p_collision``, from the
simulator's replays). Even a model whose imaginations fail with exactly ``p`` scores above 0:
its share is ``Binomial(N, p) / N``. For each ``N`` this gives, exactly (a sum over the binomial's
outcomes, no sampling):

- ``floor_mae``: that perfect model's expected MAE over these demos, and ``floor_mae_sd``, the
  standard deviation of its MAE over draws of the ``N`` samples (the demos independent);
- by the ground truth's own kind of demo, the same floor;
- ``ground_truth_se_mean``: the mean standard error of ``p`` itself (``n_samples`` replays), which
  the floor leaves out.

Beside it, the measured MAE of the steered run (its ``nominal_fail_prob`` at the ``N`` the run
used, read from ``steer/summary.json`` beside the episodes table when there is one), with its
MAE, bias (imagined minus true) and floor by kind of demo.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from common import finish, steer_truth_parser, with_ground_truth
from scipy.stats import binom


def floor(p: np.ndarray, n: int) -> tuple[float, float]:
    """Expected MAE of ``Binomial(n, p_i) / n`` against ``p_i`` over the demos, and its standard
    deviation over draws (the demos drawn independently)."""
    p = np.asarray(p, dtype=float)
    k = np.arange(n + 1)
    pmf = binom.pmf(k[None, :], n, p[:, None])  # (demos, n + 1)
    d = np.abs(k[None, :] / n - p[:, None])
    e1, e2 = (pmf * d).sum(1), (pmf * d**2).sum(1)
    return float(e1.mean()), float(np.sqrt((e2 - e1**2).clip(min=0).sum()) / len(p))


def measure(steer: pd.DataFrame, truth: pd.DataFrame, samples: list[int], run_samples: int | None,
            column: str = "p_collision") -> dict:
    """The floors at each of ``samples`` and, where ``steer`` has ``nominal_fail_prob``, the
    measured MAE beside the floor at ``run_samples`` (the module docstring's figures)."""
    d = with_ground_truth(steer, truth)
    p = d[column].to_numpy(float)
    out = {"episodes": len(d), "ground_truth_column": column, "by_samples": {}}
    if "n_samples" in d.columns:
        out["ground_truth_se_mean"] = float(np.mean(np.sqrt(p * (1 - p) / d["n_samples"].to_numpy(float))))
    for n in samples:
        mae, sd = floor(p, n)
        row = {"floor_mae": mae, "floor_mae_sd": sd}
        if "kind" in d.columns:
            row["floor_mae_by_kind"] = {k: floor(g[column].to_numpy(float), n)[0] for k, g in d.groupby("kind")}
        out["by_samples"][str(n)] = row
    if "nominal_fail_prob" in d.columns and d["nominal_fail_prob"].notna().all():
        q = d["nominal_fail_prob"].to_numpy(float)
        out["measured"] = {"samples": run_samples, "mae": float(np.abs(q - p).mean()),
                           "mean_imagined": float(q.mean()), "mean_true": float(p.mean())}
        if "kind" in d.columns:
            err = pd.Series(q - p, index=d.index)
            out["measured"]["by_kind"] = {
                k: {"mae": float(err[g.index].abs().mean()), "bias": float(err[g.index].mean()),
                    **({"floor_mae": floor(g[column].to_numpy(float), run_samples)[0]} if run_samples else {})}
                for k, g in d.groupby("kind")}
        if run_samples:
            mae, sd = floor(p, run_samples)
            out["measured"].update({"floor_mae": mae, "floor_mae_sd": sd,
                                    "excess_over_floor_in_sd": (out["measured"]["mae"] - mae) / sd if sd else None})
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = steer_truth_parser(__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs="+", default=[64, 16],
                    help="imaginations per demo to give the floor at (the issue's 64; the default profile's 16)")
    ap.add_argument("--column", default="p_collision", help="the ground truth's column (the critic's event)")
    args = ap.parse_args(argv)
    summary = args.steer.parent / "summary.json"
    run_samples = json.loads(summary.read_text()).get("fail_prob_samples") if summary.exists() else None
    res = measure(pd.read_parquet(args.steer), pd.read_parquet(args.ground_truth), args.samples, run_samples,
                  args.column)
    return finish(res, args.steer, args.json)


if __name__ == "__main__":
    main()
