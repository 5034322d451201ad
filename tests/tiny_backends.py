"""Tiny randomly initialised real-backend models, written to local folders by the tests (no hub).

``write_tiny_qwen3_vl(folder)``: a Qwen3-VL of transformers' own classes with a
``tokenizers`` word-level tokenizer that holds Qwen's special tokens and single-token
"Yes" / "No", a Qwen-style chat template (with the thinking switch), and the Qwen3-VL
image-processing settings (patch 16, merge 2, temporal patch 2, mean/std 0.5) at a small
pixel budget so that the model stays fast on the CPU.
"""

from __future__ import annotations

from pathlib import Path

QWEN_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                "<|image_pad|>", "<|video_pad|>", "<think>", "</think>"]

# A Qwen-style template: images as <|vision_start|><|image_pad|><|vision_end|>, text parts verbatim,
# and the empty thinking block that Qwen3 templates insert when enable_thinking is false.
QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "<|im_start|>{{ message.role }}{{ '\\n' }}"
    "{% if message.content is string %}{{ message.content }}{% else %}"
    "{% for c in message.content %}"
    "{% if c.type == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif c.type == 'text' %}{{ c.text }}{{ '\\n' }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>{{ '\\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant{{ '\\n' }}"
    "{% if enable_thinking is defined and not enable_thinking %}<think>{{ '\\n\\n' }}</think>{{ '\\n\\n' }}{% endif %}"
    "{% endif %}"
)

WORDS = ("yes no are is the two blocks stacked respond with a single word or camera view top left right wrist "
         "exterior 1 2 car red disc inside of did enter ? : . ,").split()

#: Qwen3-VL image-processing settings (the released preprocessor config), full pixel budget
QWEN3_VL_IMAGE_SETTINGS = dict(patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.5, 0.5, 0.5],
                               image_std=[0.5, 0.5, 0.5], size={"shortest_edge": 65536, "longest_edge": 16777216})


def qwen_tokenizer(with_answers: bool = True):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0}
    for w in WORDS + (["Yes", "No"] if with_answers else []):
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tok.add_special_tokens(QWEN_SPECIAL)
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<|endoftext|>",
                                   eos_token="<|im_end|>")


def qwen_image_processor(**size):
    from transformers import Qwen2VLImageProcessor

    settings = dict(QWEN3_VL_IMAGE_SETTINGS)
    if size:
        settings["size"] = size
    return Qwen2VLImageProcessor(**settings)


def write_tiny_qwen3_vl(folder: Path, with_answers: bool = True, seed: int = 0) -> Path:
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration, Qwen3VLProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    folder = Path(folder)
    tok = qwen_tokenizer(with_answers)
    ip = qwen_image_processor(shortest_edge=32 * 32, longest_edge=64 * 64)
    proc = Qwen3VLProcessor(image_processor=ip, tokenizer=tok, video_processor=Qwen3VLVideoProcessor(),
                            chat_template=QWEN_CHAT_TEMPLATE)
    proc.save_pretrained(folder)
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL}
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=64, intermediate_size=96, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=4096,
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 2, 2],
                                          "mrope_interleaved": True}),
        vision_config=dict(depth=2, hidden_size=32, intermediate_size=48, num_heads=2, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=64,
                           num_position_embeddings=16, deepstack_visual_indexes=[0]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    torch.manual_seed(seed)
    Qwen3VLForConditionalGeneration(cfg).save_pretrained(folder)
    return folder


def write_tiny_qwen2_5_vl(folder: Path, seed: int = 0) -> Path:
    """A tiny Qwen2.5-VL (patch 14, CLIP mean/std, windowed vision attention) with the same tokenizer."""
    import torch
    from transformers import (Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor,
                              Qwen2VLImageProcessor)
    from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

    folder = Path(folder)
    tok = qwen_tokenizer(True)
    ip = Qwen2VLImageProcessor(patch_size=14, temporal_patch_size=2, merge_size=2,
                               image_mean=[0.48145466, 0.4578275, 0.40821073],
                               image_std=[0.26862954, 0.26130258, 0.27577711],
                               size={"shortest_edge": 28 * 28, "longest_edge": 56 * 56})
    Qwen2_5_VLProcessor(image_processor=ip, tokenizer=tok, video_processor=Qwen2VLVideoProcessor(),
                        chat_template=QWEN_CHAT_TEMPLATE).save_pretrained(folder)
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL}
    cfg = Qwen2_5_VLConfig(
        text_config={"vocab_size": len(tok), "hidden_size": 64, "intermediate_size": 96, "num_hidden_layers": 2,
                     "num_attention_heads": 4, "num_key_value_heads": 2, "max_position_embeddings": 4096,
                     "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]}},
        vision_config={"depth": 2, "hidden_size": 32, "intermediate_size": 48, "num_heads": 2, "patch_size": 14,
                       "spatial_merge_size": 2, "temporal_patch_size": 2, "out_hidden_size": 64, "window_size": 56,
                       "fullatt_block_indexes": [1]},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    torch.manual_seed(seed)
    Qwen2_5_VLForConditionalGeneration(cfg).save_pretrained(folder)
    return folder


# --- Ctrl-World -------------------------------------------------------------------------
TINY_UNET = dict(in_channels=8, out_channels=4, block_out_channels=(32, 64),
                 down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
                 up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
                 addition_time_embed_dim=8, projection_class_embeddings_input_dim=24, layers_per_block=1,
                 cross_attention_dim=32, num_attention_heads=(2, 4), num_frames=11)
TINY_VAE = dict(block_out_channels=(32, 32, 32, 32), down_block_types=("DownEncoderBlock2D",) * 4, layers_per_block=1,
                latent_channels=4)
TINY_IMAGE_ENCODER = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=1, num_attention_heads=2,
                          image_size=32, patch_size=8, projection_dim=16)


def write_tiny_svd(folder: Path, seed: int = 0, unet: dict | None = None, vae: dict | None = None,
                   image_encoder: dict | None = TINY_IMAGE_ENCODER) -> Path:
    """An SVD-layout folder (``unet/``, ``vae/``, ``scheduler/``, ``image_encoder/``) of tiny randomly
    initialised diffusers / transformers models: the VAE keeps SVD's 8x downsampling and 4 latent
    channels, the UNet its block types, 8 input channels and added-time embedding (3 ids), the
    image encoder is a CLIP vision tower (``image_encoder=None``: no ``image_encoder/``)."""
    import torch
    from diffusers import AutoencoderKLTemporalDecoder, EulerDiscreteScheduler, UNetSpatioTemporalConditionModel

    from pipeline.world_models.ctrl_world import SVD_SCHEDULER

    folder = Path(folder)
    torch.manual_seed(seed)
    UNetSpatioTemporalConditionModel(**(unet or TINY_UNET)).save_pretrained(folder / "unet")
    AutoencoderKLTemporalDecoder(**(vae or TINY_VAE)).save_pretrained(folder / "vae")
    EulerDiscreteScheduler(**SVD_SCHEDULER).save_pretrained(folder / "scheduler")
    if image_encoder is not None:
        from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

        CLIPVisionModelWithProjection(CLIPVisionConfig(**image_encoder)).save_pretrained(folder / "image_encoder")
    return folder


def char_clip_tokenizer(folder: Path, max_length: int = 77):
    """A CLIP BPE tokenizer over single characters (no merges), its files written to ``folder``."""
    import json
    import string

    from transformers import CLIPTokenizer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase + string.digits + ".,?!'-":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), pad_token="<|endoftext|>",
                         model_max_length=max_length)


