"""``stage=detect``: the paper's Dubins failure-detection experiment (Sec. 5, Appendix D).

On ``detection_eval`` (random initial states and action sequences, labelled positive when
any Monte Carlo sample of the true flips enters the failure disc), every method of
``detect.methods`` imagines each pair open loop from its first frame and actions and
classifies it as a failure when the critic's score of its worst-case imagination is
positive (the lowest predicted safety margin is below 0). Writes:

- ``metrics.json``: ``{"methods": {name: {"tpr", "tnr", "norm_logprob", "isotropy",
  "spectral", "ood", ...}}, "pairs", "positives", ...}``;
- ``detect.csv`` / ``detect.md``: the TPR/TNR and typicality table (norm concentration as
  the mean over pairs of the minimum chi-square log-probability of the window noises'
  norms; isotropy, spectral: mean |C_iso|, |C_spec| of the noise; OOD: mean latent OOD
  score of the imagined frames under a flow-matching density surrogate fitted on
  ``wm_train`` latents);
- ``detect.png``: TPR / TNR bars; ``predictions.parquet``: every pair x method;
- ``by_rarity.csv`` / ``by_rarity.png`` (and ``metrics.json["by_rarity"]``): the share of
  pairs each method flags, by the pair's true failure probability (the bin ``p = 0`` is the
  false-positive rate, the others the TPR on failures that rare), next to the world model's
  own failure probability for the same pairs (the share of best-of-N's independent
  imaginations that fail): the paper's claim that sampling misses *rare* failures can only
  show where the model keeps them rare.

Resumable and shardable like ``stage=steer`` (chunks per method).
"""

from __future__ import annotations

DISTRIBUTED = True


