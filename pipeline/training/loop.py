"""The one optimisation loop every trainer of the project runs.

A trainer gives :class:`Loop` its optimiser, its step count and a *step function*; the loop
holds everything else:

- the learning rate of each step (:func:`~pipeline.training.schedule.cosine_warmup` by
  default, a constant one with ``schedule=None``, or a torch scheduler stepped after each step);
- zeroing the gradients, then the step function (the forward pass, whose loss the loop
  back-propagates; or, for gradient accumulation, one :meth:`Loop.backward` per micro-batch,
  under :meth:`Loop.autocast`);
- the sum of the gradients over processes (``dist``), fp16 loss scaling (``scaler``), the
  gradient-norm clip, the optimiser step;
- the NaN guard: a step whose loss is not finite stops the loop with one line (``nan_guard``);
- the progress bar, logging every ``log_every`` steps, and a checkpoint (``save``) every
  ``checkpoint_every`` steps; ``step`` starts where a resumed trainer left off.

The step functions: the policy's weighted flow-matching loss
(:mod:`pipeline.training.finetune`), the embedded world model's four phases
(:mod:`pipeline.world_models.train_tiny`), Ctrl-World's denoising loss
(:mod:`pipeline.world_models.train_ctrl_world`), the safety-margin critic
(:mod:`pipeline.critics.train_margin`) and the OOD density (:mod:`pipeline.steering.ood`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from pipeline.training.schedule import cosine_warmup

#: a step function: ``step -> (loss, metrics)``: the loop back-propagates ``loss`` (None: the
#: function called :meth:`Loop.backward` on each micro-batch itself); ``metrics`` is a dict of
#: floats, or a thunk computing one that is called only on the log steps (None: nothing to log)
StepFn = Callable[[int], "tuple[torch.Tensor | None, dict | Callable[[], dict] | None]"]


def all_reduce_grads(params: list[torch.nn.Parameter]) -> None:
    """Sum every parameter's gradient over the processes (a missing one counts as zero), in one
    flat buffer."""
    import torch.distributed as td
    from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors

    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = _flatten_dense_tensors(grads)
    td.all_reduce(flat, op=td.ReduceOp.SUM)
    for p, g in zip(params, _unflatten_dense_tensors(flat, grads)):
        p.grad = g


@dataclass
class Loop:
    """``total`` optimiser steps of ``opt`` at peak learning rate ``lr``.

    Args:
        schedule: ``step, total, lr -> lr`` (default: cosine warm-up); None: the optimiser's own
            learning rate is left as it is (a constant one, or ``scheduler``'s).
        scheduler: a torch LR scheduler stepped after every optimiser step.
        params: the trained parameters (the gradient sum and the clip).
        dist: the processes (:class:`~pipeline.distributed.Dist`); None: one.
        clip: the global gradient-norm clip (None: none).
        scaler: a ``torch.amp.GradScaler`` (fp16); gradients are unscaled before the clip.
        amp: the autocast dtype of :meth:`autocast` (None: fp32).
        nan_guard: stop with a ``FloatingPointError`` on a non-finite loss.
        log_every / on_log: ``on_log(metrics, step)`` after every ``log_every``-th step and the last.
        after_step: called after every optimiser step (an EMA of the weights).
        checkpoint_every / save: ``save(step)`` after every ``checkpoint_every``-th step
            (``save_last``: and after the last).
        desc / progress: the progress bar (shown by the main process only).
    """

    opt: torch.optim.Optimizer
    total: int
    lr: float
    desc: str = "training"
    step: int = 0
    schedule: Callable[[int, int, float], float] | None = cosine_warmup
    scheduler: Any = None
    params: list | None = None
    dist: Any = None
    clip: float | None = None
    scaler: Any = None
    amp: torch.dtype | None = None
    device: str = "cpu"
    nan_guard: bool = False
    after_step: Callable[[], None] | None = None
    log_every: int = 50
    on_log: Callable[[dict, int], None] | None = None
    checkpoint_every: int | None = None
    save: Callable[[int], None] | None = None
    save_last: bool = False
    progress: bool = True
    postfix: Callable[[dict], dict] | None = None

    @property
    def _multi(self) -> bool:
        return self.dist is not None and self.dist.enabled

    def autocast(self):
        """The forward passes' autocast context (a no-op in fp32)."""
        if self.amp is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device, dtype=self.amp)

    def backward(self, loss: torch.Tensor) -> None:
        """Back-propagate one (micro-)batch's loss, scaled under fp16; the NaN guard."""
        if self.nan_guard and not bool(torch.isfinite(loss.detach()).all()):
            raise FloatingPointError(f"{self.desc}: the loss is {float(loss.detach())} at step {self.step + 1}; "
                                     "lower the learning rate or check the data for NaN/inf")
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def _apply(self) -> None:
        if self._multi:  # summed before unscaling: every process sees the same inf/NaN check
            all_reduce_grads(self.params)
        if self.scaler is not None:
            self.scaler.unscale_(self.opt)
        if self.clip is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.clip)
        if self.scaler is not None:
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        if self.scheduler is not None:
            self.scheduler.step()
        if self.after_step is not None:
            self.after_step()

    def run(self, step_fn: StepFn) -> int:
        """Run ``step_fn`` from ``self.step`` to ``total``; returns the last step."""
        from tqdm.auto import tqdm

        main = self.dist is None or self.dist.is_main
        with tqdm(total=self.total, initial=self.step, desc=self.desc, leave=False, dynamic_ncols=True,
                  mininterval=1.0, disable=not (self.progress and main)) as bar:
            while self.step < self.total:
                if self.schedule is not None:
                    for g in self.opt.param_groups:
                        g["lr"] = self.schedule(self.step, self.total, self.lr)
                self.opt.zero_grad(set_to_none=True)
                loss, report = step_fn(self.step)
                if loss is not None:
                    self.backward(loss)
                self._apply()
                self.step += 1
                bar.update(1)
                if self.step % self.log_every == 0 or self.step == self.total:
                    metrics = report() if callable(report) else (report or {})
                    if metrics and self.on_log is not None:
                        self.on_log(metrics, self.step)
                    if metrics and main:
                        shown = self.postfix(metrics) if self.postfix else metrics
                        bar.set_postfix({k.rsplit("/", 1)[-1]: f"{v:.3g}" for k, v in shown.items()})
                if self.save is not None and ((self.checkpoint_every and self.step % self.checkpoint_every == 0)
                                              or (self.save_last and self.step == self.total)):
                    self.save(self.step)
        return self.step
