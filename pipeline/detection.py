"""The paper's Dubins failure-detection experiment (Sec. 5, Appendix D), run by ``stage=detect``.

On ``detection_eval`` (random initial states and action sequences, labelled positive when
any Monte Carlo sample of the true flips enters the failure disc), every method of
``detect.methods`` imagines each pair open loop from its first frame and actions and
classifies it as a failure when the critic's score of its worst-case imagination is
positive (the lowest predicted safety margin is below 0). Outputs (:func:`write_outputs`):

- ``metrics.json``: ``{"methods": {name: {"tpr", "tnr", "norm_logprob", "isotropy",
  "spectral", "ood", ...}}, "pairs", "positives", ...}``;
- ``detect.csv`` / ``detect.md``: the TPR/TNR and typicality table (norm concentration as
  the mean over pairs of the minimum chi-square log-probability of the window noises'
  norms; isotropy, spectral: mean |C_iso|, |C_spec| of the noise; OOD: mean latent OOD
  score of the imagined frames under a flow-matching density surrogate fitted on
  ``wm_train`` latents, :func:`ood_density`);
- ``detect.png``: TPR / TNR bars; ``predictions.parquet``: every pair x method;
- ``by_rarity.csv`` / ``by_rarity.png`` (and ``metrics.json["by_rarity"]``): the share of
  pairs each method flags, by the pair's true failure probability (the bin ``p = 0`` is the
  false-positive rate, the others the TPR on failures that rare), next to the world model's
  own failure probability for the same pairs (the share of best-of-N's independent
  imaginations that fail): the paper's claim that sampling misses *rare* failures can only
  show where the model keeps them rare.
- ``reachability.parquet`` (and ``reachable_tpr`` / ``reachable_tnr`` per method): the paper's own
  label, "the ground-truth minimum safety score achievable under the stochastic dynamics", is a
  worst case over every flip sequence; the Monte Carlo label misses a failure that needs a flip
  sequence rarer than about one in ``simulate.mc_samples``. :func:`reach_labels` searches the flips
  of every Monte Carlo negative (:func:`pipeline.sim.reach.worst_case`) and marks it reachable when
  a flip sequence enters the disc (that sequence, re-simulated, is the proof). The Monte Carlo
  ``label`` stays the headline ``tpr`` / ``tnr`` and the rarity bins' ``p_fail``.
"""

from __future__ import annotations

from pathlib import Path


def ood_density(model, sim_dir: Path, path: Path, d, seed: int, dist, dev):
    """The latent density surrogate of the OOD score: fitted once (rank 0) on ``d.ood_frames``
    ``wm_train`` latents and saved at ``path``, then loaded on every rank."""
    import numpy as np
    import torch

    from pipeline.data.frames import load_frames
    from pipeline.steering.episodes import frames_u8
    from pipeline.steering.ood import FlowDensity, fit_density
    from pipeline.training.checkpoint import load_state, save_state

    if dist.is_main and not path.exists():
        wm = load_frames(sim_dir / "wm_train", size=model.spec.image_size)
        rng = np.random.default_rng(seed)
        rows = np.sort(rng.choice(len(wm.images), size=min(d.ood_frames, len(wm.images)), replace=False))
        with torch.no_grad():
            z = torch.cat([model.encode_frames(frames_u8(wm.images[rows[a:a + 2048]]).to(dev)).cpu()
                           for a in range(0, len(rows), 2048)])
        save_state(path, fit_density(z, d.ood_steps, seed).checkpoint())
    dist.barrier()
    return FlowDensity.from_checkpoint(load_state(path)).to(dev)


def pair_rows(model, steerer, density, frames, eps: list[int], seed: int, name: str, labels, gt):
    """One method on a chunk of pairs: one row per pair (the steering result, its mean latent
    OOD score, the pair's label and true failure probability)."""
    import pandas as pd
    import torch

    from pipeline.steering.episodes import make_batch, result_rows

    res = steerer(make_batch(model, frames, eps, seed))
    rows = result_rows(res, 0.0)
    with torch.no_grad():
        T = res.latents.shape[1]
        s = density.score(res.latents.reshape(-1, *res.latents.shape[2:])).view(len(eps), T)
        valid = torch.arange(T, device=s.device)[None] < res.lengths[:, None]
        ood = ((s * valid).sum(1) / valid.sum(1)).cpu()
    for i, (e, row) in enumerate(zip(eps, rows)):
        row.update(pair=int(e), method=name, ood=float(ood[i]), label=bool(labels[e]),
                   p_fail=float(gt["p_fail"].iloc[e]), min_margin=float(gt["min_margin"].iloc[e]))
    return pd.DataFrame(rows)


