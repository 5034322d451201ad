"""Diagnostic: how much of a window's turn the imagined frames carry, from recorded frames.

    python bench/window_turn.py --run-dir R [--pairs 1000] [--max-windows 3000] [--edge-margin 0.1] [--mc 256]
        [--json OUT.json]

Takes windows of the ``detection_eval`` pairs (of the first ``--pairs``) that start at least one
window into their pair, conditioned on recorded frames: the window's first frame and, for a
motion-context model, the recorded frame one window earlier (``two_frames``; with
``motion_actions`` also that window's recorded actions) or its own frame twice
(``own_frame_twice``, the imagination's first window). For the mean head's window alone and
for the deterministic path (noise 0, mean head and denoiser), the state head reads the heading of
the window's last imagined frame. Its change from the heading read on the first frame is regressed
on the window's *expected* turn, ``(1 - 2 flip_prob) dt sum(a)`` (the realised turn holds the
flips, which no model can predict):

- ``slope_on_expected``: 1 when the imagined last frame carries the whole expected turn (the
  state head on the recorded last frame, ``recorded_end_frame``, is the instrument's own figure);
  0.8: it turns 20% too little;
- ``chord_lag_on_previous_turn``: the slope of the imagined window's direction (its end position,
  read by the simulator's fitted renderer, minus the recorded start) on the turn of the window
  before, against the true mean direction (0: no lag; a model that takes its heading from the
  chord between its two frames lags by half of the turn it did not see).

``second_window`` follows one window further (:func:`second_window`): from a pair's recorded
frame, window 1 imagined, then window 2 on window 1's imagined history or on the recorded frames;
the error of its change of chord direction is regressed on both windows' expected turns, which
separates what window 2 makes of the turn before it (``err_on_turn1``, the lag) from what it
makes of its own (``err_on_turn2``).

Windows whose start, end or earlier frame lies within ``--edge-margin`` of the arena's edge are
left out (the frame cuts the car there).
"""

from __future__ import annotations

import numpy as np
import torch
from common import detection_run, run_dir_parser, run_sim, write_json
from deterministic_drift import EDGE_MARGIN, _wrap, mc_mean_end


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of ``y`` on ``x`` (with an intercept)."""
    coef, *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)
    return float(coef[0])


def _direction(v: np.ndarray) -> np.ndarray:
    """Angle of 2-d vectors ``(N, 2)``."""
    return np.arctan2(v[:, 1], v[:, 0])


def _starts(frames, episodes, first: int, step: int, offsets: tuple[int, ...], edge: float,
            max_windows: int) -> np.ndarray:
    """Rows ``first, first + step, ...`` of each episode that leave ``step`` frames after them, kept
    where the car is within ``edge`` of the centre at every row ``start + offset``; the first
    ``max_windows``."""
    starts = np.array([int(frames.starts[e]) + s for e in episodes
                       for s in range(first, int(frames.lengths[e]) - step, step)], dtype=np.int64)
    if len(starts):
        inside = np.ones(len(starts), bool)
        for off in offsets:
            inside &= np.abs(frames.state[starts + off, :2]).max(1) <= edge
        starts = starts[inside][:max_windows]
    return starts


def _expected_turn(a: np.ndarray, p) -> np.ndarray:
    """The mean heading change under clipped actions ``a (N, T)``: flips reverse a share of them."""
    return (1 - 2 * p.flip_prob) * p.dt * a.sum(1)


def _end_position(model, lat: torch.Tensor, sim) -> np.ndarray:
    """The position ``(N, 2)`` of a window's last imagined frame, read by the fitted renderer."""
    from pipeline.world_models.metrics import read_frames

    return read_frames(model.decode(lat[:, -1:]).flatten(0, 2), sim).numpy()[:, :2].astype(np.float64)


def _encode(model, frames, rows: np.ndarray) -> torch.Tensor:
    from pipeline.steering.episodes import frames_u8

    return model.encode_frames(frames_u8(frames.images[rows]))


@torch.no_grad()
def measure(model, frames, sim, episodes, max_windows: int, edge_margin: float, mc: int, seed: int) -> dict:
    H, p = model.window, sim.params()
    starts = _starts(frames, episodes, H, H, (-H, 0, H), p.bound - edge_margin, max_windows)
    if len(starts) < 3:
        return {"windows": len(starts)}
    rows = starts[:, None] + np.arange(H)[None]
    a = np.clip(frames.action[rows, 0].astype(np.float64), -p.max_omega, p.max_omega)
    acts = torch.from_numpy(frames.action[rows]).float()

    z_prev, z_cur, z_end = (_encode(model, frames, starts + off) for off in (-H, 0, H))
    state = frames.state.astype(np.float64)
    expected = _expected_turn(a, p)
    prev_turn = _wrap(state[starts, 2] - state[starts - H, 2])

    def heading(z):
        return model.read_latent_state(z[:, None])[:, 0, 2].numpy().astype(np.float64)

    h0 = heading(z_cur)
    mean_end, _ = mc_mean_end(state[starts], a, p, np.random.default_rng(seed), mc)
    true_dir = _direction(mean_end[:, -1] - state[starts, :2])
    out = {
        "windows": len(starts), "expected_turn_abs_mean": float(np.abs(expected).mean()),
        "recorded_end_frame": {"slope_on_expected": _slope(expected, _wrap(heading(z_end) - h0))},
    }
    histories = {"own_frame_twice": z_cur[:, None]}
    if getattr(model.spec, "motion_context", False):
        two = torch.stack([z_prev, z_cur], 1)
        if getattr(model.spec, "motion_actions", False):  # and the earlier window's recorded actions
            from pipeline.world_models.tiny import TinyHistory

            two = TinyHistory(two, torch.from_numpy(frames.action[rows - H]).float())
        histories = {"two_frames": two, **histories}
    for name, hist in histories.items():
        ctx = model.context(hist, acts)
        paths = {"deterministic": model.sample(torch.zeros(len(starts), *model.noise_shape()), ctx)}
        if getattr(model, "mean_net", None) is not None:
            paths = {"mean_head": model.to_latents(torch.zeros(len(starts), H, *model.latent_frame_shape), ctx),
                     **paths}
        for how, lat in paths.items():
            end = _end_position(model, lat, sim)
            dir_err = _wrap(_direction(end - state[starts, :2]) - true_dir)
            out[f"{name}/{how}"] = {
                "slope_on_expected": _slope(expected, _wrap(heading(lat[:, -1]) - h0)),
                "chord_lag_on_previous_turn": _slope(prev_turn, dir_err),
                "end_error_mean": float(np.linalg.norm(end - mean_end[:, -1], axis=1).mean()),
            }
    return out


