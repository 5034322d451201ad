"""Resumable training state: one file, written atomically, read back exactly.

A training loop saves ``{"phase", "step", modules, optimisers, RNG states}`` every few
steps into the stage's resume folder (``<run_dir>/.<stage>.resume/<key>/``, which
survives a crash or a kill and is removed when the stage completes). A rerun with the
same config and inputs resumes from it; the RNG state is restored, so a resumed run
draws the same batches as an uninterrupted one.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from pipeline.rundir import atomic_write_bytes


def save_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_state(path: Path) -> dict[str, Any] | None:
    """The saved state, or None when there is none (or it is unreadable: start over)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # a torn or foreign file: training starts from scratch
        return None


def read_checkpoint(path: Path | str, file_name: str) -> tuple[Path, dict, str | None]:
    """``(file, checkpoint dict, its "format")`` of a saved model; ``path`` may be its folder.

    Raises ``ValueError`` with a one-line reason when the file cannot be read.
    """
    path = Path(path)
    if path.is_dir():
        path = path / file_name
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__})") from None
    fmt = ckpt.get("format") if isinstance(ckpt, dict) else None
    return path, ckpt, fmt
