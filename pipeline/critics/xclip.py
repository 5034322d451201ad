"""X-CLIP critic (paper Appendix C.3): the difference of cosine similarities of the video to
a positive and to negative text descriptions.

``score = cos(v, t_+) - mean_j cos(v, t_-j)``, with ``t_+`` the description of the failure
event (the paper's first text description) and ``t_-j`` the alternatives; positive when the
video looks more like the failure. Loaded from a hub id or a local folder with
``transformers``' own ``XCLIPModel`` and ``XCLIPProcessor``; frozen. The processor's pixel
pipeline is re-implemented in torch so that gradients reach the video: ``num_frames`` frames
sampled evenly over the clip, resized (bilinear, antialiased) so the short side is the
processor's ``shortest_edge``, centre-cropped to its ``crop_size``, normalised with its
mean and std. Several camera views are scored one by one and averaged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pipeline.critics.base import Critic

FORMAT = "pipeline.xclip_critic/1"


class XClipCritic(Critic):
    name = "xclip"

    def __init__(self, model, tokenizer, image_processor, positive: str, negatives: list[str],
                 threshold: float = 0.0, scale: float = 1.0):
        super().__init__()
        if not positive or not negatives:
            raise ValueError("the X-CLIP critic needs a positive description and at least one negative one")
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.threshold, self.scale = float(threshold), float(scale)
        self.prompts = [positive, *negatives]
        tok = tokenizer(self.prompts, padding=True, return_tensors="pt")
        self.register_buffer("input_ids", tok["input_ids"], persistent=False)
        self.register_buffer("attention_mask", tok["attention_mask"], persistent=False)
        ip = image_processor
        self.frames = int(model.config.vision_config.num_frames)
        size = ip.size.get("shortest_edge") or min(ip.size.get("height", 224), ip.size.get("width", 224))
        self.short_side = int(size)
        self.crop = (int(ip.crop_size["height"]), int(ip.crop_size["width"])) if ip.do_center_crop else None
        self.register_buffer("mean", torch.tensor(ip.image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(ip.image_std).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "XClipCritic":
        """The critic ``critic.pt`` records (``stage=train_critic critic=xclip``: model and prompts)."""
        return cls.from_pretrained(ckpt["model"], ckpt["positive"], ckpt["negatives"], scale=ckpt.get("scale", 1.0))

    @classmethod
    def from_pretrained(cls, path: str, positive: str, negatives: list[str], **kw) -> "XClipCritic":
        from transformers import XCLIPModel, XCLIPProcessor

        proc = XCLIPProcessor.from_pretrained(path)
        return cls(XCLIPModel.from_pretrained(path), proc.tokenizer, proc.image_processor, positive, negatives, **kw)

    # --- pixels ----------------------------------------------------------------------------
    def pixel_values(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, T, 3, H, W)`` in [0, 1] -> ``(N, num_frames, 3, h, w)`` model input (differentiable)."""
        N, T = frames.shape[:2]
        idx = torch.linspace(0, T - 1, self.frames, device=frames.device).round().long()
        x = frames[:, idx].flatten(0, 1)
        H, W = x.shape[-2:]
        if min(H, W) != self.short_side:
            s = self.short_side / min(H, W)
            x = F.interpolate(x, size=(max(1, round(H * s)), max(1, round(W * s))), mode="bilinear",
                              align_corners=False, antialias=True)
        if self.crop is not None:
            ch, cw = self.crop
            top, left = (x.shape[-2] - ch) // 2, (x.shape[-1] - cw) // 2
            x = x[..., top:top + ch, left:left + cw]
        x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        return x.view(N, self.frames, *x.shape[1:])

    # --- the score ---------------------------------------------------------------------------
    def similarities(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, V, T, 3, H, W)`` -> ``(B, V, prompts)`` cosine similarities."""
        B, V = video.shape[:2]
        px = self.pixel_values(video.flatten(0, 1)).to(next(self.model.parameters()).dtype)
        out = self.model(input_ids=self.input_ids, attention_mask=self.attention_mask, pixel_values=px)
        v = F.normalize(out.video_embeds.float(), dim=-1)  # (B V, d)
        t = F.normalize(out.text_embeds.float(), dim=-1)  # (B V, prompts, d): text conditioned on the video
        return (t * v[:, None]).sum(-1).view(B, V, -1)

    def score(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        sim = self.similarities(video)
        return self.scale * (sim[..., 0] - sim[..., 1:].mean(-1)).mean(1)


def prepare(cfg, ctx) -> dict:
    """``stage=train_critic critic=xclip``: load the model once (a bad path fails here, before any steering) and
    write ``critic.pt`` = ``{"format": "pipeline.xclip_critic/1", "model", "positive", "negatives", "scale"}``."""
    from pipeline.critics import CHECKPOINT
    from pipeline.errors import UserError
    from pipeline.resources import local_or_hub
    from pipeline.rundir import atomic_write_json
    from pipeline.training.checkpoint import save_state

    c, out = cfg.critic, ctx.out
    model = local_or_hub(c.model)
    try:
        critic = XClipCritic.from_pretrained(model, c.positive, list(c.negatives), scale=c.scale)
    except (OSError, ValueError) as e:
        raise UserError(f"critic.model={c.model} could not be loaded as an X-CLIP model and processor "
                        f"({str(e).splitlines()[0][:160]}); give a local folder holding both (or a reachable hub id)") from None
    save_state(out / CHECKPOINT, {"format": FORMAT, "model": model, "positive": c.positive,
                                      "negatives": list(c.negatives), "scale": float(c.scale)})
    metrics = {"critic": "xclip", "model": model, "prompts": critic.prompts, "frames": critic.frames,
               "parameters": int(sum(p.numel() for p in critic.model.parameters()))}
    atomic_write_json(out / "metrics.json", metrics)
    print(f"[train_critic] critic=xclip from {model}: nothing to train; positive {c.positive!r}, "
          f"{len(c.negatives)} negative(s)")
    return {"critic": "xclip", "model": model}
