"""Data cards: YAML front matter + Markdown, one per dataset/task (``data_cards/``).

The front matter is the machine-readable part; its schema is :class:`DataCard` and is
documented in ``data_cards/README.md``. The Markdown body is for people.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from pipeline.errors import UserError, suggest
from pipeline.resources import data_cards_dir


@dataclass
class FailureSpec:
    """What counts as failure, for the critic.

    Args:
        critic: ``safety_margin`` (learned margin head) or ``vlm`` (yes/no question).
        prompt: the question asked to the VLM, verbatim from the paper's appendix.
        failure_answer: ``yes`` or ``no``: the answer that means the task failed.
        threshold: a score above this is failure (VLM: log-odds of the failure answer).
        description: the failure event in words.
    """

    critic: str = "vlm"
    prompt: Optional[str] = None
    failure_answer: Optional[str] = None
    threshold: float = 0.0
    description: str = ""


@dataclass
class DataCard:
    """Front matter of a data card.

    Args:
        name: card name (the file stem of the shipped cards).
        task: the task string of the episodes.
        fps: frame rate of the dataset.
        world_model_fps: frame rate the world model runs at (``fps`` must be a multiple).
        cameras: dataset image key -> world-model view name, in view order.
        state_keys: dataset keys concatenated into the state, with ``state_dim`` in all.
        action_keys: dataset keys concatenated into the world model's action, ``action_dim`` in all.
        failure: see :class:`FailureSpec`.
        weights: ``robust`` and ``risky`` episode weights (paper 1.0 / 0.1).
        robot_type, source, license: provenance.
    """

    name: str
    task: str
    fps: int
    cameras: dict[str, str]
    state_keys: list[str]
    state_dim: int
    action_keys: list[str]
    action_dim: int
    failure: FailureSpec
    world_model_fps: Optional[int] = None
    weights: dict[str, float] = field(default_factory=lambda: {"robust": 1.0, "risky": 0.1})
    robot_type: str = ""
    source: str = ""
    license: str = ""
    notes: str = ""
    body: str = ""
    path: str = ""

    @property
    def subsample(self) -> int:
        return self.fps // (self.world_model_fps or self.fps)


def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)} - {"body", "path"}


def available_cards() -> list[str]:
    return sorted(p.stem for p in data_cards_dir().glob("*.md") if p.stem.lower() != "readme")


def card_path(name_or_path: str) -> Path:
    p = Path(name_or_path).expanduser()
    if p.suffix == ".md" or p.exists() or "/" in name_or_path:
        if not p.is_file():
            raise UserError(f"data card file {p} does not exist; pass dataset.card=NAME or a path to a card .md file")
        return p
    shipped = data_cards_dir() / f"{name_or_path}.md"
    if not shipped.is_file():
        raise UserError(f"unknown data card '{name_or_path}': {suggest(name_or_path, available_cards())}")
    return shipped


def _split_front_matter(text: str, path: Path) -> tuple[dict, str]:
    lines = text.splitlines()
    if not lines or lines[0].strip() != "---":
        raise UserError(f"data card {path} has no YAML front matter; start the file with a '---' line")
    try:
        end = next(i for i in range(1, len(lines)) if lines[i].strip() == "---")
    except StopIteration:
        raise UserError(f"data card {path}: front matter is not closed; add a '---' line after it") from None
    try:
        meta = yaml.safe_load("\n".join(lines[1:end])) or {}
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0]
        raise UserError(f"data card {path}: front matter is not valid YAML ({first}); fix the YAML") from None
    if not isinstance(meta, dict):
        raise UserError(f"data card {path}: front matter must be a mapping of fields")
    return meta, "\n".join(lines[end + 1 :]).strip()


def _check_fields(meta: dict, cls, where: str, path: Path) -> None:
    known = _fields(cls)
    for key in meta:
        if key not in known:
            raise UserError(f"data card {path}: unknown field '{where}{key}'; {suggest(key, known)}")


def load_card(name_or_path: str) -> DataCard:
    """Load and validate a card by shipped name or path; raises :class:`UserError`."""
    path = card_path(name_or_path)
    meta, body = _split_front_matter(path.read_text(encoding="utf-8"), path)
    _check_fields(meta, DataCard, "", path)
    failure = meta.get("failure")
    if not isinstance(failure, dict):
        raise UserError(f"data card {path}: field 'failure' is missing or not a mapping; see data_cards/README.md")
    _check_fields(failure, FailureSpec, "failure.", path)
    required = [f.name for f in dataclasses.fields(DataCard)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    for key in required:
        if key not in meta:
            raise UserError(f"data card {path}: required field '{key}' is missing; see data_cards/README.md")
    try:
        card = DataCard(**{**meta, "failure": FailureSpec(**failure)}, body=body, path=str(path))
    except TypeError as e:
        raise UserError(f"data card {path}: {e}") from None
    _validate(card, path)
    return card


def _validate(card: DataCard, path: Path) -> None:
    def bad(msg: str) -> UserError:
        return UserError(f"data card {path}: {msg}")

    if not isinstance(card.cameras, dict) or not card.cameras:
        raise bad("'cameras' must map at least one dataset image key to a view name")
    for key in ("state_keys", "action_keys"):
        value = getattr(card, key)
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise bad(f"'{key}' must be a non-empty list of dataset keys")
    for key in ("fps", "state_dim", "action_dim"):
        value = getattr(card, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise bad(f"'{key}' must be a positive integer, got {value!r}")
    if card.world_model_fps is not None:
        if not isinstance(card.world_model_fps, int) or card.world_model_fps < 1 or card.fps % card.world_model_fps:
            raise bad(f"'world_model_fps' ({card.world_model_fps}) must divide 'fps' ({card.fps})")
    f = card.failure
    if f.critic not in ("vlm", "safety_margin"):
        raise bad(f"'failure.critic' must be one of ['vlm', 'safety_margin'], got {f.critic!r}")
    if f.critic == "vlm":
        if not f.prompt:
            raise bad("'failure.prompt' is required for a VLM critic: the yes/no question asked about the video")
        if f.failure_answer not in ("yes", "no"):
            raise bad(
                f"'failure.failure_answer' must be 'yes' or 'no' (the answer that means failure), got {f.failure_answer!r}"
            )
    if not isinstance(f.threshold, (int, float)) or isinstance(f.threshold, bool):
        raise bad(f"'failure.threshold' must be a number, got {f.threshold!r}")
    if set(card.weights) != {"robust", "risky"}:
        raise bad("'weights' must have exactly the keys 'robust' and 'risky'")
    for k, w in card.weights.items():
        if not isinstance(w, (int, float)) or isinstance(w, bool) or not (w >= 0):
            raise bad(f"'weights.{k}' must be a number >= 0, got {w!r}")
    if sum(card.weights.values()) <= 0:
        raise bad("'weights' cannot all be 0")


def card_summary(card: DataCard) -> dict[str, Any]:
    d = dataclasses.asdict(card)
    d.pop("body")
    return d