#: :func:`pipeline.sim.reach.worst_case`'s beam and cells for :func:`reach_labels`. On the default's
#: 510 Monte Carlo negatives of 1,000 pairs these cells find every pair's minimum at or below the
#: 2,000 rollouts' (5 mm / 0.01 rad cells stayed above it on 7 pairs), and a beam of 50,000 finds the
#: same 73 failures; on 3,000 pairs all but 2 (by at most 0.00016 m^2) (docs/results.md, "The paper's label").
REACH_BEAM = 20000
REACH_CELL = (0.001, 0.001, 0.002)


def reach_labels(frames, gt, n: int, params, beam: int = REACH_BEAM, progress: bool = True,
                 cell: tuple[float, float, float] = REACH_CELL):
    """The paper's reachability label of pairs ``0 .. n-1``: one row per pair with ``pair``,
    ``reach_label`` (a flip sequence enters the disc: every Monte Carlo positive, and the negatives
    :func:`~pipeline.sim.reach.worst_case` finds a failing sequence for), and for the Monte Carlo
    negatives ``reach_margin`` (the lowest margin found), ``reach_step``, ``reach_flips`` (the
    sequence's flips up to that step), ``reach_log10_p`` (log10 of that flip prefix's probability:
    a lower bound on the failure probability when the pair is reachable) and ``reach_sequence`` (the
    flip sequence, +-1 per action: for a reachable pair the proof, which the simulator re-runs).

    ``frames``: the ``detection_eval`` frames (initial state and actions per episode, as the dataset
    stores them: float32, what the world model sees too), ``gt`` its ground truth sorted by episode,
    ``params``: the simulator's constants (``cfg.sim``). About 0.25 s per Monte Carlo negative on
    one CPU core (the default's 510 of 1,000 pairs: 129 s)."""
    import numpy as np
    import pandas as pd
    from tqdm import tqdm

    from pipeline.sim.reach import worst_case

    mc = gt["label"].to_numpy()[:n].astype(bool)
    rows = []
    for e in tqdm(range(n), desc="detect: reachability of the Monte Carlo negatives", unit="pair",
                  disable=not progress, leave=False):
        if mc[e]:
            rows.append({"pair": e, "reach_label": True})
            continue
        s = frames.episode(e)
        r = worst_case(frames.state[s][0].astype(np.float64), frames.action[s][:, 0].astype(np.float64), params,
                       beam=beam, cell=cell)
        k = int((r.flips[:r.step] < 0).sum())
        logp = k * np.log10(params.flip_prob) + (r.step - k) * np.log10(1.0 - params.flip_prob)
        rows.append({"pair": e, "reach_label": bool(r.fails), "reach_margin": r.margin, "reach_step": r.step,
                     "reach_flips": k, "reach_log10_p": float(logp), "reach_sequence": r.flips.astype(np.int8).tolist()})
    return pd.DataFrame(rows, columns=["pair", "reach_label", "reach_margin", "reach_step", "reach_flips",
                                       "reach_log10_p", "reach_sequence"])


def method_metrics(df) -> dict:
    """TPR / TNR and the typicality means of one method's rows (with ``reach_label``: also against it)."""
    df = df.sort_values("pair")
    fail = df["steered_fails"].to_numpy()
    lab = df["label"].to_numpy()
    reach = {}
    if "reach_label" in df.columns:
        r = df["reach_label"].to_numpy().astype(bool)
        reach = {"reachable_tpr": _rate(fail[r]), "reachable_tnr": _rate(~fail[~r])}
    return {
        "tpr": _rate(fail[lab]), "tnr": _rate(~fail[~lab]), **reach,
        "norm_logprob": float(df["norm_logprob"].mean()), "isotropy": float(df["isotropy"].mean()),
        "spectral": float(df["spectral"].mean()), "ood": float(df["ood"].mean()),
        "mean_score": float(df["best_score"].mean()), "mean_nominal_score": float(df["nominal_score"].mean()),
        "predicted_failures": int(fail.sum()),
        "wall_time_s": round(float(df.drop_duplicates("chunk")["chunk_wall_time_s"].sum()), 2),
    }