@torch.no_grad()
def second_window(model, frames, sim, episodes, max_windows: int, edge_margin: float, mc: int, seed: int) -> dict:
    """Window 2 after window 1 (from a pair's recorded frame, as the imagination's first window):
    the change of chord direction from window 1 to window 2 against the true mean path's, its
    error regressed on both windows' expected turns (``err_on_turn1``: what window 2 makes of the
    turn before it; ``err_on_turn2``: of its own). Window 2 is conditioned on window 1's imagined
    (deterministic) history, ``imagined``, or on the recorded frames, ``recorded``; ``*_own_twice``:
    its first frame alone (no earlier frame)."""
    H, p = model.window, sim.params()
    starts = _starts(frames, episodes, 0, 2 * H, (0, H, 2 * H), p.bound - edge_margin, max_windows)
    if len(starts) < 3:
        return {"windows": len(starts)}
    state = frames.state.astype(np.float64)
    rows = starts[:, None] + np.arange(2 * H)[None]
    a = np.clip(frames.action[rows, 0].astype(np.float64), -p.max_omega, p.max_omega)
    acts = [torch.from_numpy(frames.action[rows[:, k * H:(k + 1) * H]]).float() for k in (0, 1)]
    expected = [_expected_turn(a[:, k * H:(k + 1) * H], p) for k in (0, 1)]
    mean, _ = mc_mean_end(state[starts], a, p, np.random.default_rng(seed), mc)
    true_turn = _wrap(_direction(mean[:, 2 * H] - mean[:, H]) - _direction(mean[:, H] - mean[:, 0]))
    z0, z1 = _encode(model, frames, starts), _encode(model, frames, starts + H)
    zero = torch.zeros(len(starts), *model.noise_shape())
    lat1 = model.sample(zero, model.context(z0[:, None], acts[0]))
    end1 = _end_position(model, lat1, sim)
    recorded = torch.stack([z0, z1], 1)
    if getattr(model.spec, "motion_actions", False):
        from pipeline.world_models.tiny import TinyHistory

        recorded = TinyHistory(recorded, acts[0])
    histories = {"imagined": (model.next_history(z0[:, None], lat1, acts[0]), end1),
                 "imagined_own_twice": (lat1[:, -1:], end1),
                 "recorded_own_twice": (z1[:, None], state[starts + H, :2])}
    if getattr(model.spec, "motion_context", False):
        histories["recorded"] = (recorded, state[starts + H, :2])
    X = np.stack([expected[0], expected[1], np.ones(len(starts))], 1)
    out = {"windows": len(starts)}
    for name, (hist, base) in histories.items():
        turn = _wrap(_direction(_end_position(model, model.sample(zero, model.context(hist, acts[1])), sim) - base)
                     - _direction(base - state[starts, :2]))
        err = _wrap(turn - true_turn)
        coef, *_ = np.linalg.lstsq(X, err, rcond=None)
        out[name] = {"err_on_turn1": float(coef[0]), "err_on_turn2": float(coef[1]),
                     "err_abs_mean": float(np.abs(err).mean())}
    return out


def main() -> None:
    ap = run_dir_parser(pairs=1000, samples=1, description=__doc__.splitlines()[0])
    ap.add_argument("--max-windows", type=int, default=3000)
    ap.add_argument("--edge-margin", type=float, default=EDGE_MARGIN)
    ap.add_argument("--mc", type=int, default=256, help="flip sequences per true mean end")
    args = ap.parse_args()
    R, model, frames, _ = detection_run(args)
    sim, episodes = run_sim(R), range(min(args.pairs, frames.num_episodes))
    out = {"run_dir": str(R), "model_set": args.model_set,
           **measure(model, frames, sim, episodes, args.max_windows, args.edge_margin, args.mc, args.seed),
           "second_window": second_window(model, frames, sim, episodes, args.max_windows, args.edge_margin, args.mc,
                                          args.seed)}
    for prefix, part in (("", out), ("second window, ", out["second_window"])):
        for k, v in part.items():
            if isinstance(v, dict) and k != "second_window":
                print(f"{prefix}{k}: " + ", ".join(f"{a} {b:+.3f}" for a, b in v.items()))
    if args.json:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
