"""``stage=steer``: steer every demonstration's imagination toward failure.

For each episode of the ingested dataset: encode its first frame, imagine its recorded
actions in the world model from the episode's own initial noise (nominal), and steer the
noise with ``steering.method`` (StressDream by default) toward the failure the critic
scores. Writes:

- ``episodes.parquet``: one row per episode: episode_index, task, length (imagined
  frames), method, seed, windows, nominal_score, best_score, scores (critic score per
  iteration), nominal_fails / steered_fails (score above the critic's threshold), the
  typicality of the returned noise (norm_logprob: minimum over windows of the chi-square
  log-density of ||eps||^2; norm, isotropy, spectral: mean |C_norm|, |C_iso|, |C_spec|),
  skipped_iterations (steps skipped because the critic gradient or the noise held a NaN/inf:
  the noise stays, the run goes on), wall_time_s, video;
- ``videos/episode_XXXXXX.mp4``: recorded | nominal | worst case, side by side;
- ``summary.json`` and ``scores.png`` (score per iteration, nominal vs steered histogram).

Resumable (chunks of ``steering.batch_size`` episodes in ``<run_dir>/.steer.resume/``) and
sharded: ``accelerate launch --num_processes N -m pipeline run stage=steer`` gives each
process every N-th chunk; rank 0 merges.
"""

from __future__ import annotations

DISTRIBUTED = True


def run(cfg, ctx) -> dict:
    import json
    import shutil
    import time

    import numpy as np
    import pandas as pd

    from pipeline.critics import load_critic
    from pipeline.data.cards import load_card
    from pipeline.data.frames import load_frames
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.steering.chunks import chunked, merge_chunks, run_chunks
    from pipeline.steering.episodes import (make_batch, nominal_fail_probability, result_rows, score_plot,
                                            write_side_by_side)
    from pipeline.steering.methods import settings_for
    from pipeline.steering.steerer import Steerer
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import load_world_model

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
    fps = int(info.get("fps") or 20)
    if model.name == "ctrl_world":  # three cameras, read a chunk of episodes at a time
        from pipeline.steering.multiview import MultiViewEpisodes

        source = MultiViewEpisodes(model, info["root"], card, episodes, cfg.seed)
        ids, num_episodes = source.ids, source.num_episodes
        fps = int(card.world_model_fps or fps)

        def batch_of(eps):
            return source.batch(eps)

        def video_of(path, e, res, i):
            source.write_side_by_side(path, e, res, i, fps=fps)
    else:
        image_key = next(iter(card.cameras))
        frames = load_frames(info["root"], image_key=image_key, state_key=card.state_keys[0],
                             action_key=card.action_keys[0], size=model.spec.image_size)
        ids, num_episodes = frames_episode_ids(frames), frames.num_episodes

        def batch_of(eps):
            return make_batch(model, frames, eps, cfg.seed, ids)

        def video_of(path, e, res, i):
            write_side_by_side(path, model, frames, e, res, i, fps=fps)
    threshold = float(card.failure.threshold)
    critic.threshold = threshold
    if model.name == "ctrl_world" and st.name == "stressdream" and dist.is_main:
        print("[steer] note: steering=stressdream holds the paper's Dubins hyperparameters; its Ctrl-World preset "
              "is steering=stressdream_ctrl_world (beta 100, k 240, 1,000 permutations)")
    settings = settings_for(st, st.method, cfg.seed)
    steerer = Steerer(model, critic, settings, spec=card.failure)
    import dataclasses

    from pipeline.data import is_simulated_dataset

    # the imagined failure probability, where a ground truth exists to compare it with
    n_fp = int(st.fail_prob_samples) if is_simulated_dataset(cfg) else 0
    sampler = (Steerer(model, critic, dataclasses.replace(settings_for(st, "best_of_n", cfg.seed), samples=n_fp),
                       spec=card.failure) if n_fp else None)
    order = list(range(num_episodes))
    chunks = chunked(order, st.batch_size)
    n_videos = len(order) if st.videos is None else min(int(st.videos), len(order))
    video_dir = ctx.resume_dir / "videos"
    video_dir.mkdir(parents=True, exist_ok=True)
    tasks = dict(zip(episodes["episode_index"].astype(int), episodes["task"]))

    def work(c: int, eps: list[int]) -> pd.DataFrame:
        batch = batch_of(eps)
        res = steerer(batch)
        rows = result_rows(res, threshold)
        fail_prob = nominal_fail_probability(sampler, batch, threshold) if sampler is not None else None
        for i, (e, row) in enumerate(zip(eps, rows)):
            row.update(episode_index=int(ids[e]), task=tasks.get(int(ids[e]), ""), length=int(res.lengths[i]),
                       method=st.method, video=None,
                       nominal_fail_prob=None if fail_prob is None else float(fail_prob[i]))
            if e < n_videos:
                name = f"episode_{int(ids[e]):06d}.mp4"
                video_of(video_dir / name, e, res, i)
                row["video"] = f"videos/{name}"
        return pd.DataFrame(rows)

    run_chunks(chunks, work, ctx.resume_dir / "chunks", dist, desc=f"steer ({st.method})")
    if not dist.is_main:
        return {}
    df = merge_chunks(ctx.resume_dir / "chunks", len(chunks))
    df["wall_time_s"] = df["chunk_wall_time_s"] / df.groupby("chunk")["chunk"].transform("size")
    df = df.drop(columns=["chunk_wall_time_s"]).sort_values("episode_index").reset_index(drop=True)
    cols = ["episode_index", "task", "length", "method", "seed", "windows", "nominal_score", "best_score", "scores",
            "nominal_fails", "steered_fails", "norm_logprob", "norm", "isotropy", "spectral", "skipped_iterations",
            "wall_time_s", "video", "chunk", "nominal_fail_prob"]
    df = df[cols]
    write_parquet(df, ctx.out / "episodes.parquet")
    if df["video"].notna().any():
        shutil.copytree(video_dir, ctx.out / "videos")
    score_plot(df, ctx.out / "scores.png", f"{st.name}: {st.method}, {len(df)} episodes")
    summary = {
        "episodes": len(df),
        "method": st.method,
        "preset": st.name,
        "threshold": threshold,
        "nominal_fail_fraction": float(df["nominal_fails"].mean()),
        "fail_prob_samples": n_fp,
        "steered_fail_fraction": float(df["steered_fails"].mean()),
        "mean_nominal_score": float(df["nominal_score"].mean()),
        "mean_best_score": float(df["best_score"].mean()),
        "mean_norm_logprob": float(df["norm_logprob"].mean()),
        "skipped_iterations": int(df["skipped_iterations"].sum()),  # NaN/inf gradient or noise: step skipped
        "generations_per_window": int(settings.generations),
        "processes": int(dist.world_size),
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    atomic_write_json(ctx.out / "summary.json", summary)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"steering": st, "seed": cfg.seed})
    for i, s in enumerate(np.array([np.asarray(v) for v in df["scores"]]).mean(0)):
        tracker.log({"mean_score": float(s)}, step=i)
    tracker.summary(summary)
    tracker.finish()
    print(f"[steer] {len(df)} episodes: fail fraction nominal {summary['nominal_fail_fraction']:.2f} -> steered "
          f"{summary['steered_fail_fraction']:.2f} (critic threshold {threshold})")
    return {k: summary[k] for k in ("episodes", "nominal_fail_fraction", "steered_fail_fraction", "wall_time_s")}


def frames_episode_ids(frames):
    """The dataset's episode_index of each episode of ``frames`` (in order)."""
    return frames.episode_index[frames.starts]

