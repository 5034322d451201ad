"""The labelling rule of ``stage=label`` and its comparison with the simulator's ground truth.

An episode is risky when the critic's score of its worst-case steered imagination
(``steer/episodes.parquet``: ``best_score``) exceeds the threshold; ``weighting.labels=oracle``
(simulated data only) labels from the ground truth instead: risky when the Monte Carlo
failure probability exceeds ``weighting.oracle_p_fail``. A reviewer's ``label.overrides``
replace verdicts (``source`` = ``override``); the weight follows the verdict.
"""

from __future__ import annotations


def label_episodes(steer, w, threshold: float, p_oracle=None, overrides=None):
    """One row per steered episode: episode_index, task, nominal_score, steered_score, risky,
    weight, method, seed, source. ``p_oracle``: the ground-truth failure probability per row of
    ``steer`` (``weighting.labels=oracle``); ``overrides``: a reviewer's CSV path."""
    import numpy as np
    import pandas as pd

    method = steer["method"]
    if w.labels == "oracle":
        risky = np.asarray(p_oracle) > w.oracle_p_fail
        method = pd.Series(["oracle"] * len(steer))
    else:
        risky = steer["best_score"].to_numpy() > threshold
    source = np.full(len(steer), w.labels, dtype=object)  # steered (or oracle), or override
    if overrides is not None:
        from pipeline.label_overrides import apply_overrides

        risky, source = apply_overrides(overrides, steer["episode_index"], risky, w.labels)
    return pd.DataFrame({
        "episode_index": steer["episode_index"].astype(np.int64),
        "task": steer["task"],
        "nominal_score": steer["nominal_score"].astype(float),
        "steered_score": steer["best_score"].astype(float),
        "risky": risky,
        "weight": np.where(risky, w.risky_weight, w.robust_weight).astype(float),
        "method": method.to_numpy(),
        "seed": steer["seed"].astype(np.int64),
        "source": source,
    }).sort_values("episode_index").reset_index(drop=True)


def summary_of(labels, weights, threshold: float, w, overridden: bool) -> dict:
    """``summary.json``: counts of episodes and frames, the threshold and the weights."""
    n_risky = int(labels["risky"].sum())
    summary = {
        "episodes": int(len(labels)), "risky": n_risky, "robust": int(len(labels) - n_risky),
        "threshold": threshold, "robust_weight": float(w.robust_weight), "risky_weight": float(w.risky_weight),
        "frames": int(len(weights)), "frames_risky": int(weights["episode_index"].isin(
            labels.loc[labels["risky"], "episode_index"]).sum()),
        "method": str(labels["method"].iloc[0]) if len(labels) else None,
        "weighting": w.name,
    }
    if overridden:
        summary["overridden"] = int((labels["source"] == "override").sum())
    return summary


def ground_truth_metrics(labels, steer, gt, w, gt_col: str) -> dict:
    """The labels and the imagination against the simulator's ground truth ``gt``
    (``simulate/ground_truth/demos.parquet``, its column ``gt_col``)."""
    gt = gt[[c for c in ("episode_index", gt_col, "kind") if c in gt.columns]].rename(columns={gt_col: "p_gt"})
    m = labels.merge(gt, on="episode_index")
    truth = m["p_gt"].to_numpy() > w.oracle_p_fail
    out = {
        # the ground truth these metrics compare with: the failure event and its column
        "ground_truth_event": w.ground_truth, "ground_truth_column": gt_col,
        "risky_gt_fail_mean": _mean(m.loc[m["risky"], "p_gt"]),
        "robust_gt_fail_mean": _mean(m.loc[~m["risky"], "p_gt"]),
        "auroc": auroc(m["steered_score"].to_numpy(), truth),
        "auroc_nominal": auroc(m["nominal_score"].to_numpy(), truth),
        "gt_positives": int(truth.sum()),
        "oracle_p_fail": float(w.oracle_p_fail),
        "label_accuracy": float((m["risky"].to_numpy() == truth).mean()),
    }
    out.update(imagined_vs_true(steer, m))
    if "kind" in m.columns:
        out["risky_fraction_by_kind"] = {k: float(v) for k, v in m.groupby("kind")["risky"].mean().items()}
    return out


def imagined_vs_true(steer, m) -> dict:
    """The imagination against the ground truth ``m.p_gt``, per demo: the nominal imagination's
    failing share (``nominal_fail_fraction``) beside the demos' mean true probability, and where
    steer sampled it (``steering.fail_prob_samples``), the imagined failure probability's MAE and
    Spearman correlation with the true one (:func:`fail_prob_agreement`)."""
    j = m[["episode_index", "p_gt"]].merge(steer, on="episode_index")
    out = {"nominal_fail_fraction": float(j["nominal_fails"].mean()), "gt_fail_mean": float(j["p_gt"].mean())}
    if "nominal_fail_prob" in j.columns and j["nominal_fail_prob"].notna().all() and len(j):
        out.update(fail_prob_agreement(j["nominal_fail_prob"].to_numpy(float), j["p_gt"].to_numpy(float)))
    return out


def fail_prob_agreement(fp, pt) -> dict:
    """Imagined failure probabilities ``fp`` against the true ones ``pt`` (per demo): their MAE,
    Spearman correlation (None where either is constant) and the imagined mean."""
    import numpy as np
    from scipy.stats import spearmanr

    fp, pt = np.asarray(fp, float), np.asarray(pt, float)
    rho = float(spearmanr(fp, pt).statistic) if fp.std() > 0 and pt.std() > 0 else None
    return {"demo_fail_prob_mae": float(np.abs(fp - pt).mean()), "demo_fail_prob_spearman": rho,
            "demo_fail_prob_mean_model": float(fp.mean())}


def auroc(score, truth) -> float | None:
    """Area under the ROC curve of ``score`` for the boolean ``truth`` (ties count half)."""
    import numpy as np
    from scipy.stats import rankdata

    truth = np.asarray(truth, dtype=bool)
    n1, n0 = int(truth.sum()), int((~truth).sum())
    if n1 == 0 or n0 == 0:
        return None
    r = rankdata(score)
    return float((r[truth].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _mean(x) -> float | None:
    return float(x.mean()) if len(x) else None


def fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def histogram(labels, threshold: float, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.hist(labels["nominal_score"], bins=30, alpha=0.6, label="nominal")
    ax.hist(labels["steered_score"], bins=30, alpha=0.6, label="steered")
    ax.axvline(threshold, color="k", ls="--", lw=0.8, label=f"threshold {threshold:g}")
    ax.set_xlabel("critic score (> threshold: risky)")
    ax.set_ylabel("episodes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
