"""GPU check of the real-scale backends: Ctrl-World at its released size (randomly initialised:
SVD's UNet and temporal VAE configurations, CLIP ViT-B/32's text tower) and, optionally, a
Qwen3-VL-4B-sized critic.

Prints one JSON line per measurement:

- ``ctrl_world_window``: seconds to generate one window (5 frames x 3 views at 192x320,
  ``--steps`` EulerDiscrete steps with classifier-free guidance), median of ``--repeats``;
- ``steer_iteration``: seconds and peak GPU memory of one StressDream iteration with the
  approximate gradient (generate the window without a graph, decode it, score it, backpropagate
  the score to the clean latent, the regulariser gradient and the update), with the Qwen-VL
  critic (``--critic qwen_vl``) or a pixel-mean stand-in score (``--critic none``: the world
  model's share alone);
- ``finetune_step``: seconds and peak memory of one fine-tuning step (UNet + pose encoder,
  AdamW, gradient checkpointing, bf16 autocast) on ``--finetune-batch`` clips per process.

    python bench/gpu_ctrl_world.py                      # on a GPU: real size, bf16
    python bench/gpu_ctrl_world.py --size tiny --device cpu --steps 2   # smoke run on the CPU
    python bench/gpu_ctrl_world.py --checkpoint /models/ctrl_world/checkpoint-10000.pt \
        --svd-model /models/stable-video-diffusion-img2vid --clip-model /models/clip-vit-base-patch32

Nothing is downloaded: every model is built from its configuration (or, with ``--checkpoint``,
loaded as ``stage=train_world_model`` loads it: ``CtrlWorld.from_pretrained``, strictly), and
the tokenizers are small ones written to a temporary folder. The poses are raw end-effector
poses inside DROID's 1st-99th percentile range, normalised on the model's own path
(``CtrlWorld.normalize_actions``: DROID's statistics, as the released checkpoint expects).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import interleaved, peak_memory_mb  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tiny_backends import char_clip_tokenizer  # noqa: E402  (the tests' character tokenizer)


def build_ctrl_world(size: str, dtype, device, tmp: Path, checkpoint=None, svd_model=None, clip_model=None):
    """Ctrl-World with DROID's pose statistics (the spec's default): randomly initialised at ``size``, or
    the given checkpoint loaded from the SVD / CLIP folders as ``stage=train_world_model`` loads it."""
    from diffusers import AutoencoderKLTemporalDecoder, EulerDiscreteScheduler
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    from pipeline.world_models.ctrl_world import (SVD_SCHEDULER, CtrlWorld, CtrlWorldSpec, CtrlWorldUNet,
                                                  missing_svd_subfolders)

    if checkpoint is not None:
        missing = missing_svd_subfolders(svd_model, checkpoint)
        if missing:
            raise SystemExit(f"--svd-model {svd_model} has no {missing[0]}/ subfolder")
        spec = CtrlWorldSpec(task="stack the orange block on the blue block")
        return CtrlWorld.from_pretrained(spec, svd_model, clip_model, checkpoint, dtype=dtype).to(device)
    if size == "real":  # SVD img2vid's UNet / VAE configs, CLIP ViT-B/32's text tower
        unet = CtrlWorldUNet()
        vae = AutoencoderKLTemporalDecoder(block_out_channels=(128, 256, 512, 512), layers_per_block=2,
                                           down_block_types=("DownEncoderBlock2D",) * 4, latent_channels=4)
        text = CLIPTextModelWithProjection(CLIPTextConfig(hidden_size=512, intermediate_size=2048,
                                                          num_hidden_layers=12, num_attention_heads=8,
                                                          max_position_embeddings=77, projection_dim=512))
        spec = CtrlWorldSpec(task="stack the orange block on the blue block")
        tok = char_clip_tokenizer(tmp, 77)
    else:
        unet = CtrlWorldUNet(in_channels=8, out_channels=4, block_out_channels=(32, 64),
                             down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
                             up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
                             addition_time_embed_dim=8, projection_class_embeddings_input_dim=24, layers_per_block=1,
                             cross_attention_dim=32, num_attention_heads=(2, 4), num_frames=11)
        vae = AutoencoderKLTemporalDecoder(block_out_channels=(32, 32, 32, 32), layers_per_block=1,
                                           down_block_types=("DownEncoderBlock2D",) * 4, latent_channels=4)
        text = CLIPTextModelWithProjection(CLIPTextConfig(hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                                                          num_attention_heads=2, max_position_embeddings=16,
                                                          projection_dim=16))
        spec = CtrlWorldSpec(height=32, width=48, action_hidden=32, task="stack the blocks")
        tok = char_clip_tokenizer(tmp, 16)
    model = CtrlWorld(spec, unet, vae, text, tok, EulerDiscreteScheduler(**SVD_SCHEDULER))
    return model.to(device=device, dtype=dtype)


def build_qwen(size: str, dtype, device, tmp: Path):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2VLImageProcessor, Qwen3VLConfig
    from transformers import Qwen3VLForConditionalGeneration, Qwen3VLProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    from pipeline.critics.qwen_vl import QwenVLCritic

    special = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
               "<|video_pad|>"]
    vocab = {"<unk>": 0, "Yes": 1, "No": 2}
    for w in "are the two blocks stacked respond with a single word or camera view exterior left wrist 1 2".split():
        vocab.setdefault(w, len(vocab))
    t = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    t.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    t.add_special_tokens(special)
    tok = PreTrainedTokenizerFast(tokenizer_object=t, unk_token="<unk>", pad_token="<|endoftext|>")
    template = ("{% for m in messages %}<|im_start|>{{ m.role }}\n{% for c in m.content %}{% if c.type == 'image' %}"
                "<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c.text }}\n{% endif %}{% endfor %}"
                "<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
    ip = Qwen2VLImageProcessor(patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.5] * 3,
                               image_std=[0.5] * 3, size={"shortest_edge": 65536, "longest_edge": 16777216}
                               if size == "real" else {"shortest_edge": 1024, "longest_edge": 4096})
    proc = Qwen3VLProcessor(image_processor=ip, tokenizer=tok, video_processor=Qwen3VLVideoProcessor(),
                            chat_template=template)
    ids = {s: tok.convert_tokens_to_ids(s) for s in special}
    vocab_size = 151936 if size == "real" else len(tok)
    if size == "real":  # Qwen3-VL-4B-Instruct's sizes
        text = dict(vocab_size=vocab_size, hidden_size=2560, intermediate_size=9728, num_hidden_layers=36,
                    num_attention_heads=32, num_key_value_heads=8, head_dim=128, max_position_embeddings=262144,
                    rope_parameters={"rope_type": "default", "rope_theta": 5e6, "mrope_section": [24, 20, 20],
                                     "mrope_interleaved": True})
        vision = dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, out_hidden_size=2560,
                      num_position_embeddings=2304, deepstack_visual_indexes=[5, 11, 17])
    else:
        text = dict(vocab_size=vocab_size, hidden_size=64, intermediate_size=96, num_hidden_layers=2,
                    num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=4096,
                    rope_parameters={"rope_type": "default", "rope_theta": 1e4, "mrope_section": [4, 2, 2],
                                     "mrope_interleaved": True})
        vision = dict(depth=2, hidden_size=32, intermediate_size=48, num_heads=2, out_hidden_size=64,
                      num_position_embeddings=16, deepstack_visual_indexes=[0])
    cfg = Qwen3VLConfig(text_config=text, vision_config=dict(vision, patch_size=16, spatial_merge_size=2,
                                                             temporal_patch_size=2),
                        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    with torch.device(device):
        model = Qwen3VLForConditionalGeneration(cfg).to(dtype)
    return QwenVLCritic(model, proc, "Are the two blocks stacked? Respond with a single word: Yes or No.", "no",
                        ["exterior_1_left", "exterior_2_left", "wrist_left"], frames=5).to(device)


class PixelMean(torch.nn.Module):
    name, threshold = "pixel_mean", 0.0

    def score(self, video, spec=None):
        return video.mean(dim=(1, 2, 3, 4, 5))


def droid_poses(model, shape, g: torch.Generator) -> torch.Tensor:
    """Raw poses ``(*shape, A)`` uniform inside the model's 1st-99th percentile range (DROID's)."""
    lo, hi = model.action_low.cpu(), model.action_high.cpu()
    return lo + (hi - lo) * torch.rand(*shape, lo.numel(), generator=g)


def finetune_step(model, a, dev) -> dict:
    """One full fine-tuning step of the UNet + pose encoder (AdamW, gradient checkpointing, bf16
    autocast on a GPU) on random latents of ``--finetune-batch`` clips: seconds and peak memory."""
    from pipeline.world_models.train_ctrl_world import draws

    model.unet.float().requires_grad_(True)
    model.action_encoder.float().requires_grad_(True)
    model.unet.enable_gradient_checkpointing()
    params = [p for p in list(model.unet.parameters()) + list(model.action_encoder.parameters())]
    opt = torch.optim.AdamW(params, lr=1e-6)
    b = a.finetune_batch
    C, h, w = model.noise_shape()[1:]
    g = torch.Generator().manual_seed(1)
    lat = torch.randn(b, model.spec.history + model.spec.frames, C, h, w, generator=g).to(dev)
    poses = droid_poses(model, (b, lat.shape[1]), g).to(dev)
    d = {k: v.to(dev) for k, v in draws(model, b, g).items()}
    amp = dev.type == "cuda"
    model.train()

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            loss = model.denoising_loss(lat, poses, d).float().mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()

    step()  # the optimiser's state exists from here on
    t = interleaved({"s": step}, a.repeats, dev)["s"]
    mem = peak_memory_mb(step, dev)
    model.eval()
    return {"name": "finetune_step", "seconds": round(t, 4), "peak_memory_mb": round(mem, 1),
            "batch_per_process": b, "trainable_parameters": int(sum(p.numel() for p in params)),
            "size": a.size, "device": str(dev)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=["real", "tiny"], default="real")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--critic", choices=["qwen_vl", "none"], default="qwen_vl")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--finetune-batch", type=int, default=2,
                    help="clips per process of the fine-tuning step (0: skip it)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--checkpoint", default=None,
                    help="a Ctrl-World state dict (checkpoint-10000.pt) to load instead of random weights")
    ap.add_argument("--svd-model", default=None, help="with --checkpoint: the stable-video-diffusion-img2vid folder")
    ap.add_argument("--clip-model", default=None, help="with --checkpoint: the clip-vit-base-patch32 folder")
    a = ap.parse_args(argv)
    if a.checkpoint and not (a.svd_model and a.clip_model):
        ap.error("--checkpoint needs --svd-model and --clip-model")
    dev = torch.device(a.device)
    dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    from pipeline.config import SteeringConfig
    from pipeline.steering.methods import settings_for
    from pipeline.steering.steerer import Steerer

    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        model = build_ctrl_world(a.size, dtype, dev, Path(tmp), a.checkpoint, a.svd_model, a.clip_model)
        size = "checkpoint" if a.checkpoint else a.size
        critic = build_qwen(a.size, dtype, dev, Path(tmp)) if a.critic == "qwen_vl" else PixelMean()
        built = time.perf_counter() - t0
        params = sum(p.numel() for p in model.parameters())
        g = torch.Generator().manual_seed(0)
        video = torch.rand(1, 3, 1, 3, model.spec.height, model.spec.width, generator=g).to(dev)
        with torch.no_grad():
            z0 = model.encode(video)[:, 0]
        hist = model.first_history(z0, droid_poses(model, (1,), g).to(dev))
        acts = droid_poses(model, (1, 4), g).to(dev)
        eps = torch.randn(1, *model.noise_shape(), generator=g).to(dev)
        ctx = model.context(hist, acts)

        def window():
            return model.sample(eps, ctx, a.steps)

        t_win = interleaved({"w": window}, a.repeats, dev)["w"]
        lines.append({"name": "ctrl_world_window", "seconds": round(t_win, 4), "steps": a.steps,
                      "noise_shape": list(model.noise_shape()), "noise_dim": int(model.noise_dim(None)),
                      "parameters": int(params), "size": size,
                      "pose_stats": model.spec.pose_stats, "device": str(dev), "dtype": str(dtype),
                      "build_s": round(built, 1)})
        settings = settings_for(SteeringConfig(sampling_steps=a.steps), "stressdream", 0)
        steerer = Steerer(model, critic, settings)
        lengths = torch.tensor([4], device=dev)

        def iteration():
            with torch.enable_grad():
                lat, x0 = steerer._window(eps, hist, acts, "approx")
                sc = steerer._score(lat, lengths)
                g_sem = settings.beta * torch.autograd.grad(sc.sum(), x0)[0][:, None]
            return steerer._update(eps[:, None], g_sem, torch.ones(1, dtype=torch.bool, device=dev))

        t_it = interleaved({"i": iteration}, a.repeats, dev)["i"]
        mem = peak_memory_mb(iteration, dev)
        lines.append({"name": "steer_iteration", "seconds": round(t_it, 4), "peak_memory_mb": round(mem, 1),
                      "critic": a.critic, "gradient": "approx", "size": size, "device": str(dev)})
        if a.finetune_batch > 0:
            lines.append({**finetune_step(model, a, dev), "size": size})
    for line in lines:
        print(json.dumps(line), flush=True)
    if a.out:
        with open(a.out, "a") as f:
            for line in lines:
                f.write(json.dumps(line) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