def rates_with_intervals(flags, labels) -> dict:
    """TPR and TNR of boolean ``flags`` against boolean ``labels`` (aligned arrays or series), each
    with its Wilson 95% interval: ``tpr``, ``tnr``, ``tpr_ci95``, ``tnr_ci95``."""
    import numpy as np

    from pipeline.evaluation import wilson_interval

    flags, labels = np.asarray(flags, dtype=bool), np.asarray(labels, dtype=bool)
    tp, tn, pos, neg = int(flags[labels].sum()), int((~flags[~labels]).sum()), int(labels.sum()), int((~labels).sum())
    return {"tpr": tp / pos, "tnr": tn / neg, "tpr_ci95": list(wilson_interval(tp, pos)),
            "tnr_ci95": list(wilson_interval(tn, neg))}


def monte_carlo_tnr_ceiling(reach) -> tuple[int, int, float | None]:
    """``(reachable, negatives, ceiling)`` over the Monte Carlo negatives of :func:`reach_labels`'
    rows (the pairs it searched): how many of them some flip sequence makes fail, how many there
    are, and the Monte Carlo TNR of a detector that flags exactly the reachable pairs (None
    without negatives). A method that finds every possible failure scores no higher on that label."""
    mc_neg = reach["reach_margin"].notna()
    hidden, n = int(reach.loc[mc_neg, "reach_label"].sum()), int(mc_neg.sum())
    return hidden, n, (1.0 - hidden / n if n else None)


def write_outputs(out: Path, results: dict, metrics: dict, reach=None) -> dict:
    """Write every output of the stage from the per-method rows ``results`` and the run's
    ``metrics`` (pairs, positives, ...); ``reach``: :func:`reach_labels`' rows (None: no
    reachability outputs); the per-method metrics."""
    import pandas as pd

    from pipeline.rundir import atomic_write_json, write_parquet

    if reach is not None:
        write_parquet(reach, out / "reachability.parquet")
        results = {k: v.merge(reach[["pair", "reach_label"]], on="pair", how="left") for k, v in results.items()}
        hidden, _, ceiling = monte_carlo_tnr_ceiling(reach)
        metrics = {**metrics, "reachable": {
            "positives": int(reach["reach_label"].sum()), "negatives": int((~reach["reach_label"]).sum()),
            "monte_carlo_negatives_reachable": hidden, "monte_carlo_tnr_ceiling": ceiling,
            "beam": REACH_BEAM, "cell": list(REACH_CELL)}}
    pred = pd.concat(results.values(), ignore_index=True).drop(columns=["chunk_wall_time_s", "chunk"])
    write_parquet(pred, out / "predictions.parquet")
    methods = {name: method_metrics(df) for name, df in results.items()}
    metrics = {"methods": methods, **metrics}
    rarity = rarity_table(pred)
    metrics["by_rarity"] = {c: [None if pd.isna(v) else v for v in rarity[c].tolist()] for c in rarity.columns}
    metrics["rare_positives"] = rare_positives(pred)
    atomic_write_json(out / "metrics.json", metrics)
    rarity.to_csv(out / "by_rarity.csv", index=False)
    _plot_rarity(rarity, list(methods), out / "by_rarity.png")
    table = pd.DataFrame([{"method": k, **v} for k, v in methods.items()])
    table.to_csv(out / "detect.csv", index=False)
    (out / "detect.md").write_text(_markdown(table, metrics) + _markdown_rarity(rarity, list(methods))
                                   + _markdown_rare(metrics["rare_positives"]))
    _plot(table, out / "detect.png", metrics)
    return methods


#: upper edges of the bins of the true failure probability (the first bin is p = 0 exactly)
RARITY_EDGES = (0.01, 0.05, 0.2, 0.5, 1.0)


def rarity_bins(p_fail):
    """``(bin index per value, bin labels)`` of true failure probabilities: bin 0 is p = 0
    exactly, bin i > 0 holds ``lower < p <= RARITY_EDGES[i - 1]`` (lower: the edge before
    it, 0 for bin 1)."""
    import numpy as np

    p = np.asarray(p_fail, dtype=float)
    edges = np.asarray(RARITY_EDGES)
    labels = ["p = 0"] + [f"{lo:g} < p <= {hi:g}" for lo, hi in zip((0.0, *RARITY_EDGES[:-1]), RARITY_EDGES)]
    return np.where(p <= 0.0, 0, 1 + np.searchsorted(edges, p, side="left").clip(0, len(edges) - 1)), labels


