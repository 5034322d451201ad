"""One registry per kind of component: each registered once, under its config name.

A :class:`Registry` maps the name a user gives (``world_model=ctrl_world``, ``critic=xclip``,
``policy=pi05``) to a :class:`Component`: where its class is, its checkpoint ``format``, and
the hooks the stages call (``fit``: ``stage=train_world_model`` / ``train_critic`` with
``(cfg, ctx)``; ``trainee``: ``stage=finetune``'s builder). Targets are ``"module:attribute"``
strings, imported on first use, so registering a real-scale backend costs nothing until a run
asks for it. Registrations live in the package of their kind (``pipeline.world_models``,
``pipeline.critics``, ``pipeline.policies``); a new backend is one module and one
``register`` call there, and no stage or DAG rule names it::

    WORLD_MODELS.register("my_model", "my_pkg.model:MyModel", format="my_pkg.my_model/1",
                          fit="my_pkg.train:fit", upstream=("simulate",))

An unknown name stops with one line and a did-you-mean (:meth:`Registry.get`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import UserError, suggest


def resolve(ref: str | Callable) -> Any:
    """``"package.module:attribute"`` -> the attribute (a callable is returned as it is)."""
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


def lazy_attributes(package: str, targets: dict[str, str]) -> Callable[[str], Any]:
    """A package's module ``__getattr__`` that imports ``targets[name]`` (``"module:attribute"``)
    on first use, so importing the package (its registry) does not import torch."""

    def __getattr__(name: str) -> Any:
        if name in targets:
            return resolve(targets[name])
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__


@dataclass(frozen=True)
class Component:
    """A registered component: ``target`` (its class), its checkpoint ``format`` (None: it
    writes none), ``hooks`` (name -> ``"module:function"``) and ``meta`` (plain settings the
    DAG reads, e.g. ``upstream``)."""

    kind: str
    name: str
    target: str | Callable | None
    format: str | None = None
    hooks: dict[str, str | Callable] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def load(self, hook: str | None = None) -> Any:
        """The target (``hook=None``) or the hook ``hook``, imported."""
        if hook is None:
            return resolve(self.target)
        if hook not in self.hooks:
            raise KeyError(f"{self.kind} '{self.name}' has no '{hook}' hook (it has {sorted(self.hooks)})")
        return resolve(self.hooks[hook])

    def setting(self, key: str, cfg=None, default: Any = None) -> Any:
        """``meta[key]``; a callable value is called with ``cfg`` (settings that depend on the config)."""
        v = self.meta.get(key, default)
        return v(cfg) if callable(v) else v


class Registry:
    """The components of one kind; ``group`` is the config key that names one (``world_model``);
    ``hint`` ends the unknown-name error (where to see the names)."""

    def __init__(self, kind: str, group: str, hint: str | None = None):
        self.kind, self.group, self.hint = kind, group, hint
        self._items: dict[str, Component] = {}

    def register(self, name: str, target: str | Callable | None, *, format: str | None = None,
                 hooks: dict[str, str | Callable] | None = None, **meta: Any) -> Component:
        if name in self._items:
            raise ValueError(f"{self.kind} '{name}' is registered twice")
        fmt_owner = self.by_format(format) if format else None
        if fmt_owner is not None:
            raise ValueError(f"{self.kind} '{name}': checkpoint format {format!r} is already {fmt_owner.name}'s")
        item = Component(self.kind, name, target, format, dict(hooks or {}), meta)
        self._items[name] = item
        return item

    def unregister(self, name: str) -> None:
        self._items.pop(name, None)

    def get(self, name: str) -> Component:
        if name not in self._items:
            hint = f" ({self.hint})" if self.hint else ""
            raise UserError(f"unknown {self.group} '{name}': {suggest(str(name), self._items)}{hint}")
        return self._items[name]

    def by_format(self, fmt: str | None) -> Component | None:
        return next((c for c in self._items.values() if c.format is not None and c.format == fmt), None)

    def names(self) -> list[str]:
        return list(self._items)

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items