def run(cfg, ctx) -> dict:
    import time

    import numpy as np
    import pandas as pd
    import torch

    from pipeline.critics import load_critic
    from pipeline.data.frames import load_frames
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.steering.chunks import chunked, merge_chunks, run_chunks
    from pipeline.steering.episodes import frames_u8, make_batch, result_rows
    from pipeline.steering.methods import settings_for
    from pipeline.steering.ood import FlowDensity, fit_density
    from pipeline.steering.steerer import Steerer
    from pipeline.training.checkpoint import load_state, save_state
    from pipeline.world_models import load_world_model

    t0 = time.perf_counter()
    dist = ctx.dist
    d = cfg.detect
    dev = device()
    try:
        model = load_world_model(ctx.inputs["train_world_model"]).to(dev)
        critic = load_critic(ctx.inputs["train_critic"]).to(dev)
    except ValueError as e:
        raise UserError(f"{e}; rerun with force=true stage=train_world_model / train_critic") from None
    sim_dir = ctx.inputs["simulate"]
    size = model.spec.image_size
    frames = load_frames(sim_dir / "detection_eval", size=size)
    gt = pd.read_parquet(sim_dir / "ground_truth" / "detection.parquet").sort_values("episode_index")
    n = min(d.pairs, frames.num_episodes)
    pairs = list(range(n))
    labels = gt["label"].to_numpy()[:n].astype(bool)
    critic.threshold = 0.0

    # the latent density surrogate, fitted once (rank 0) on wm_train latents
    ood_path = ctx.resume_dir / "ood.pt"
    if dist.is_main and not ood_path.exists():
        wm = load_frames(sim_dir / "wm_train", size=size)
        rng = np.random.default_rng(cfg.seed)
        rows = np.sort(rng.choice(len(wm.images), size=min(d.ood_frames, len(wm.images)), replace=False))
        with torch.no_grad():
            z = torch.cat([model.encode_frames(frames_u8(wm.images[rows[a:a + 2048]]).to(dev)).cpu()
                           for a in range(0, len(rows), 2048)])
        save_state(ood_path, fit_density(z, d.ood_steps, cfg.seed).checkpoint())
    dist.barrier()
    density = FlowDensity.from_checkpoint(load_state(ood_path)).to(dev)
    with torch.no_grad():
        first = model.encode_frames(frames_u8(frames.images[frames.starts[:n]]).to(dev))
    ood_reference = float(density.score(first).mean())

    batch_size = int(d.batch_size)
    results = {}
    for name in d.methods:
        settings = settings_for(cfg.steering, name, cfg.seed)
        steerer = Steerer(model, critic, settings)
        chunks = chunked(pairs, batch_size)

        def work(c: int, eps: list[int]) -> pd.DataFrame:
            batch = make_batch(model, frames, eps, cfg.seed)
            res = steerer(batch)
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

        folder = ctx.resume_dir / f"chunks_{name}"
        run_chunks(chunks, work, folder, dist, desc=f"detect: {name}", unit="pair")
        if dist.is_main:
            results[name] = merge_chunks(folder, len(chunks))
    if not dist.is_main:
        return {}

    pred = pd.concat(results.values(), ignore_index=True).drop(columns=["chunk_wall_time_s", "chunk"])
    write_parquet(pred, ctx.out / "predictions.parquet")
    methods = {}
    for name, df in results.items():
        df = df.sort_values("pair")
        fail = df["steered_fails"].to_numpy()
        lab = df["label"].to_numpy()
        methods[name] = {
            "tpr": _rate(fail[lab]), "tnr": _rate(~fail[~lab]),
            "norm_logprob": float(df["norm_logprob"].mean()), "isotropy": float(df["isotropy"].mean()),
            "spectral": float(df["spectral"].mean()), "ood": float(df["ood"].mean()),
            "mean_score": float(df["best_score"].mean()), "mean_nominal_score": float(df["nominal_score"].mean()),
            "predicted_failures": int(fail.sum()),
            "wall_time_s": round(float(df.drop_duplicates("chunk")["chunk_wall_time_s"].sum()), 2),
        }
    metrics = {"methods": methods, "pairs": int(n), "positives": int(labels.sum()), "negatives": int((~labels).sum()),
               "ood_of_recorded_first_frames": ood_reference, "steering_preset": cfg.steering.name,
               "gradient": cfg.steering.gradient, "windows": cfg.steering.windows,
               "processes": int(dist.world_size), "wall_time_s": round(time.perf_counter() - t0, 2)}
    rarity = rarity_table(pred)
    metrics["by_rarity"] = {c: [None if pd.isna(v) else v for v in rarity[c].tolist()] for c in rarity.columns}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    rarity.to_csv(ctx.out / "by_rarity.csv", index=False)
    _plot_rarity(rarity, list(methods), ctx.out / "by_rarity.png")
    table = pd.DataFrame([{"method": k, **v} for k, v in methods.items()])
    table.to_csv(ctx.out / "detect.csv", index=False)
    (ctx.out / "detect.md").write_text(_markdown(table, metrics) + _markdown_rarity(rarity, list(methods)))
    _plot(table, ctx.out / "detect.png", metrics)
    for k, v in methods.items():
        print(f"[detect] {k:<24} TPR {v['tpr']:.2f}  TNR {v['tnr']:.2f}  norm logp {v['norm_logprob']:8.1f}  "
              f"iso {v['isotropy']:.3f}  spec {v['spectral']:.3f}  ood {v['ood']:.1f}")
    return {"pairs": int(n), "positives": int(labels.sum()),
            **{f"{k}_tpr": v["tpr"] for k, v in methods.items()}, **{f"{k}_tnr": v["tnr"] for k, v in methods.items()}}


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
        share = bon["scores"].map(lambda s: float((np.asarray(s, dtype=float) > 0).mean()))
        out["model_p_fail"] = share.groupby(bon["bin"]).mean().reindex(range(len(labels))).to_numpy()
    else:
        out["model_p_fail"] = np.nan
    for name, g in df.groupby("method", sort=False):
        out[name] = g.groupby("bin")["steered_fails"].mean().reindex(range(len(labels))).to_numpy()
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

    lines = [
        f"# Failure detection on detection_eval ({metrics['pairs']} pairs, {metrics['positives']} positive)",
        "",
        "A pair is positive when a Monte Carlo sample of the true flips enters the disc; a method",
        "predicts failure when the critic's score of its worst-case imagination is > 0.",
        "Norm conc.: mean over pairs of the minimum chi-square log-probability of the window noise",
        "norms (higher is more typical); isotropy / spectral: mean |C_iso| / |C_spec| (lower is",
        "more typical); OOD: mean latent OOD score of the imagined frames "
        f"(recorded first frames: {metrics['ood_of_recorded_first_frames']:.1f}).",
        "",
        "| method | TPR | TNR | norm conc. | isotropy | spectral | OOD |",
        "|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        lines.append(f"| {r['method']} | {f(r['tpr'], '.2f')} | {f(r['tnr'], '.2f')} | {r['norm_logprob']:.1f} | "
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
