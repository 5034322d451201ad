"""Critics behind one interface (:mod:`pipeline.critics.base`): ``score(video, spec) -> (B,)``.

``critic=safety_margin`` (embedded default, trained by ``stage=train_critic``);
:class:`pipeline.critics.xclip.XClipCritic` (X-CLIP, loaded from a hub id or folder;
``critic=xclip``: ``stage=train_critic`` records the model and prompts);
:class:`pipeline.critics.qwen_vl.QwenVLCritic` (``critic=qwen_vl``: Qwen3-VL / Qwen2.5-VL yes/no
log-odds, the question from the data card).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.training.checkpoint import read_checkpoint
from pipeline.critics.base import Critic

CHECKPOINT = "critic.pt"


def load_critic(path: Path | str) -> Critic:
    """Load a saved critic (a ``critic.pt`` file or the folder holding it)."""
    from pipeline.critics import qwen_vl, safety_margin, xclip

    path, ckpt, fmt = read_checkpoint(path, CHECKPOINT)
    if fmt == safety_margin.FORMAT:
        return safety_margin.SafetyMarginCritic.from_checkpoint(ckpt)
    if fmt == xclip.FORMAT:
        return xclip.XClipCritic.from_pretrained(ckpt["model"], ckpt["positive"], ckpt["negatives"],
                                                 scale=ckpt.get("scale", 1.0))
    if fmt == qwen_vl.FORMAT:
        return qwen_vl.QwenVLCritic.from_checkpoint(ckpt, dtype=ckpt.get("dtype", "auto"))
    raise ValueError(f"{path} is not a critic checkpoint (format {fmt!r})")


__all__ = ["Critic", "load_critic", "CHECKPOINT"]
