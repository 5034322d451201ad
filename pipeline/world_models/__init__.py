"""World models behind one interface (:mod:`pipeline.world_models.base`), registered by name.

``world_model=tiny_latent_diffusion`` (embedded default, trained by ``stage=train_world_model``)
and ``world_model=ctrl_world`` (Ctrl-World on diffusers' SVD components; ``stage=train_world_model``
checks the checkpoint and records where it is). Checkpoints carry a ``format`` string that
:func:`load_world_model` dispatches on.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.registry import Registry, lazy_attributes

if TYPE_CHECKING:
    from pipeline.world_models.base import WorldModel

CHECKPOINT = "model.pt"


#: world_model=<name> -> the model class, its checkpoint format and ``fit`` (stage=train_world_model).
#: meta: ``schema`` (its config dataclass: the ``world_model`` group's schema,
#: pipeline.config.GROUP_SCHEMAS), ``upstream`` (the stages its training reads), ``reads`` (the parts of them it reads, e.g.
#: ``{"simulate": ("wm_train",)}``: it is not retrained when only the others change), ``reconstructs`` (an embedded critic may
#: learn from its reconstructions), ``distributed`` (fit runs on every process), ``weights_beside``
#: (its weights are files named relative to model.pt), ``steering_preset`` (the steering
#: preset tuned for it: stage=steer notes another)
WORLD_MODELS = Registry("world model", "world_model")
WORLD_MODELS.register("tiny_latent_diffusion", "pipeline.world_models.tiny:TinyLatentDiffusion",
                      format="pipeline.tiny_latent_diffusion/1", schema="pipeline.config:TinyLatentDiffusionConfig",
                      hooks={"fit": "pipeline.world_models.train_tiny:fit"},
                      upstream=("simulate",), reads={"simulate": ("wm_train", "detection_eval")}, reconstructs=True)
WORLD_MODELS.register("ctrl_world", "pipeline.world_models.ctrl_world:CtrlWorld", format="pipeline.ctrl_world/1",
                      schema="pipeline.config:CtrlWorldConfig",
                      hooks={"fit": "pipeline.world_models.train_ctrl_world:prepare"}, upstream=("ingest",),
                      distributed=lambda cfg: cfg.world_model.finetune.steps > 0, weights_beside=True,
                      steering_preset="stressdream_ctrl_world")


def load_world_model(path: Path | str, expect: str | None = None) -> WorldModel:
    """Load a saved world model (a ``model.pt`` file or the folder holding it).

    Raises ``ValueError`` with a one-line reason when the file is not a world-model
    checkpoint or is one of another model than ``expect``.
    """
    from pipeline.training.checkpoint import read_checkpoint

    path, ckpt, fmt = read_checkpoint(path, CHECKPOINT)
    entry = WORLD_MODELS.by_format(fmt)
    if entry is None:
        raise ValueError(f"{path} is not a world-model checkpoint (format {fmt!r})")
    if expect is not None and entry.name != expect:
        raise ValueError(f"{path} holds a {entry.name} world model, not {expect}")
    if entry.setting("weights_beside"):  # weights beside model.pt are named relative to it
        ckpt = {**ckpt, "folder": str(Path(path).parent)}
    return entry.load().from_checkpoint(ckpt)


# the interface, imported (with torch) on first use
__getattr__ = lazy_attributes(__name__, {n: f"pipeline.world_models.base:{n}" for n in
                                         ("WindowContext", "WorldModel", "episode_windows", "windows_needed")})


__all__ = ["WindowContext", "WorldModel", "episode_windows", "windows_needed", "load_world_model", "CHECKPOINT",
           "WORLD_MODELS"]
