"""World models behind one interface (:mod:`pipeline.world_models.base`), registered by name.

``world_model=tiny_latent_diffusion`` (embedded default, trained by ``stage=train_world_model``)
and ``world_model=ctrl_world`` (Ctrl-World on diffusers' SVD components; ``stage=train_world_model``
checks the checkpoint and records where it is). Checkpoints carry a ``format`` string that
:func:`load_world_model` dispatches on.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.training.checkpoint import read_checkpoint
from pipeline.world_models.base import WindowContext, WorldModel, episode_windows, windows_needed

CHECKPOINT = "model.pt"


def _formats() -> dict:
    from pipeline.world_models import ctrl_world, tiny

    return {tiny.FORMAT: tiny.TinyLatentDiffusion, ctrl_world.FORMAT: ctrl_world.CtrlWorld}


def load_world_model(path: Path | str, expect: str | None = None) -> WorldModel:
    """Load a saved world model (a ``model.pt`` file or the folder holding it).

    Raises ``ValueError`` with a one-line reason when the file is not a world-model
    checkpoint or is one of another model than ``expect``.
    """
    path, ckpt, fmt = read_checkpoint(path, CHECKPOINT)
    classes = _formats()
    if fmt not in classes:
        raise ValueError(f"{path} is not a world-model checkpoint (format {fmt!r})")
    cls = classes[fmt]
    if expect is not None and getattr(cls, "name", None) != expect:
        raise ValueError(f"{path} holds a {cls.name} world model, not {expect}")
    if fmt == "pipeline.ctrl_world/1":  # weights beside model.pt are named relative to it
        ckpt = {**ckpt, "folder": str(Path(path).parent)}
    return cls.from_checkpoint(ckpt)


__all__ = ["WindowContext", "WorldModel", "episode_windows", "windows_needed", "load_world_model", "CHECKPOINT"]