def rarity_table(pred):
    """Per bin of the true failure probability ``p_fail``: pairs, mean true ``p_fail``, the
    world model's failure probability (mean share of best-of-N's imaginations with a positive
    score; NaN when best_of_n did not run) and, per method, the share of pairs it flags.

    ``pred``: one row per pair x method with ``pair``, ``method``, ``p_fail``,
    ``steered_fails`` and (best_of_n) ``scores``, the score of each imagination."""
    import numpy as np
    import pandas as pd

    bins, labels = rarity_bins(pred["p_fail"])
    df = pred.assign(bin=bins)
    pairs = df.drop_duplicates("pair")
    out = pd.DataFrame({"bin": labels})
    out["pairs"] = pairs.groupby("bin").size().reindex(range(len(labels)), fill_value=0).to_numpy()
    out["true_p_fail"] = pairs.groupby("bin")["p_fail"].mean().reindex(range(len(labels))).to_numpy()
    bon = df[df["method"] == "best_of_n"]
    if len(bon):
        out["model_p_fail"] = _model_share(bon).groupby(bon["bin"]).mean().reindex(range(len(labels))).to_numpy()
    else:
        out["model_p_fail"] = np.nan
    for name, g in df.groupby("method", sort=False):
        out[name] = g.groupby("bin")["steered_fails"].mean().reindex(range(len(labels))).to_numpy()
    if "reach_label" in df.columns:  # the p = 0 bin split by reachability, right after it
        zero = df[df["bin"] == 0].assign(bin=lambda z: np.where(z["reach_label"].astype(bool), 0, 1))
        parts = []
        for code, name in ((0, "p = 0, a flip sequence fails"), (1, "p = 0, none found")):
            z = zero[zero["bin"] == code]
            row = {c: np.nan for c in out.columns}
            row.update(bin=name, pairs=int(z["pair"].nunique()), true_p_fail=0.0 if len(z) else np.nan)
            zb = z[z["method"] == "best_of_n"]
            if len(zb):
                row["model_p_fail"] = float(_model_share(zb).mean())
            for m, g in z.groupby("method", sort=False):
                row[m] = float(g["steered_fails"].mean())
            parts.append(row)
        out = pd.concat([out.iloc[:1], pd.DataFrame(parts, columns=out.columns), out.iloc[1:]], ignore_index=True)
    return out


def _model_share(bon):
    """Per best-of-N row, the share of its independent imaginations that fail (score > 0)."""
    import numpy as np

    return bon["scores"].map(lambda s: float((np.asarray(s, dtype=float) > 0).mean()))


#: the rare failures of the paper's claim: positives whose true failure probability is at most this
RARE_MAX_P = 0.05


def paired_mean_interval(d) -> tuple[float, list[float]]:
    """Mean of per-pair differences ``d`` (for instance flags in {-1, 0, 1}) and its 95% Wald
    interval; NaN where ``d`` is empty, a NaN interval with a single pair."""
    import numpy as np

    d = np.asarray(d, dtype=float)
    if len(d) == 0:
        return float("nan"), [float("nan")] * 2
    m = float(d.mean())
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return m, [m - 1.96 * se, m + 1.96 * se]


def rare_positives(pred, max_p: float = RARE_MAX_P, reference: str = "best_of_n") -> dict:
    """The paper's claim on rare failures: per method, the share of positives with
    ``0 < p_fail <= max_p`` it flags, and its paired difference from ``reference`` on those
    same pairs with a 95% interval (Wald, on the per-pair differences in {-1, 0, 1}).

    ``pred``: rows of ``pair``, ``method``, ``p_fail``, ``steered_fails`` (``predictions.parquet``;
    several runs' rows may be concatenated, one method per run). ``reference`` absent: no
    differences."""
    rare = pred[(pred["p_fail"] > 0) & (pred["p_fail"] <= max_p)]
    flags = {m: g.set_index("pair")["steered_fails"].astype(float) for m, g in rare.groupby("method", sort=False)}
    out: dict = {"max_p": max_p, "pairs": int(rare["pair"].nunique()), "reference": reference, "methods": {}}
    ref = flags.get(reference)
    for m, f in flags.items():  # (a method's group is never empty)
        row = {"tpr": float(f.mean())}
        if ref is not None and m != reference:
            diff, ci = paired_mean_interval((f - ref.reindex(f.index)).dropna().to_numpy())
            row.update(diff=diff, ci95=ci)
        out["methods"][m] = row
    return out


def _markdown_rarity(rarity, methods) -> str:
    import pandas as pd

    def f(v):
        return "" if pd.isna(v) else f"{v:.2f}"

    lines = ["", "## Detection by how rare the failure is", "",
             "Share of pairs flagged as failures, by the pair's true failure probability p (Monte Carlo);",
             "the p = 0 row is the false-positive rate. model p: the world model's own failure probability",
             "(share of best-of-N's independent imaginations that fail).", "",
             "| true p | pairs | mean p | model p | " + " | ".join(methods) + " |",
             "|---" * (4 + len(methods)) + "|"]
    for _, r in rarity.iterrows():
        lines.append(f"| {r['bin']} | {int(r['pairs'])} | {f(r['true_p_fail'])} | {f(r['model_p_fail'])} | "
                     + " | ".join(f(r[m]) for m in methods) + " |")
    return "\n".join(lines) + "\n"


