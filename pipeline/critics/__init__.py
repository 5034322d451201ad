"""Critics behind one interface (:mod:`pipeline.critics.base`): ``score(video, spec) -> (B,)``.

``critic=safety_margin`` (embedded default, trained by ``stage=train_critic``);
:class:`pipeline.critics.xclip.XClipCritic` (X-CLIP, loaded from a hub id or folder;
``critic=xclip``: ``stage=train_critic`` records the model and prompts); Qwen-VL later.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.training.checkpoint import read_checkpoint
from pipeline.critics.base import Critic

CHECKPOINT = "critic.pt"


def load_critic(path: Path | str) -> Critic:
    """Load a saved critic (a ``critic.pt`` file or the folder holding it)."""
    from pipeline.critics import safety_margin, xclip

    path, ckpt, fmt = read_checkpoint(path, CHECKPOINT)
    if fmt == safety_margin.FORMAT:
        return safety_margin.SafetyMarginCritic.from_checkpoint(ckpt)
    if fmt == xclip.FORMAT:
        return xclip.XClipCritic.from_pretrained(ckpt["model"], ckpt["positive"], ckpt["negatives"],
                                                 scale=ckpt.get("scale", 1.0))
    raise ValueError(f"{path} is not a critic checkpoint (format {fmt!r})")


__all__ = ["Critic", "load_critic", "CHECKPOINT"]
