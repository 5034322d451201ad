"""``stage=ingest``: check a LeRobot v3.0 dataset against its data card; write the episode manifest.

Outputs: ``episodes.parquet`` (episode_index, length, dataset_from_index,
dataset_to_index, task) and ``dataset.json`` (where the dataset is, its card, fps,
features). The dataset is only read.
"""

from __future__ import annotations


from pipeline.data.cards import card_summary, load_card
from pipeline.rundir import atomic_write_json, write_parquet


def dataset_root(cfg, ctx):
    """The dataset this run labels: ``dataset.root``, or the simulated demos."""
    if cfg.dataset.root is not None:
        return cfg.dataset.root
    if cfg.dataset.repo_id is not None:
        return _download(cfg.dataset.repo_id)
    return ctx.inputs["simulate"] / "demos"


def _download(repo_id: str):
    import os

    from pipeline.errors import UserError

    if os.environ.get("HF_HUB_OFFLINE") == "1":
        raise UserError(
            f"dataset.repo_id={repo_id} needs the hub but HF_HUB_OFFLINE=1; download it first and pass dataset.root=PATH"
        )
    from huggingface_hub import snapshot_download

    try:
        return snapshot_download(repo_id, repo_type="dataset")
    except Exception as e:
        raise UserError(f"could not download dataset {repo_id} ({type(e).__name__}); check the id or pass dataset.root=PATH") from None


def run(cfg, ctx) -> dict:
    from pipeline.data.ingest import ingest

    card = load_card(cfg.dataset.card)
    root = dataset_root(cfg, ctx)
    ds = ingest(root, cfg.dataset.repo_id, card, min_frames=cfg.world_model.window + 1)
    write_parquet(ds.episodes, ctx.out / "episodes.parquet")
    atomic_write_json(
        ctx.out / "dataset.json",
        {
            "root": str(ds.root),
            "repo_id": ds.repo_id,
            "fps": ds.info.get("fps"),
            "total_episodes": int(len(ds.episodes)),
            "total_frames": int(ds.episodes["length"].sum()),
            "features": ds.info["features"],
            "card": card_summary(card),
        },
    )
    return {"episodes": int(len(ds.episodes)), "frames": int(ds.episodes["length"].sum()), "card": card.name}
