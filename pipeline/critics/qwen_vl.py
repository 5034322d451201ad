"""Qwen-VL critic (paper Sec. 4.1, eq. "VLM token difference"): the log-odds of the single
answer token that means failure.

``score = sign * (log p(Yes | video, prompt) - log p(No | video, prompt))`` at the first
answer position, with ``sign = +1`` when the data card's ``failure_answer`` is ``yes`` and
``-1`` when it is ``no``: positive when the model thinks the failure happened.

The input is the paper's multi-view prompt: for each camera view a label line
(``"<view> camera view:"``) followed by that view's frames as separate images, then the
data card's question; the chat template's generation prompt is added and thinking is
switched off where the template has it. The model and its processor are loaded with
``transformers`` (Qwen3-VL, Qwen2.5-VL or Qwen2-VL; hub id or local folder), frozen.

The processor's pixel pipeline is re-implemented in torch (:class:`QwenPixels`) so that
gradients reach the generated video: Qwen's ``smart_resize`` target size (multiples of
``patch_size * merge_size`` within the processor's pixel budget), antialiased bicubic
resize, rescale + normalise with its mean and std, each image repeated
``temporal_patch_size`` times and cut into the flattened patch sequence in the
processor's order. The processor itself is run once per input size for the token ids and
the image grid (placeholder counts), never for the pixels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from pipeline.critics.base import Critic

FORMAT = "pipeline.qwen_vl_critic/1"
#: model_type values of the transformers classes this critic drives
SUPPORTED = ("qwen3_vl", "qwen2_5_vl", "qwen2_vl")


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen's target size: both sides multiples of ``factor``, area within [min, max] pixels,
    aspect ratio kept as well as that allows (the processor's own rule)."""
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"frames of {height}x{width}: aspect ratio above 200 is not supported by Qwen-VL")
    h = max(factor, round(height / factor) * factor)
    w = max(factor, round(width / factor) * factor)
    if h * w > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h = max(factor, math.floor(height / beta / factor) * factor)
        w = max(factor, math.floor(width / beta / factor) * factor)
    elif h * w < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h = math.ceil(height * beta / factor) * factor
        w = math.ceil(width * beta / factor) * factor
    return h, w


class QwenPixels(torch.nn.Module):
    """Differentiable ``pixel_values`` / ``image_grid_thw`` of a Qwen-VL image processor.

    Images ``(N, 3, H, W)`` in [0, 1] -> ``pixel_values (N * gh * gw, 3 * tp * p * p)`` and
    ``image_grid_thw (N, 3)``, equal to what the processor returns for the same images
    given as 0-255 values.
    """

    def __init__(self, image_processor):
        super().__init__()
        ip = image_processor
        self.patch = int(ip.patch_size)
        self.temporal = int(ip.temporal_patch_size)
        self.merge = int(ip.merge_size)
        size = ip.size
        get = size.get if hasattr(size, "get") else lambda k, d=None: getattr(size, k, d)
        self.min_pixels = int(getattr(ip, "min_pixels", None) or get("shortest_edge"))
        self.max_pixels = int(getattr(ip, "max_pixels", None) or get("longest_edge"))
        self.do_resize = bool(getattr(ip, "do_resize", True))
        self.do_normalize = bool(getattr(ip, "do_normalize", True))
        resample = getattr(ip, "resample", 3)
        resample = getattr(resample, "value", resample)
        modes = {2: "bilinear", 3: "bicubic"}
        if int(resample) not in modes:
            raise ValueError(f"Qwen-VL image processor resample={resample}: only bilinear (2) and bicubic (3) are re-implemented")
        self.mode = modes[int(resample)]
        mean = ip.image_mean if self.do_normalize else [0.0, 0.0, 0.0]
        std = ip.image_std if self.do_normalize else [1.0, 1.0, 1.0]
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        if not self.do_resize:
            return height, width
        return smart_resize(height, width, self.patch * self.merge, self.min_pixels, self.max_pixels)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        N, C, H, W = images.shape
        h, w = self.target_size(H, W)
        x = images.float()
        if (h, w) != (H, W):
            x = F.interpolate(x, size=(h, w), mode=self.mode, align_corners=False, antialias=True)
        x = (x - self.mean) / self.std
        p, m, tp = self.patch, self.merge, self.temporal
        gh, gw = h // p, w // p
        x = x[:, None].expand(N, tp, C, h, w)  # one image = tp identical temporal slices
        x = x.reshape(N, tp, C, gh // m, m, p, gw // m, m, p)
        x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)  # N, gh/m, gw/m, m, m, C, tp, p, p
        pixels = x.reshape(N * gh * gw, C * tp * p * p)
        grid = torch.tensor([[1, gh, gw]] * N, dtype=torch.long, device=images.device)
        return pixels, grid


