"""The pipeline loop's first step replayed on a batch another loop (lerobot-train's) drew."""

from __future__ import annotations

from types import SimpleNamespace

import torch


def pipeline_loop_first_step(policy, batch: dict, rng: torch.Tensor, weight, batch_size: int, seed: int,
                             name: str, lr: float) -> tuple[float, list[int]]:
    """:func:`pipeline.training.finetune.train` for one step on ``batch`` (already preprocessed)
    with the flow noise drawn from the RNG state ``rng``, the rows its own seeded weighted
    stream picks from ``weight`` (one weight per frame row): ``(weighted loss, rows)``."""
    from pipeline.distributed import Dist
    from pipeline.training.finetune import Trainee, train

    picked = {}

    class Replay(Trainee):  # the other loop's preprocessed batch and noise
        def per_sample_loss(self, b, noise, tau):
            torch.set_rng_state(rng)
            return super().per_sample_loss(b, noise, tau)

    def make_batch(rows):
        picked["rows"] = rows.copy()
        return batch

    trainee = Replay(policy, pre=lambda b: b, post=None, make_batch=make_batch)
    pc = SimpleNamespace(batch_size=batch_size, grad_accumulation=1, lr=lr, steps=1, precision="fp32", name=name,
                         loss_normalization="weight_sum", checkpoint_every=10, keep_checkpoints=None)
    out = train(trainee, weight, pc, SimpleNamespace(sampling=True, loss=True, robust_weight=1.0), seed=seed,
                ckpt_root=None, dist=Dist(), device=torch.device("cpu"), progress=False)
    loss = next(h["value"] for h in out["history"] if h["name"] == "weighted_loss")
    return loss, picked["rows"].tolist()