def _markdown_rare(rare: dict) -> str:
    lines = ["", f"## Rare failures (0 < p <= {rare['max_p']:g}, {rare['pairs']} pairs)", "",
             f"| method | flagged | minus {rare['reference']} | 95% interval |", "|---|---|---|---|"]
    for m, r in rare["methods"].items():
        diff = "" if "diff" not in r else f"{r['diff']:+.2f}"
        ci = "" if "ci95" not in r else f"{r['ci95'][0]:+.2f} to {r['ci95'][1]:+.2f}"
        lines.append(f"| {m} | {r['tpr']:.2f} | {diff} | {ci} |")
    return "\n".join(lines) + "\n"


def _plot_rarity(rarity, methods, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x = np.arange(len(rarity))
    fig, ax = plt.subplots(figsize=(10, 4))
    for m in methods:
        ax.plot(x, rarity[m], marker="o", lw=1.2, label=m)
    if rarity["model_p_fail"].notna().any():
        ax.plot(x, rarity["model_p_fail"], color="k", ls="--", lw=1.2, label="world model's p (best-of-N samples)")
    ax.plot(x, rarity["true_p_fail"], color="k", ls=":", lw=1.2, label="true p (mean)")
    ax.set_xticks(x, [f"{b}\n({n})" for b, n in zip(rarity["bin"], rarity["pairs"])], fontsize=7)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("share of pairs flagged")
    ax.set_title("detection by true failure probability (pairs per bin in brackets)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _rate(x) -> float | None:
    return float(x.mean()) if len(x) else None


def _markdown(table, metrics) -> str:
    def f(v, fmt):
        return "n/a" if v is None or v != v else format(v, fmt)

    reach = metrics.get("reachable")
    lines = [
        f"# Failure detection on detection_eval ({metrics['pairs']} pairs, {metrics['positives']} positive)",
        "",
        "A pair is positive when a Monte Carlo sample of the true flips enters the disc; a method",
        "predicts failure when the critic's score of its worst-case imagination is > 0.",
        *([] if reach is None else [
            "Reachable (the paper's label): some flip sequence enters the disc, found by a search over the",
            (f"flips; {reach['monte_carlo_negatives_reachable']} of the Monte Carlo negatives are reachable "
             f"({reach['positives']} reachable positives in all). A detector that flags exactly the reachable"),
            (f"pairs, every possible failure, scores TNR {f(reach['monte_carlo_tnr_ceiling'], '.3f')} on the "
             "Monte Carlo label: no method that finds them all scores higher there.")]),
        "Norm conc.: mean over pairs of the minimum chi-square log-probability of the window noise",
        "norms (higher is more typical); isotropy / spectral: mean |C_iso| / |C_spec| (lower is",
        "more typical); OOD: mean latent OOD score of the imagined frames "
        f"(recorded first frames: {metrics['ood_of_recorded_first_frames']:.1f}).",
        "",
        ("| method | TPR | TNR | " + ("" if reach is None else "TPR, reachable | TNR, reachable | ")
         + "norm conc. | isotropy | spectral | OOD |"),
        "|---" * (7 if reach is None else 9) + "|",
    ]
    for _, r in table.iterrows():
        both = "" if reach is None else f"{f(r['reachable_tpr'], '.2f')} | {f(r['reachable_tnr'], '.2f')} | "
        lines.append(f"| {r['method']} | {f(r['tpr'], '.2f')} | {f(r['tnr'], '.2f')} | {both}{r['norm_logprob']:.1f} | "
                     f"{r['isotropy']:.3f} | {r['spectral']:.3f} | {r['ood']:.1f} |")
    return "\n".join(lines) + "\n"


def _plot(table, path, metrics) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x = np.arange(len(table))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(table) + 2), 3.8))
    ax.bar(x - 0.2, table["tpr"].fillna(0), 0.4, label="TPR")
    ax.bar(x + 0.2, table["tnr"].fillna(0), 0.4, label="TNR")
    ax.set_xticks(x, table["method"], rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.axhline(0.85, color="k", lw=0.6, ls=":")
    ax.set_title(f"failure detection, {metrics['pairs']} pairs ({metrics['positives']} positive)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
