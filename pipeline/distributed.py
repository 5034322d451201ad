"""Several processes on one run (``accelerate launch --num_processes N -m pipeline run ...``).

``accelerate launch`` (or ``torchrun``) sets ``RANK`` / ``WORLD_SIZE`` / ``MASTER_ADDR`` /
``MASTER_PORT``; :func:`from_env` joins the process group over gloo (CPU-only
collectives: the processes only exchange small objects and wait for each other, so this
works the same with or without GPUs). Rank 0 owns the run directory (lock, manifests,
commits); stages registered with ``distributed=True`` (``pipeline.dag.STAGES``) run on every rank and split their
work, the others run on rank 0 while the other ranks wait.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any


@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    def local_batch(self, global_batch: int, key: str) -> int:
        """Each process's share of a global batch that stays the same for any process count;
        ``key`` names the config field in the error when it does not divide."""
        B = int(global_batch)
        if B % self.world_size:
            raise ValueError(f"{key}={B} is not divisible by the {self.world_size} processes; "
                             f"choose a multiple of {self.world_size}")
        return B // self.world_size

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as td

            td.barrier()

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        import torch.distributed as td

        box = [obj if self.is_main else None]
        td.broadcast_object_list(box, src=0)
        return box[0]

    def close(self) -> None:
        if self.enabled:
            import torch.distributed as td

            if td.is_initialized():
                td.destroy_process_group()


_DIST: Dist | None = None


def from_env(timeout_s: float = 6 * 3600) -> Dist:
    """This process's :class:`Dist` (the process group is joined once)."""
    global _DIST
    if _DIST is not None:
        return _DIST
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if "WORLD_SIZE" not in os.environ and os.environ.get("ACCELERATE_USE_CPU") and os.environ.get("MASTER_ADDR"):
        import logging

        logging.getLogger("pipeline").warning(
            "accelerate started a single process: its --cpu launcher needs mpirun for several. For N processes "
            "on CPUs use `accelerate launch --multi_gpu --num_processes N` (torchrun; gloo) or `torchrun --nproc_per_node N`"
        )
    if world > 1:
        import torch.distributed as td

        if not td.is_initialized():
            # upstream stages (world-model training) can keep the other ranks waiting long
            td.init_process_group("gloo", rank=rank, world_size=world,
                                  timeout=datetime.timedelta(seconds=timeout_s))
    _DIST = Dist(rank=rank, world_size=world)
    return _DIST


_REQUESTED = "auto"


def request_device(name: str) -> None:
    """The top-level ``device`` setting: ``auto`` (a GPU when one is visible), ``cpu``, ``cuda``
    or ``cuda:N``. Raises ``ValueError`` when a GPU is asked for and none is visible."""
    global _REQUESTED
    import torch

    name = str(name)
    if not (name in ("auto", "cpu", "cuda") or (name.startswith("cuda:") and name[5:].isdigit())):
        raise ValueError(f"device={name} is not a device; use auto, cpu, cuda or cuda:N")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device={name} but no CUDA GPU is visible to torch here; use device=auto or device=cpu")
        if ":" in name and int(name[5:]) >= torch.cuda.device_count():
            raise ValueError(f"device={name} but only {torch.cuda.device_count()} GPU(s) are visible; "
                             f"use cuda:0 .. cuda:{torch.cuda.device_count() - 1}")
    _REQUESTED = name


def device():
    """This process's compute device: ``cuda:LOCAL_RANK`` when GPUs are visible (or asked for
    with ``device=cuda``), a fixed ``cuda:N``, or the CPU (``device=cpu``, or no GPU)."""
    import torch

    if _REQUESTED == "cpu":
        return torch.device("cpu")
    if _REQUESTED.startswith("cuda:"):
        return torch.device(_REQUESTED)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())
    return torch.device("cpu")
