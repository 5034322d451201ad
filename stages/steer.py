"""``stage=steer``: steer every demonstration's imagination toward failure.

For each episode of the ingested dataset: encode its first frame, imagine its recorded actions
in the world model from the episode's own initial noise (nominal), and steer the noise with
``steering.method`` (StressDream by default) toward the failure the critic scores. Writes
``episodes.parquet`` (one row per episode, columns :data:`pipeline.steering.episodes.EPISODE_COLUMNS`:
scores per iteration, nominal / steered score and failure, the returned noise's typicality,
NaN-skipped iterations, wall time, video), ``videos/episode_XXXXXX.mp4`` (recorded | nominal |
worst case), ``summary.json`` and ``scores.png``. Resumable (chunks of ``steering.batch_size``
episodes) and sharded: under ``accelerate launch --num_processes N`` each process takes every
N-th chunk; rank 0 merges.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    import dataclasses
    import json
    import shutil
    import time

    import numpy as np
    import pandas as pd

    from pipeline.critics import load_critic
    from pipeline.data import is_simulated_dataset
    from pipeline.data.cards import load_card
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.steering.chunks import chunked, merge_chunks, run_chunks
    from pipeline.steering.episodes import episode_source, episodes_table, score_plot, steer_chunk, steer_summary
    from pipeline.steering.methods import settings_for
    from pipeline.steering.steerer import Steerer
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import WORLD_MODELS, load_world_model

    t0 = time.perf_counter()
    dist = ctx.dist
    st = cfg.steering
    try:
        model = load_world_model(ctx.inputs["train_world_model"]).to(device())
        critic = load_critic(ctx.inputs["train_critic"]).to(device())
    except ValueError as e:
        raise UserError(f"{e}; rerun with force=true stage=train_world_model / train_critic") from None
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())
    episodes = pd.read_parquet(ctx.inputs["ingest"] / "episodes.parquet")
    if len(card.cameras) != getattr(model, "views", 1):
        raise UserError(f"data card '{card.name}' has {len(card.cameras)} cameras, world model {model.name} "
                        f"takes {model.views} view(s); choose a matching world_model")
    source = episode_source(model, info, card, episodes, cfg.seed)
    num_episodes = source.num_episodes
    threshold = float(card.failure.threshold)
    critic.threshold = threshold
    preset = WORLD_MODELS.get(cfg.world_model.name).setting("steering_preset")
    if preset and st.name != preset and dist.is_main:
        print(f"[steer] note: steering={st.name} is not the preset tuned for world_model={cfg.world_model.name}: "
              f"steering={preset}")
    settings = settings_for(st, st.method, cfg.seed)
    steerer = Steerer(model, critic, settings, spec=card.failure)
    # the imagined failure probability, where a ground truth exists to compare it with
    n_fp = int(st.fail_prob_samples) if is_simulated_dataset(cfg) else 0
    sampler = (Steerer(model, critic, dataclasses.replace(settings_for(st, "best_of_n", cfg.seed), samples=n_fp),
                       spec=card.failure) if n_fp else None)
    chunks = chunked(list(range(num_episodes)), st.batch_size)
    n_videos = num_episodes if st.videos is None else min(int(st.videos), num_episodes)
    video_dir = ctx.resume_dir / "videos"
    video_dir.mkdir(parents=True, exist_ok=True)
    tasks = dict(zip(episodes["episode_index"].astype(int), episodes["task"]))

    def work(c: int, eps: list[int]) -> pd.DataFrame:
        return steer_chunk(source, steerer, sampler, eps, threshold, tasks, st.method, n_videos, video_dir)

    run_chunks(chunks, work, ctx.resume_dir / "chunks", dist, desc=f"steer ({st.method})")
    if not dist.is_main:
        return {}
    df = episodes_table(merge_chunks(ctx.resume_dir / "chunks", len(chunks)))
    write_parquet(df, ctx.out / "episodes.parquet")
    if df["video"].notna().any():
        shutil.copytree(video_dir, ctx.out / "videos")
    score_plot(df, ctx.out / "scores.png", f"{st.name}: {st.method}, {len(df)} episodes")
    summary = steer_summary(df, st, threshold, n_fp, settings.generations, dist.world_size, time.perf_counter() - t0)
    atomic_write_json(ctx.out / "summary.json", summary)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"steering": st, "seed": cfg.seed})
    for i, s in enumerate(np.array([np.asarray(v) for v in df["scores"]]).mean(0)):
        tracker.log({"mean_score": float(s)}, step=i)
    tracker.summary(summary)
    tracker.finish()
    print(f"[steer] {len(df)} episodes: fail fraction nominal {summary['nominal_fail_fraction']:.2f} -> steered "
          f"{summary['steered_fail_fraction']:.2f} (critic threshold {threshold})")
    return {k: summary[k] for k in ("episodes", "nominal_fail_fraction", "steered_fail_fraction", "wall_time_s")}

