"""``stage=detect``: the paper's Dubins failure-detection experiment (Sec. 5, Appendix D),
:mod:`pipeline.detection`: every method of ``detect.methods`` on the ``detection_eval`` pairs,
TPR / TNR against the Monte Carlo labels and against the paper's reachability labels, the
typicality table and detection by rarity (``metrics.json``, ``detect.csv`` / ``.md`` / ``.png``,
``predictions.parquet``, ``reachability.parquet``, ``by_rarity.csv`` / ``.png``). Resumable and shardable like ``stage=steer`` (chunks per method).
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    import time

    import pandas as pd
    import torch

    from pipeline import detection
    from pipeline.critics import load_critic
    from pipeline.data.frames import load_frames
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.steering.chunks import chunked, merge_chunks, run_chunks
    from pipeline.steering.episodes import frames_u8
    from pipeline.steering.methods import settings_for
    from pipeline.steering.steerer import Steerer
    from pipeline.world_models import load_world_model

    t0 = time.perf_counter()
    dist, d, dev = ctx.dist, cfg.detect, device()
    try:
        model = load_world_model(ctx.inputs["train_world_model"]).to(dev)
        critic = load_critic(ctx.inputs["train_critic"]).to(dev)
    except ValueError as e:
        raise UserError(f"{e}; rerun with force=true stage=train_world_model / train_critic") from None
    sim_dir = ctx.inputs["simulate"]
    frames = load_frames(sim_dir / "detection_eval", size=model.spec.image_size)
    gt = pd.read_parquet(sim_dir / "ground_truth" / "detection.parquet").sort_values("episode_index")
    n = min(d.pairs, frames.num_episodes)
    if d.pairs > n and dist.is_main:
        print(f"[detect] detect.pairs={d.pairs} but simulate wrote {n} detection_eval pairs: classifying {n}; "
              f"simulate.detection_pairs={d.pairs} simulates more (the world model, which evaluates on them, retrains)")
    labels = gt["label"].to_numpy()[:n].astype(bool)
    critic.threshold = 0.0
    density = detection.ood_density(model, sim_dir, ctx.resume_dir / "ood.pt", d, cfg.seed, dist, dev)
    with torch.no_grad():
        first = model.encode_frames(frames_u8(frames.images[frames.starts[:n]]).to(dev))
    ood_reference = float(density.score(first).mean())

    results = {}
    for name in d.methods:
        steerer = Steerer(model, critic, settings_for(cfg.steering, name, cfg.seed))
        chunks = chunked(list(range(n)), int(d.batch_size))

        def work(c: int, eps: list[int]) -> pd.DataFrame:
            return detection.pair_rows(model, steerer, density, frames, eps, cfg.seed, name, labels, gt)

        folder = ctx.resume_dir / f"chunks_{name}"
        run_chunks(chunks, work, folder, dist, desc=f"detect: {name}", unit="pair")
        if dist.is_main:
            results[name] = merge_chunks(folder, len(chunks))
    if not dist.is_main:
        return {}
    reach = detection.reach_labels(frames, gt, n, cfg.sim)
    methods = detection.write_outputs(ctx.out, results, {
        "pairs": int(n), "positives": int(labels.sum()), "negatives": int((~labels).sum()),
        "ood_of_recorded_first_frames": ood_reference, "steering_preset": cfg.steering.name,
        "gradient": cfg.steering.gradient, "windows": cfg.steering.windows,
        "processes": int(dist.world_size), "wall_time_s": round(time.perf_counter() - t0, 2)}, reach=reach)
    def f(x):
        return "n/a" if x is None else f"{x:.2f}"

    for k, v in methods.items():
        print(f"[detect] {k:<24} TPR {f(v['tpr'])}  TNR {f(v['tnr'])}  (reachable: {f(v['reachable_tpr'])} / "
              f"{f(v['reachable_tnr'])})  norm logp {v['norm_logprob']:8.1f}  "
              f"iso {v['isotropy']:.3f}  spec {v['spectral']:.3f}  ood {v['ood']:.1f}")
    hidden, negatives, ceiling = detection.monte_carlo_tnr_ceiling(reach)
    if ceiling is not None:
        print(f"[detect] {hidden} of the {negatives} Monte Carlo negatives can fail by some flip sequence: a detector "
              f"that finds every possible failure scores Monte Carlo TNR {ceiling:.2f} at most")
    return {"pairs": int(n), "positives": int(labels.sum()),
            **{f"{k}_tpr": v["tpr"] for k, v in methods.items()}, **{f"{k}_tnr": v["tnr"] for k, v in methods.items()}}
