"""Resumable, shardable work in fixed chunks (``stage=steer`` and ``stage=detect``).

Items are split into fixed chunks (so a chunk's batch, and therefore its floating-point
result, is the same however the work is resumed or sharded). Chunk ``c`` belongs to rank
``c % world_size``; each finished chunk is one parquet file in the stage's resume
folder, written atomically, so a killed run continues with the chunks not written yet.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pandas as pd
from tqdm.auto import tqdm

from pipeline.errors import UserError
from pipeline.rundir import write_parquet


def chunked(items: Sequence, size: int) -> list[list]:
    return [list(items[a:a + size]) for a in range(0, len(items), size)]


def run_chunks(chunks: list[list], fn: Callable[[int, list], pd.DataFrame], folder: Path, dist, desc: str,
               unit: str = "episode") -> None:
    """Compute this rank's missing chunks into ``folder/chunk_XXXXX.parquet``; all ranks then wait.

    More processes than items is refused (``UserError``) before anything is written."""
    items = sum(len(c) for c in chunks)
    if dist.world_size > items:
        raise UserError(f"{dist.world_size} processes for {items} {unit}(s): some would have nothing to do; "
                        f"launch at most {items} (--num_processes {items})")
    folder.mkdir(parents=True, exist_ok=True)
    mine = [c for c in range(len(chunks)) if c % dist.world_size == dist.rank]
    todo = [c for c in mine if not (folder / f"chunk_{c:05d}.parquet").exists()]
    total = sum(len(chunks[c]) for c in mine)
    done = total - sum(len(chunks[c]) for c in todo)
    label = desc if not dist.enabled else f"{desc} [rank {dist.rank}/{dist.world_size}]"
    with tqdm(total=total, initial=done, desc=label, unit=unit, position=dist.rank, leave=False) as bar:
        for c in todo:
            t0 = time.perf_counter()
            df = fn(c, chunks[c])
            df["chunk"] = c
            df["chunk_wall_time_s"] = time.perf_counter() - t0
            write_parquet(df, folder / f"chunk_{c:05d}.parquet")
            bar.update(len(chunks[c]))
    dist.barrier()


def merge_chunks(folder: Path, n: int) -> pd.DataFrame:
    missing = [c for c in range(n) if not (folder / f"chunk_{c:05d}.parquet").exists()]
    if missing:
        raise RuntimeError(f"chunks {missing[:5]} of {folder} were not computed")
    return pd.concat([pd.read_parquet(folder / f"chunk_{c:05d}.parquet") for c in range(n)], ignore_index=True)
