"""The one optimisation loop (pipeline/training/loop.py): schedule, cadence, resume, NaN guard."""

from __future__ import annotations

import copy

import pytest
import torch

from pipeline.training.loop import Loop
from pipeline.training.schedule import cosine_warmup


def _problem(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x, w_true = torch.randn(64, 3, generator=g), torch.tensor([1.0, -2.0, 0.5])
    y = x @ w_true
    model = torch.nn.Linear(3, 1, bias=False)
    torch.nn.init.zeros_(model.weight)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)

    def step_fn(step: int):
        loss = ((model(x).squeeze(1) - y) ** 2).mean()
        return loss, lambda: {"mse": float(loss.detach())}

    return model, opt, step_fn


def test_the_loop_follows_the_schedule_and_its_log_and_checkpoint_cadence():
    model, opt, step_fn = _problem()
    lrs, logs, saves = [], [], []

    def recording(step):
        lrs.append(opt.param_groups[0]["lr"])
        return step_fn(step)

    Loop(opt, 10, 0.05, log_every=4, on_log=lambda m, s: logs.append((s, m["mse"])), checkpoint_every=3,
         save=saves.append, save_last=True, progress=False).run(recording)
    assert lrs == pytest.approx([cosine_warmup(k, 10, 0.05) for k in range(10)])
    assert [s for s, _ in logs] == [4, 8, 10] and logs[-1][1] < logs[0][1]  # it learns
    assert saves == [3, 6, 9, 10]


class Killed(Exception):
    pass


def test_a_loop_resumed_from_its_checkpoint_ends_where_one_run_ends():
    whole, opt, step_fn = _problem()
    Loop(opt, 12, 0.05, progress=False).run(step_fn)

    model, opt, step_fn = _problem()
    saved = {}

    def save_then_die(step: int) -> None:  # a checkpoint at step 5, then the process is killed
        saved.update(step=step, model=copy.deepcopy(model.state_dict()), opt=copy.deepcopy(opt.state_dict()))
        raise Killed

    with pytest.raises(Killed):
        Loop(opt, 12, 0.05, checkpoint_every=5, save=save_then_die, progress=False).run(step_fn)
    resumed, opt, step_fn = _problem()
    resumed.load_state_dict(saved["model"])
    opt.load_state_dict(saved["opt"])
    assert Loop(opt, 12, 0.05, step=saved["step"], progress=False).run(step_fn) == 12
    assert torch.equal(resumed.weight, whole.weight)


def test_a_non_finite_loss_stops_the_guarded_loop_with_one_line():
    model, opt, _ = _problem()

    def nan_at_3(step: int):
        return model.weight.sum() * (float("nan") if step == 2 else 1.0), None

    with pytest.raises(FloatingPointError, match="loss is nan at step 3") as e:
        Loop(opt, 10, 0.05, desc="toy", nan_guard=True, progress=False).run(nan_at_3)
    assert "\n" not in str(e.value) and torch.isfinite(model.weight).all()  # stopped before the step


def test_gradient_norm_clip_and_after_step_hook():
    model, opt, step_fn = _problem()
    seen = []

    def clipped(step: int):
        loss, report = step_fn(step)
        return loss * 1e6, report

    def after() -> None:  # after the optimiser step: the clipped gradient is what it used
        seen.append(float(model.weight.grad.norm()))

    Loop(opt, 3, 0.05, clip=0.5, params=list(model.parameters()), after_step=after, progress=False).run(clipped)
    assert len(seen) == 3 and max(seen) == pytest.approx(0.5, rel=1e-4)
