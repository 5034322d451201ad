"""Validate a LeRobot v3.0 dataset against its data card and build the episode manifest.

Every problem is a :class:`UserError` with one line naming the problem and the fix;
nothing is written and the dataset is only read.
"""

from __future__ import annotations

import json
import logging
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.data.cards import DataCard
from pipeline.errors import UserError, suggest

SUPPORTED_VERSION = "v3.0"


@dataclass
class IngestedDataset:
    root: Path
    repo_id: str
    info: dict
    episodes: pd.DataFrame  # episode_index, length, dataset_from_index, dataset_to_index, task


def _read_info(root: Path) -> dict:
    info_path = root / "meta" / "info.json"
    if not root.exists():
        raise UserError(f"dataset.root={root} does not exist; point dataset.root at a LeRobot v3.0 dataset folder")
    if not info_path.is_file():
        raise UserError(
            f"dataset.root={root} is not a LeRobot dataset (no meta/info.json); "
            "point dataset.root at the folder that holds meta/ and data/"
        )
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{info_path} is corrupt ({type(e).__name__}); restore the dataset from its source") from None
    if not isinstance(info, dict) or "features" not in info:
        raise UserError(f"{info_path} has no 'features'; restore the dataset from its source")
    version = info.get("codebase_version")
    if version != SUPPORTED_VERSION:
        raise UserError(
            f"dataset {root} is LeRobot format {version!r}, this tool reads {SUPPORTED_VERSION}; convert it with "
            "`python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=... --root=...`"
        )
    return info


def _feature_dim(feat: dict) -> int:
    return int(np.prod(feat.get("shape", [1])))


def _check_card_keys(info: dict, card: DataCard, root: Path) -> None:
    feats = info["features"]
    avail = sorted(feats)
    for key in card.cameras:
        if key not in feats:
            raise UserError(
                f"camera key '{key}' of data card '{card.name}' is not in dataset {root} ({suggest(key, [k for k in avail if feats[k].get('dtype') in ('image', 'video')])}); "
                "fix the card's 'cameras' mapping"
            )
        if feats[key].get("dtype") not in ("image", "video"):
            raise UserError(f"'{key}' in dataset {root} is {feats[key].get('dtype')}, not an image or video; fix the card's 'cameras'")
    for group, keys, want in (("state", card.state_keys, card.state_dim), ("action", card.action_keys, card.action_dim)):
        for key in keys:
            if key not in feats:
                raise UserError(
                    f"{group} key '{key}' of data card '{card.name}' is not in dataset {root} ({suggest(key, avail)}); "
                    f"fix the card's '{group}_keys'"
                )
        got = sum(_feature_dim(feats[k]) for k in keys)
        if got != want:
            raise UserError(
                f"{group} dimension of dataset {root} is {got} ({' + '.join(keys)}), data card '{card.name}' says "
                f"{want}; fix '{group}_dim' in the card or choose the card of this dataset"
            )


def _check_values(ds, card: DataCard, root: Path) -> None:
    keys = list(dict.fromkeys(card.state_keys + card.action_keys))
    cols = ds.hf_dataset.select_columns(keys + ["episode_index"]).with_format("numpy")
    data = cols[:]
    for key in keys:
        arr = np.asarray(data[key], dtype=np.float64)
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.flatnonzero(bad.reshape(len(arr), -1).any(axis=1))
            eps = sorted({int(e) for e in np.asarray(data["episode_index"])[rows][:1000]})
            raise UserError(
                f"'{key}' has {int(bad.sum())} NaN/inf values in dataset {root} (episodes {eps[:5]}"
                f"{'...' if len(eps) > 5 else ''}); clean or drop those episodes first"
            )


def _episode_table(ds, root: Path) -> pd.DataFrame:
    eps = ds.meta.episodes
    if eps is None or len(eps) == 0:
        raise UserError(f"dataset {root} has no episodes; record at least one episode")
    df = eps.select_columns(["episode_index", "length", "dataset_from_index", "dataset_to_index", "tasks"]).to_pandas()
    df["task"] = [t[0] if len(t) else "" for t in df.pop("tasks")]
    return df.sort_values("episode_index").reset_index(drop=True)


