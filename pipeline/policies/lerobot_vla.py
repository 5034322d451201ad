"""LeRobot's pi05 / pi0 / smolvla as fine-tuning targets (``policy=pi05|pi0|smolvla``).

The policy is built the way ``lerobot-train`` builds it: a config of the type
(``make_policy_config``, or the checkpoint's own config when ``policy.pretrained_path`` is
given), ``make_policy(cfg, ds_meta=...)`` (features from the dataset, weights from the
checkpoint) and ``make_pre_post_processors`` (normalisation from the dataset's stats,
tokenisation, device). Training uses its ``forward(batch, reduction="none")``: one loss per
sample, which the loop multiplies by the weights.

Two things a CPU test or an offline cluster needs, both explicit config fields:

- ``policy.tokenizer``: pi0 / pi05's processors name the hub tokenizer
  ``google/paligemma-3b-pt-224``; this points them at a local folder instead.
- ``policy.sizes``: pi0 / pi05 hard-code the Gemma 2B / 300M and SigLIP-so400m sizes (no
  config field sets them). :func:`model_sizes` replaces them while the model is built (the
  ``gemma_2b`` variant takes ``sizes.vlm``, ``gemma_300m`` takes ``sizes.expert``, the
  vision tower ``sizes.vision``), so that a tiny model of the same classes can be trained
  and saved on a CPU. The sizes are saved next to the checkpoint (``model_sizes.json``) and
  :func:`load_checkpoint` applies them again. SmolVLA needs no such thing: its VLM is a
  folder (``policy.lerobot.vlm_model_name``), which may hold a tiny config and processor.
"""

from __future__ import annotations

import contextlib
import importlib
import json
from pathlib import Path
from typing import Any

SIZES_FILE = "model_sizes.json"
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"
_GEMMA_KEYS = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
_VISION_KEYS = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size")


def _check_sizes(sizes: dict) -> None:
    unknown = set(sizes) - {"vlm", "expert", "vision"}
    if unknown:
        raise ValueError(f"policy.sizes has unknown keys {sorted(unknown)}; use vlm, expert, vision")
    for part, keys in (("vlm", _GEMMA_KEYS), ("expert", _GEMMA_KEYS), ("vision", _VISION_KEYS)):
        got = dict(sizes.get(part) or {})
        if set(got) != set(keys):
            raise ValueError(f"policy.sizes.{part} must set exactly {list(keys)}, got {sorted(got)}")


@contextlib.contextmanager
def model_sizes(policy_type: str, sizes: dict | None):
    """While building pi0 / pi05, use ``sizes`` instead of the hard-coded transformer sizes."""
    if not sizes or policy_type not in ("pi0", "pi05"):
        yield
        return
    _check_sizes(sizes)
    mod = importlib.import_module(f"lerobot.policies.{policy_type}.modeling_{policy_type}")
    real_get, real_vlm = mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma
    by_variant = {"gemma_2b": dict(sizes["vlm"]), "gemma_300m": dict(sizes["expert"])}
    vision = dict(sizes["vision"])

    def get_gemma_config(variant: str):
        return mod.GemmaConfig(**{k: int(v) for k, v in by_variant[variant].items()})

    def build_vlm(config):
        vc = config.vision_config
        for k, v in vision.items():
            setattr(vc, k, int(v))
        vc.projection_dim = config.text_config.hidden_size  # image tokens live in the text width
        return real_vlm(config=config)

    mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma = get_gemma_config, build_vlm
    try:
        yield
    finally:
        mod.get_gemma_config, mod.PaliGemmaForConditionalGenerationWithPiGemma = real_get, real_vlm


@contextlib.contextmanager
def tokenizer_path(policy_type: str, path: str | None):
    """While pi0 / pi05's processors are built, load ``path`` where they name the hub tokenizer."""
    if not path or policy_type not in ("pi0", "pi05"):
        yield
        return
    mod = importlib.import_module(f"lerobot.policies.{policy_type}.processor_{policy_type}")
    real = mod.TokenizerProcessorStep

    def step(*args, **kwargs):
        if kwargs.get("tokenizer_name") == PALIGEMMA_TOKENIZER:
            kwargs["tokenizer_name"] = str(path)
        return real(*args, **kwargs)

    mod.TokenizerProcessorStep = step
    try:
        yield
    finally:
        mod.TokenizerProcessorStep = real


def make_config(pc, device: str):
    """The LeRobot config of ``policy=<type>``: the checkpoint's when pretrained, else the
    type's defaults; then ``policy.chunk`` / ``execute`` / ``lerobot`` fields."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy_config

    if pc.pretrained_path:
        cfg = PreTrainedConfig.from_pretrained(pc.pretrained_path)
        if cfg.type != pc.type:
            raise ValueError(f"policy.pretrained_path={pc.pretrained_path} is a {cfg.type} checkpoint, not "
                             f"{pc.type}; choose policy={cfg.type}")
        cfg.pretrained_path = pc.pretrained_path
    else:
        cfg = make_policy_config(pc.type, device=device)  # a device given: no auto-selection warnings
    fields = {"chunk_size": int(pc.chunk), "n_action_steps": int(pc.execute), "device": device,
              "optimizer_lr": float(pc.lr)}
    fields.update(dict(pc.lerobot or {}))
    for k, v in fields.items():
        if not hasattr(cfg, k):
            raise ValueError(f"policy.lerobot.{k} is not a field of LeRobot's {pc.type} config")
        if isinstance(getattr(cfg, k), tuple) and isinstance(v, (list, tuple)):
            v = tuple(v)
        setattr(cfg, k, v)
    return cfg


def build(pc, ds_meta, device: str) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` for fine-tuning on the dataset of ``ds_meta``."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = make_config(pc, device)
    with model_sizes(pc.type, pc.sizes):
        policy = make_policy(cfg, ds_meta=ds_meta)
    kwargs: dict[str, Any] = {"dataset_stats": ds_meta.stats}
    if pc.pretrained_path:
        kwargs.update(
            pretrained_path=pc.pretrained_path,
            preprocessor_overrides={
                "device_processor": {"device": device},
                "normalizer_processor": {"stats": ds_meta.stats,
                                         "features": {**cfg.input_features, **cfg.output_features},
                                         "norm_map": cfg.normalization_mapping},
                **({"tokenizer_processor": {"tokenizer_name": pc.tokenizer}} if pc.tokenizer else {}),
            },
            postprocessor_overrides={
                "unnormalizer_processor": {"stats": ds_meta.stats, "features": cfg.output_features,
                                           "norm_map": cfg.normalization_mapping},
            },
        )
    with tokenizer_path(pc.type, pc.tokenizer):
        pre, post = make_pre_post_processors(cfg, **kwargs)
    return policy, pre, post


def saved_extras(pc) -> dict[str, Any]:
    """Files to write beside every saved checkpoint of this policy."""
    return {SIZES_FILE: dict(pc.sizes)} if pc.sizes else {}


def load_checkpoint(path: Path | str, device: str = "cpu"):
    """``(policy, pre, post)`` of a saved pi0 / pi05 / smolvla checkpoint folder (with its
    ``model_sizes.json`` applied when there is one)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(path)
    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = device
    sizes_file = path / SIZES_FILE
    sizes = json.loads(sizes_file.read_text()) if sizes_file.is_file() else None
    with model_sizes(cfg.type, sizes):
        policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path),
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre, post
