"""Where the shipped ``configs/`` and ``data_cards/`` live.

In a wheel they are installed inside the ``pipeline`` package (``pipeline/configs``,
``pipeline/data_cards``); in a source checkout or an editable install they are the
top-level folders next to ``pipeline/``.
"""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _find(name: str) -> Path:
    for candidate in (_PKG / name, _PKG.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"the installed package has no {name}/ folder; reinstall the pipeline package")


def configs_dir() -> Path:
    return _find("configs")


def data_cards_dir() -> Path:
    return _find("data_cards")


def local_or_hub(name: str | None) -> str | None:
    """A model given as a path (made absolute, ``~`` expanded) or as a hub id (left as it is)."""
    if name is None:
        return None
    p = Path(name).expanduser()
    return str(p.resolve()) if p.exists() else str(name)
