"""Critics behind one interface (:mod:`pipeline.critics.base`): ``score(video, spec) -> (B,)``.

``critic=safety_margin`` (embedded default, trained by ``stage=train_critic``); Qwen-VL
and X-CLIP later.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.critics.base import Critic

CHECKPOINT = "critic.pt"


def load_critic(path: Path | str) -> Critic:
    """Load a saved critic (a ``critic.pt`` file or the folder holding it)."""
    from pipeline.critics import safety_margin

    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__})") from None
    fmt = ckpt.get("format") if isinstance(ckpt, dict) else None
    if fmt == safety_margin.FORMAT:
        return safety_margin.SafetyMarginCritic.from_checkpoint(ckpt)
    raise ValueError(f"{path} is not a critic checkpoint (format {fmt!r})")


__all__ = ["Critic", "load_critic", "CHECKPOINT"]