def write_tiny_clip_text(folder: Path, seed: int = 0, **config) -> Path:
    """A CLIP text model with projection (projection 16: the Ctrl-World tokens of width 32 repeat
    it twice, as 512 -> 1024 at real size; ``config`` overrides the tiny sizes) and a
    character-level CLIP tokenizer."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    folder = Path(folder)
    tok = char_clip_tokenizer(folder, 16)
    tok.save_pretrained(folder)
    torch.manual_seed(seed)
    sizes = {"hidden_size": 32, "intermediate_size": 37, "num_hidden_layers": 1, "num_attention_heads": 2,
             "max_position_embeddings": 16, "projection_dim": 16, **config, "vocab_size": len(tok)}
    CLIPTextModelWithProjection(CLIPTextConfig(**sizes)).save_pretrained(folder)
    return folder


def tiny_ctrl_world_spec(**kw):
    from pipeline.world_models.ctrl_world import CtrlWorldSpec

    return CtrlWorldSpec(**{"height": 32, "width": 48, "action_hidden": 32, "sampling_steps": 3, **kw})


def write_tiny_ctrl_world(folder: Path, seed: int = 0) -> dict:
    """SVD and CLIP folders plus a ``checkpoint-10000.pt`` state dict of a tiny Ctrl-World
    (random weights); returns their paths."""
    import torch

    from pipeline.world_models.ctrl_world import CtrlWorld

    folder = Path(folder)
    svd, clip = write_tiny_svd(folder / "svd", seed), write_tiny_clip_text(folder / "clip", seed)
    torch.manual_seed(seed + 1)
    model = CtrlWorld.from_pretrained(tiny_ctrl_world_spec(), svd, clip)
    ckpt = folder / "checkpoint-10000.pt"
    torch.save(model.state_dict(), ckpt)
    return {"svd": svd, "clip": clip, "checkpoint": ckpt}


DROID_CAMERAS = ["observation.images.exterior_1_left", "observation.images.exterior_2_left",
                 "observation.images.wrist_left"]


def write_droid_dataset(root: Path, lengths=(18, 22), size=(32, 48), seed: int = 0) -> Path:
    """A DROID-style LeRobot v3.0 dataset written with lerobot: three cameras (PNG, ``size``),
    ``observation.state.cartesian_position`` (6) + ``observation.state.gripper_position`` (1),
    a joint-velocity ``action`` (7), 15 fps, the block-stacking task (``dataset.card=block_stack``)."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    H, W = size
    cam = {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channel"]}
    features = {**{c: dict(cam) for c in DROID_CAMERAS},
                "observation.state.cartesian_position": {"dtype": "float32", "shape": (6,), "names": None},
                "observation.state.gripper_position": {"dtype": "float32", "shape": (1,), "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None}}
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create("test/droid_block_stack", fps=15, features=features, root=root, use_videos=False)
    yy, xx = np.mgrid[0:H, 0:W]
    for e, T in enumerate(lengths):
        pose = rng.normal(size=6).astype(np.float32) * 0.1
        for t in range(T):
            pose = pose + rng.normal(size=6).astype(np.float32) * 0.02
            frame = {}
            for v, c in enumerate(DROID_CAMERAS):  # a bright blob that moves with the arm, per view
                cy, cx = H / 2 + 8 * pose[v % 3] * H, W / 2 + 8 * pose[(v + 1) % 3] * W
                blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 40.0)
                img = np.stack([blob, 0.5 * blob, np.full_like(blob, 0.2 * v)], -1) * 255
                frame[c] = img.clip(0, 255).astype(np.uint8)
            ds.add_frame({**frame, "observation.state.cartesian_position": pose,
                          "observation.state.gripper_position": np.array([t / T], np.float32),
                          "action": rng.normal(size=7).astype(np.float32),
                          "task": "Stack the orange block on top of the blue block."})
        ds.save_episode()
    ds.finalize()
    return root
