"""Tiny local stand-ins for the hub assets of LeRobot's VLAs (no hub here): a character-level
tokenizer, a tiny SmolVLM folder (config + processor), and the sizes/config overrides that
make pi0 / pi05 / smolvla small enough to fine-tune on a CPU in seconds. The model classes,
processors and training code are the real ones."""

from __future__ import annotations

from pathlib import Path

SMOLVLM_SPECIAL = {"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                   "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"}
GEMMA = {"width": 32, "depth": 2, "mlp_dim": 64, "num_heads": 8, "num_kv_heads": 1, "head_dim": 8}  # pi0: 8 heads
PI_SIZES = {"vlm": GEMMA, "expert": GEMMA,
            "vision": {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 64,
                       "patch_size": 14}}


def write_tokenizer(folder: Path, extra_special: dict[str, str] | None = None):
    """A character-level fast tokenizer saved with ``save_pretrained`` (loads with AutoTokenizer)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3}
    for ch in "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 :,.;!?-_\n":
        vocab.setdefault(ch, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split("", "isolated")
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>",
                                   unk_token="<unk>", extra_special_tokens=extra_special or {})
    fast.save_pretrained(folder)
    return fast


def write_tiny_smolvlm(folder: Path) -> Path:
    """A SmolVLM folder (config.json + processor) of a 2-layer, 64-wide model."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    tok = write_tokenizer(folder, SMOLVLM_SPECIAL)
    SmolVLMConfig(
        text_config={"model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                     "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16, "vocab_size": len(tok),
                     "max_position_embeddings": 512},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "image_size": 32, "patch_size": 8},
        scale_factor=2, image_token_id=tok.convert_tokens_to_ids("<image>"),
    ).save_pretrained(folder)
    size = {"longest_edge": 32}
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(size=size, max_image_size=size, do_image_splitting=False),
                     video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
                     tokenizer=tok, image_seq_len=4).save_pretrained(folder)
    return folder


def _hydra(obj) -> str:
    if isinstance(obj, dict):
        return "{" + ",".join(f"{k}:{_hydra(v)}" for k, v in obj.items()) + "}"
    if isinstance(obj, (list, tuple)):
        return "[" + ",".join(_hydra(v) for v in obj) + "]"
    return str(obj)


def overrides(policy_type: str, assets: Path) -> list[str]:
    """Command-line overrides of a tiny ``policy=<type>`` run (assets from :func:`write_assets`)."""
    small = {"tokenizer_max_length": 24, "max_state_dim": 8, "max_action_dim": 8}
    out = [f"policy={policy_type}", "policy.chunk=8", "policy.execute=4", "policy.batch_size=4",
           "policy.steps=3", "policy.checkpoint_every=2", "policy.precision=fp32", "policy.lr=1e-3"]
    if policy_type == "smolvla":
        small.update(vlm_model_name=str(assets / "smolvlm"), load_vlm_weights=False, resize_imgs_with_padding=[32, 32])
    else:
        small.update(image_resolution=[28, 28])
        out += [f"policy.tokenizer={assets / 'tokenizer'}", *(f"+policy.sizes.{k}={_hydra(v)}" for k, v in PI_SIZES.items())]
    return [*out, *(f"+policy.lerobot.{k}={_hydra(v)}" for k, v in small.items())]


def write_assets(root: Path) -> Path:
    write_tokenizer(root / "tokenizer")
    write_tiny_smolvlm(root / "smolvlm")
    return root