def answer_token_id(tokenizer, word: str) -> int:
    """The id of ``word`` as one token of ``tokenizer``; ``ValueError`` when it is not one."""
    ids = tokenizer.encode(word, add_special_tokens=False)
    unk = getattr(tokenizer, "unk_token_id", None)
    if len(ids) != 1 or (unk is not None and ids[0] == unk):
        pieces = tokenizer.convert_ids_to_tokens(ids)
        raise ValueError(f"the answer {word!r} is not a single token of this tokenizer (it encodes to {pieces}); "
                         "set critic.yes_token / critic.no_token to words that are")
    return int(ids[0])


def view_label(view: str) -> str:
    """``exterior_1_left`` -> ``exterior 1 left camera view:``."""
    return f"{view.replace('_', ' ')} camera view:"


class QwenVLCritic(Critic):
    name = "qwen_vl"

    def __init__(self, model, processor, prompt: str, failure_answer: str, views: list[str],
                 frames: int = 5, yes_token: str = "Yes", no_token: str = "No", scale: float = 1.0,
                 threshold: float = 0.0, gradient_checkpointing: bool = True, source: str = ""):
        super().__init__()
        model_type = getattr(model.config, "model_type", "")
        if model_type not in SUPPORTED:
            raise ValueError(f"model type {model_type!r} is not a Qwen-VL model ({', '.join(SUPPORTED)})")
        if not prompt:
            raise ValueError("the Qwen-VL critic needs a prompt (the data card's failure.prompt)")
        if str(failure_answer).lower() not in ("yes", "no"):
            raise ValueError(f"failure_answer must be 'yes' or 'no', got {failure_answer!r} (data card failure.failure_answer)")
        if frames < 1 or not views:
            raise ValueError("the Qwen-VL critic needs frames >= 1 and at least one view label")
        self.model = model
        for p in self.model.parameters():
            p.requires_grad_(False)
        if gradient_checkpointing:
            # HF layers checkpoint only in training mode; Qwen-VL has no dropout or batch norm
            # in use at inference (dropout rates are 0), so train() changes nothing else.
            self.model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
            self.model.train()
        else:
            self.model.eval()
        self.processor = processor
        self.pixels = QwenPixels(processor.image_processor)
        self.prompt, self.failure_answer = str(prompt), str(failure_answer).lower()
        self.views, self.frames = [str(v) for v in views], int(frames)
        self.yes_token, self.no_token = yes_token, no_token
        self.yes_id = answer_token_id(processor.tokenizer, yes_token)
        self.no_id = answer_token_id(processor.tokenizer, no_token)
        if self.yes_id == self.no_id:
            raise ValueError(f"the answers {yes_token!r} and {no_token!r} are the same token")
        self.scale, self.threshold = float(scale), float(threshold)
        self.gradient_checkpointing = bool(gradient_checkpointing)
        self.source = source
        self._text_cache: dict = {}

    # --- loading -----------------------------------------------------------------------------
    @staticmethod
    def resolve_dtype(dtype: str) -> torch.dtype:
        if dtype == "auto":
            if torch.cuda.is_available():
                return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            return torch.float32
        table = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
        if dtype not in table:
            raise ValueError(f"critic.dtype={dtype!r}: choose auto, float32, bfloat16 or float16")
        return table[dtype]

    @classmethod
    def from_pretrained(cls, path: str, prompt: str, failure_answer: str, views: list[str],
                        dtype: str = "auto", **kw) -> QwenVLCritic:
        from transformers import AutoConfig, AutoModelForImageTextToText, AutoProcessor

        config = AutoConfig.from_pretrained(path)
        if config.model_type not in SUPPORTED:
            raise ValueError(f"{path} holds a {config.model_type!r} model, not Qwen-VL ({', '.join(SUPPORTED)})")
        processor = AutoProcessor.from_pretrained(path)
        # the cheap checks first: a wrong answer word fails before gigabytes of weights load
        for word in (kw.get("yes_token", "Yes"), kw.get("no_token", "No")):
            answer_token_id(processor.tokenizer, word)
        if str(failure_answer).lower() not in ("yes", "no"):
            raise ValueError(f"failure_answer must be 'yes' or 'no', got {failure_answer!r} (data card failure.failure_answer)")
        model = AutoModelForImageTextToText.from_pretrained(path, dtype=cls.resolve_dtype(dtype))
        return cls(model, processor, prompt, failure_answer, views, source=str(path), **kw)

    def checkpoint(self) -> dict:
        return {"format": FORMAT, "model": self.source, "prompt": self.prompt, "failure_answer": self.failure_answer,
                "views": self.views, "frames": self.frames, "yes_token": self.yes_token, "no_token": self.no_token,
                "scale": self.scale, "threshold": self.threshold,
                "gradient_checkpointing": self.gradient_checkpointing}

    @classmethod
    def from_checkpoint(cls, ckpt: dict, dtype: str | None = None) -> QwenVLCritic:
        """The critic ``critic.pt`` records; ``dtype``: None, the recorded one (default ``auto``)."""
        dtype = dtype or ckpt.get("dtype", "auto")
        return cls.from_pretrained(ckpt["model"], ckpt["prompt"], ckpt["failure_answer"], ckpt["views"], dtype=dtype,
                                   frames=ckpt["frames"], yes_token=ckpt["yes_token"], no_token=ckpt["no_token"],
                                   scale=ckpt["scale"], threshold=ckpt["threshold"],
                                   gradient_checkpointing=ckpt["gradient_checkpointing"])

    # --- the prompt ------------------------------------------------------------------------
    def messages(self, prompt: str, frames: int) -> list[dict]:
        content: list[dict] = []
        for v in self.views:
            content.append({"type": "text", "text": view_label(v)})
            content.extend({"type": "image"} for _ in range(frames))
        content.append({"type": "text", "text": prompt})
        return [{"role": "user", "content": content}]

    def chat_text(self, prompt: str, frames: int) -> str:
        """The rendered chat: the generation prompt added, thinking off where the template has the switch."""
        extra = {"enable_thinking": False} if "enable_thinking" in str(self.processor.chat_template) else {}
        return self.processor.apply_chat_template(self.messages(prompt, frames), tokenize=False,
                                                  add_generation_prompt=True, **extra)

    def text_inputs(self, prompt: str, frames: int, height: int, width: int) -> dict:
        """Token ids, attention mask, token types and image grid of one video (cached per size)."""
        key = (prompt, frames, height, width)
        if key not in self._text_cache:
            text = self.chat_text(prompt, frames)
            blank = [torch.zeros(3, height, width) for _ in range(len(self.views) * frames)]
            enc = self.processor(text=[text], images=blank, return_tensors="pt")
            _, grid = self.pixels(torch.zeros(1, 3, height, width))
            if not torch.equal(enc["image_grid_thw"][0].cpu(), grid[0].cpu()):
                raise RuntimeError(f"image grid {grid[0].tolist()} differs from the processor's "
                                   f"{enc['image_grid_thw'][0].tolist()}: the pixel re-implementation is out of date")
            self._text_cache[key] = {k: v for k, v in enc.items() if k not in ("pixel_values",)}
        return self._text_cache[key]

    # --- the score ---------------------------------------------------------------------------
    def select_frames(self, video: torch.Tensor) -> torch.Tensor:
        T = video.shape[2]
        n = min(self.frames, T)
        idx = torch.linspace(0, T - 1, n, device=video.device).round().long()
        return video[:, :, idx]

    def log_odds(self, video: torch.Tensor, prompt: str | None = None) -> torch.Tensor:
        """``(B, V, T, 3, H, W)`` in [0, 1] -> ``(B,)`` log p(yes) - log p(no) (differentiable)."""
        B, V = video.shape[:2]
        if V != len(self.views):
            raise ValueError(f"video has {V} views, the critic was set up for {len(self.views)} ({self.views})")
        clip = self.select_frames(video)
        n, H, W = clip.shape[2], clip.shape[-2], clip.shape[-1]
        enc = self.text_inputs(prompt or self.prompt, n, H, W)
        dev = self.pixels.mean.device
        dtype = next(self.model.parameters()).dtype
        pixels, grid = self.pixels(clip.reshape(B * V * n, 3, H, W).to(dev))
        batch = {k: v.to(dev).repeat(B, *([1] * (v.dim() - 1))) for k, v in enc.items() if k != "image_grid_thw"}
        out = self.model(**batch, pixel_values=pixels.to(dtype), image_grid_thw=grid, use_cache=False,
                         logits_to_keep=1)
        lp = out.logits[:, -1].float().log_softmax(-1)
        return lp[:, self.yes_id] - lp[:, self.no_id]

    def score(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        prompt, answer = self.prompt, self.failure_answer
        if spec is not None and getattr(spec, "prompt", None):
            prompt = spec.prompt
            answer = str(spec.failure_answer or answer).lower()
        sign = 1.0 if answer == "yes" else -1.0
        return self.scale * sign * self.log_odds(video, prompt)


def prepare(cfg, ctx) -> dict:
    """``stage=train_critic critic=qwen_vl``: load the model once (a bad path, a card without a question or an
    answer word that is not one token fails here, before any steering) and write ``critic.pt``
    = ``{"format": "pipeline.qwen_vl_critic/1", "model", "prompt", "failure_answer", "views", ...}``."""
    from pipeline.critics import CHECKPOINT
    from pipeline.data.cards import load_card
    from pipeline.errors import UserError
    from pipeline.resources import local_or_hub
    from pipeline.rundir import atomic_write_json
    from pipeline.training.checkpoint import save_state

    c, out = cfg.critic, ctx.out
    card = load_card(cfg.dataset.card)
    f = card.failure
    if not f.prompt:
        raise UserError(f"data card '{card.name}' has no failure.prompt; critic=qwen_vl asks the model that question "
                        "(add a Yes/No question to the card, or choose another critic)")
    if str(f.failure_answer or "").lower() not in ("yes", "no"):
        raise UserError(f"data card '{card.name}': failure.failure_answer must be yes or no (the answer that means "
                        f"the task failed), got {f.failure_answer!r}")
    views = list(c.views) or list(card.cameras.values())
    if len(views) != len(card.cameras):
        raise UserError(f"critic.views has {len(views)} names, data card '{card.name}' has {len(card.cameras)} cameras; "
                        "give one name per camera (or none, for the card's own)")
    model = local_or_hub(c.model)
    try:
        critic = QwenVLCritic.from_pretrained(model, f.prompt, f.failure_answer, views, dtype=c.dtype, frames=c.frames,
                                              yes_token=c.yes_token, no_token=c.no_token, scale=c.scale,
                                              threshold=float(f.threshold),
                                              gradient_checkpointing=c.gradient_checkpointing)
    except ValueError as e:
        raise UserError(f"critic=qwen_vl: {str(e).splitlines()[0][:300]}") from None
    except OSError as e:
        raise UserError(f"critic.model={c.model} could not be loaded as a Qwen-VL model and processor "
                        f"({str(e).splitlines()[0][:160]}); give a local folder holding both (or a reachable hub id)") from None
    save_state(out / CHECKPOINT, {**critic.checkpoint(), "dtype": c.dtype})
    metrics = {"critic": "qwen_vl", "model": model, "model_type": critic.model.config.model_type,
               "prompt": f.prompt, "failure_answer": critic.failure_answer, "views": views, "frames": critic.frames,
               "answer_tokens": {c.yes_token: critic.yes_id, c.no_token: critic.no_id},
               "parameters": int(sum(p.numel() for p in critic.model.parameters()))}
    atomic_write_json(out / "metrics.json", metrics)
    print(f"[train_critic] critic=qwen_vl from {model} ({metrics['model_type']}): nothing to train; asks {f.prompt!r}, "
          f"failure answer {critic.failure_answer!r}, {len(views)} view(s) x {critic.frames} frame(s)")
    return {"critic": "qwen_vl", "model": model}
