"""A seeded, resumable, multi-process weighted frame sampler.

One global stream of dataset positions is drawn with replacement, each position with
probability proportional to its weight (a frame's weight is its episode's: risky demos
are seen ``risky_weight / robust_weight`` times as often). The stream is cut into blocks
of ``block`` draws, block ``b`` drawn from a generator seeded by ``(seed, b)``, so any
position of the stream can be regenerated without replaying what came before: resuming
from :meth:`state_dict` continues at the exact position. With several processes, global
batch ``s`` is positions ``[s G, (s + 1) G)`` of the stream (``G = batch_size x
world_size``) and rank ``r`` takes its ``r``-th contiguous share of ``batch_size``: the
ranks together consume exactly the one-process stream.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


class WeightedFrameSampler(Sampler[int]):
    def __init__(self, weights, batch_size: int, seed: int = 0, rank: int = 0, world_size: int = 1,
                 block: int = 8192, num_batches: int | None = None):
        w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        if w.ndim != 1 or len(w) == 0:
            raise ValueError("weights must be a non-empty 1-D array, one per dataset position")
        if not torch.isfinite(w).all() or (w < 0).any() or not (w > 0).any():
            raise ValueError("weights must be finite, >= 0 and not all 0")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        self.p = w / w.sum()
        self.batch_size, self.seed, self.rank, self.world = int(batch_size), int(seed), int(rank), int(world_size)
        self.block = int(block)
        self.num_batches = num_batches
        self.batches_done = 0  # this rank's batches already yielded (= global batches)
        self._cache: tuple[int, torch.Tensor] | None = None

    # --- the global stream ----------------------------------------------------------------
    def _block(self, b: int) -> torch.Tensor:
        if self._cache is not None and self._cache[0] == b:
            return self._cache[1]
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + b)
        draws = torch.multinomial(self.p, self.block, replacement=True, generator=g)
        self._cache = (b, draws)
        return draws

    def stream(self, start: int, n: int) -> torch.Tensor:
        """Positions ``[start, start + n)`` of the global stream."""
        out, pos = [], start
        while pos < start + n:
            b, off = divmod(pos, self.block)
            take = min(self.block - off, start + n - pos)
            out.append(self._block(b)[off:off + take])
            pos += take
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)

    def batch(self, s: int) -> torch.Tensor:
        """This rank's share of global batch ``s``."""
        G = self.batch_size * self.world
        return self.stream(s * G + self.rank * self.batch_size, self.batch_size)

    # --- Sampler ----------------------------------------------------------------------------
    def __iter__(self) -> Iterator[int]:
        while self.num_batches is None or self.batches_done < self.num_batches:
            idx = self.batch(self.batches_done)
            self.batches_done += 1
            yield from idx.tolist()

    def __len__(self) -> int:
        if self.num_batches is None:
            raise TypeError("an endless sampler has no length; pass num_batches")
        return self.num_batches * self.batch_size

    def state_dict(self) -> dict:
        return {"batches_done": self.batches_done, "seed": self.seed, "block": self.block}

    def load_state_dict(self, state: dict) -> None:
        if state.get("seed") != self.seed or state.get("block") != self.block:
            raise ValueError("sampler state from another seed or block size")
        self.batches_done = int(state["batches_done"])