def ingest(root: str | Path, repo_id: str | None, card: DataCard, min_frames: int) -> IngestedDataset:
    """Validate ``root`` against ``card``; ``min_frames`` is the shortest usable episode
    in frames at the world model's rate (one window plus its conditioning frame)."""
    from pipeline.data.lerobot_io import open_dataset

    root = Path(root).expanduser().resolve()
    info = _read_info(root)
    _check_card_keys(info, card, root)
    if int(info.get("fps", 0)) != card.fps:
        raise UserError(
            f"dataset {root} runs at {info.get('fps')} fps, data card '{card.name}' says {card.fps}; fix 'fps' in the card"
        )
    total = int(info.get("total_episodes", 0))
    if total == 0:
        raise UserError(f"dataset {root} has no episodes; record at least one episode")
    try:
        with _quiet_logging():
            ds = open_dataset(root, repo_id)
    except UserError:
        raise
    except Exception as e:  # lerobot/datasets/pyarrow raise many kinds on a damaged dataset
        raise UserError(f"dataset {root} could not be read by lerobot ({_root_cause(e)}); restore it from its source") from None
    episodes = _episode_table(ds, root)
    empty = episodes.loc[episodes["length"] <= 0, "episode_index"].tolist()
    if empty:
        raise UserError(f"dataset {root} has empty episodes {empty[:5]}; remove them (lerobot's delete_episodes)")
    usable = episodes["length"] // card.subsample
    short = episodes.loc[usable < min_frames, "episode_index"].tolist()
    if short:
        raise UserError(
            f"dataset {root}: episodes {short[:5]}{'...' if len(short) > 5 else ''} have fewer than {min_frames} frames "
            f"at {card.world_model_fps or card.fps} fps, shorter than one imagination window; drop them or use a "
            "shorter world_model.window"
        )
    _check_video_files(ds, card, root)
    _check_values(ds, card, root)
    return IngestedDataset(root=root, repo_id=ds.repo_id, info=info, episodes=episodes)


@contextmanager
def _quiet_logging():
    """``datasets`` logs a read error itself before raising it (and lerobot resets its
    verbosity), so mute logging while opening; the error is reported in one line."""
    logging.disable(logging.ERROR)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def _root_cause(e: BaseException) -> str:
    while e.__cause__ is not None or (e.__context__ is not None and not e.__suppress_context__):
        e = e.__cause__ or e.__context__
    first = (str(e).splitlines() or [""])[0][:200]
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def _check_video_files(ds, card: DataCard, root: Path) -> None:
    video_keys = [k for k in card.cameras if ds.meta.features[k]["dtype"] == "video"]
    if not video_keys:
        return
    last: dict[Path, tuple[float, str, int]] = {}  # per video file: its last frame's time, camera, episode
    for ep in range(ds.meta.total_episodes):
        meta = ds.meta.episodes[ep]
        for key in video_keys:
            path = root / ds.meta.get_video_file_path(ep, key)
            if not path.is_file() or path.stat().st_size == 0:
                raise UserError(f"video file {path} of '{key}' is missing or empty; restore the dataset from its source")
            t = float(meta[f"videos/{key}/to_timestamp"]) - 1.0 / ds.meta.fps
            if path not in last or t > last[path][0]:
                last[path] = (t, key, ep)
    _check_decodes(ds, last)


def _check_decodes(ds, last: dict) -> None:
    """Decode the last frame of every video file (lerobot's decoder): a truncated or
    corrupt file fails here, before any GPU time is spent on it."""
    from lerobot.datasets.video_utils import decode_video_frames

    backend = getattr(ds, "_video_backend", None)
    for path, (t, key, ep) in last.items():
        try:
            with _quiet_logging():
                frames = decode_video_frames(path, [t], ds.tolerance_s, backend, return_uint8=True)
            ok = frames.shape[0] == 1
        except Exception as e:  # noqa: BLE001 (the decoders raise many kinds on a damaged file)
            ok, why = False, _root_cause(e)
        else:
            why = f"got {frames.shape[0]} frames"
        if not ok:
            raise UserError(f"video file {path} of '{key}' is truncated or corrupt: its last frame (episode {ep}, "
                            f"t={t:.3f} s) does not decode ({why[:120]}); restore the file from the dataset's source")
