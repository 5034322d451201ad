"""Composing the typed config from hydra overrides, with one-line errors that suggest the
nearest name (``pipeline run``, the experiments and ``pipeline sweep`` all compose here)."""

from __future__ import annotations

from pipeline.errors import UserError, suggest


def groups() -> dict[str, list[str]]:
    from pipeline.resources import configs_dir

    root = configs_dir()
    return {
        d.name: sorted(p.stem for p in d.glob("*.yaml"))
        for d in sorted(root.iterdir())
        if d.is_dir() and not d.name.startswith((".", "_")) and d.name != "hydra"
    }


def _all_keys(node, prefix: str = "") -> list[str]:
    from omegaconf import DictConfig

    keys = []
    for k in node.keys():
        full = f"{prefix}{k}"
        keys.append(full)
        v = node._get_node(k)
        if isinstance(v, DictConfig):
            keys += _all_keys(v, full + ".")
    return keys


def compose(overrides: list[str]):
    """Compose and validate the config; returns the typed :class:`pipeline.config.Config`."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    import pipeline.config  # noqa: F401  (registers the schemas)
    from pipeline.dag import get_stage
    from pipeline.resources import configs_dir

    known_groups = groups()
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException as e:
        raise UserError(f"cannot parse overrides {overrides}: {str(e).splitlines()[0]}; write them as key=value") from None
    for o in parsed:
        key = o.key_or_group
        if o.is_sweep_override():
            raise UserError(f"'{o.input_line}' is a sweep; sweeps run through experiment configs or `pipeline sweep`, not `pipeline run`")
        value = o.value()
        if key in known_groups and not o.is_delete():
            if not isinstance(value, str) or value not in known_groups[key]:
                raise UserError(f"unknown {key} '{value}': {suggest(str(value), known_groups[key])}")
        if key == "stage" and value is not None:
            get_stage(str(value))

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(configs_dir()), version_base=None):
            try:
                cfg = hydra_compose("config", overrides=overrides)
            except (HydraException, OmegaConfBaseException) as e:
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                bad_key = getattr(e, "full_key", None) or _key_from_message(msg)
                if bad_key and ("not in struct" in msg or "Could not override" in msg or "Key '" in msg):
                    known = _all_keys(hydra_compose("config"))
                    raise UserError(f"unknown config key '{bad_key}': {suggest(bad_key, known)}") from None
                raise UserError(f"invalid config: {msg}") from None
    finally:
        GlobalHydra.instance().clear()
    try:
        return OmegaConf.to_object(cfg)
    except (ValueError, OmegaConfBaseException) as e:
        msg = str(e).splitlines()[0]
        raise UserError(f"invalid config: {msg}") from None


def _key_from_message(msg: str) -> str | None:
    import re

    m = re.search(r"override '([^']+)'", msg) or re.search(r"Key '([^']+)'", msg)
    return m.group(1) if m else None
