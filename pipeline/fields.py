"""Dataclass fields shared by the config schemas (no torch, no hydra)."""

from __future__ import annotations

from dataclasses import field
from typing import Any

NEW_OPTION = "omit_from_stage_config_at_default"


def added_option(default: Any) -> Any:
    """A dataclass field for an option added after run directories already exist: at its
    default it is left out of the stage config (``pipeline.dag.stage_config``), so upgrading
    the package does not rerun finished stages whose behaviour the new option leaves unchanged.
    Only for options whose default is the old behaviour."""
    return field(default=default, metadata={NEW_OPTION: True})
