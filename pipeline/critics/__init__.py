"""Critics behind one interface (:mod:`pipeline.critics.base`): ``score(video, spec) -> (B,)``.

``critic=safety_margin`` (embedded default, trained by ``stage=train_critic``);
:class:`pipeline.critics.xclip.XClipCritic` (X-CLIP, loaded from a hub id or folder;
``critic=xclip``: ``stage=train_critic`` records the model and prompts);
:class:`pipeline.critics.qwen_vl.QwenVLCritic` (``critic=qwen_vl``: Qwen3-VL / Qwen2.5-VL yes/no
log-odds, the question from the data card).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.registry import Registry, lazy_attributes

if TYPE_CHECKING:
    from pipeline.critics.base import Critic

CHECKPOINT = "critic.pt"


#: critic=<name> -> the critic class (``from_checkpoint(ckpt)``), its checkpoint format and
#: ``fit`` (stage=train_critic: train it, or check and record a pretrained one). meta:
#: ``schema`` (its config dataclass: the ``critic`` group's schema, pipeline.config.GROUP_SCHEMAS),
#: ``pretrained`` (nothing upstream to train on), ``learns_from_reconstructions`` (a function of
#: the config: it also trains on the world model's reconstructions, which puts
#: train_world_model upstream of train_critic), ``reads`` (the parts of the simulator's output it
#: trains on)
CRITICS = Registry("critic", "critic")
CRITICS.register("safety_margin", "pipeline.critics.safety_margin:SafetyMarginCritic",
                 format="pipeline.safety_margin_critic/1", schema="pipeline.config:SafetyMarginCriticConfig",
                 hooks={"fit": "pipeline.critics.train_margin:fit"},
                 learns_from_reconstructions=lambda cfg: cfg.critic.train.reconstruction_fraction > 0,
                 reads={"simulate": ("wm_train",)})
CRITICS.register("xclip", "pipeline.critics.xclip:XClipCritic", format="pipeline.xclip_critic/1",
                 schema="pipeline.config:XClipCriticConfig",
                 hooks={"fit": "pipeline.critics.xclip:prepare"}, pretrained=True)
CRITICS.register("qwen_vl", "pipeline.critics.qwen_vl:QwenVLCritic", format="pipeline.qwen_vl_critic/1",
                 schema="pipeline.config:QwenVLCriticConfig",
                 hooks={"fit": "pipeline.critics.qwen_vl:prepare"}, pretrained=True)


def load_critic(path: Path | str) -> Critic:
    """Load a saved critic (a ``critic.pt`` file or the folder holding it)."""
    from pipeline.training.checkpoint import read_checkpoint

    path, ckpt, fmt = read_checkpoint(path, CHECKPOINT)
    entry = CRITICS.by_format(fmt)
    if entry is None:
        raise ValueError(f"{path} is not a critic checkpoint (format {fmt!r})")
    return entry.load().from_checkpoint(ckpt)


__getattr__ = lazy_attributes(__name__, {"Critic": "pipeline.critics.base:Critic"})  # imports torch on first use


__all__ = ["CHECKPOINT", "CRITICS", "Critic", "load_critic"]
