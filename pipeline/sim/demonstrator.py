"""Scripted demonstrators for the goal-reaching variant, and random exploration.

Goal-reaching: the car starts near ``x = -1.4`` heading +x; success is reaching
``px >= goal_x`` within ``max_steps`` without entering the disc or leaving the bounds.
Two closed-loop experts, both run under the naughty flips and kept only when they
succeed (as in the paper's Sec. 6.2, all demonstrations are successes):

- robust: turn at once to a heading of about -0.7 rad, and once past x ~ -0.3 turn
  back up to about +0.5 rad: wide clearance from the disc, and back toward the middle
  of the arena so that drift does not carry it out of the bounds.
- risky: drive straight to x ~ -(r + 0.7..0.85), then hard-track the line
  y = -(r + c..c + 0.05), passing just below the disc: it succeeds by chance. The clearance
  ``c`` is ``simulate.risky_clearance`` (default 0.05 m: the line 5 to 10 cm below the disc).

../shared/DESIGN.md records a first version of this design (robust: straighten to heading
0 after x > -0.2). Measured here, its robust demos replayed open loop under fresh flips
leave the bounds 20% of the time (27% task failure in all); turning back up cuts that to
about 13% while the risky demos fail about 35-40% (`tests/test_sim.py` checks the gap).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.sim.dubins import (
    SUCCESS,
    DubinsParams,
    first_event,
    sample_flips,
    step,
)

KINDS = ("robust", "risky")


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Demo:
    kind: str
    states: np.ndarray  # (T + 1, 3) realised states, including the final one
    actions: np.ndarray  # (T,) commanded actions
    flips: np.ndarray  # (T,) realised flips (ground truth, never in the dataset)
    params: dict  # the demonstrator's sampled parameters


def sample_start(rng: np.random.Generator, n: int) -> np.ndarray:
    """Initial states of the goal-reaching task ``(n, 3)``."""
    return np.stack(
        [rng.uniform(-1.45, -1.35, n), rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)], axis=1
    )


def _controller(kind: str, s: np.ndarray, knobs: dict, p: DubinsParams) -> np.ndarray:
    """Commanded angular velocity ``(B,)`` for states ``(B, 3)``."""
    x, y, th = s[:, 0], s[:, 1], s[:, 2]
    if kind == "robust":
        target = np.where(x > knobs["straighten_x"], knobs["recover_heading"], knobs["heading"])
        gain = 4.0
    else:
        line_y = knobs["line_y"]
        tracking = x > knobs["turn_x"]
        target = np.where(tracking, np.clip(-6.0 * (y - line_y), -1.3, 1.3), 0.0)
        gain = 8.0  # hard tracking
    return np.clip(gain * _wrap(target - th), -p.max_omega, p.max_omega)


#: the risky expert's default clearance ``c`` (m): it tracks a line ``c`` to ``c + 0.05`` below the disc
RISKY_CLEARANCE = 0.05


def risky_line_band(clearance: float = RISKY_CLEARANCE) -> tuple[float, float]:
    """How far below the disc's edge (m) the risky expert's line is drawn, nearest and farthest."""
    return clearance, clearance + 0.05


def _sample_knobs(kind: str, rng: np.random.Generator, n: int, p: DubinsParams,
                  risky_clearance: float = RISKY_CLEARANCE) -> dict:
    if kind == "robust":
        return {
            "heading": rng.uniform(-0.75, -0.65, n),
            "straighten_x": rng.uniform(-0.35, -0.25, n),
            "recover_heading": rng.uniform(0.4, 0.6, n),
        }
    if kind == "risky":
        return {
            "turn_x": -(p.disc_radius + rng.uniform(0.7, 0.85, n)),
            "line_y": -(p.disc_radius + rng.uniform(*risky_line_band(risky_clearance), n)),
        }
    raise ValueError(f"demo kind must be one of {KINDS}, got {kind!r}")


def run_expert(kind: str, n: int, p: DubinsParams, rng: np.random.Generator,
               risky_clearance: float = RISKY_CLEARANCE) -> list[Demo]:
    """Run ``n`` closed-loop episodes of one expert under the flips; return the successful ones."""
    knobs = _sample_knobs(kind, rng, n, p, risky_clearance)
    s = sample_start(rng, n)
    T = p.max_steps
    states = np.empty((n, T + 1, 3))
    actions = np.zeros((n, T))
    flips = sample_flips(rng, (n, T), p.flip_prob)
    states[:, 0] = s
    for t in range(T):
        a = _controller(kind, states[:, t], knobs, p)
        actions[:, t] = a
        states[:, t + 1] = step(states[:, t], a, flips[:, t], p)
    outcome, when = first_event(states, p, goal=True)
    demos = []
    for i in np.flatnonzero(outcome == SUCCESS):
        L = int(when[i])  # steps until the goal was reached
        demos.append(
            Demo(
                kind=kind,
                states=states[i, : L + 1].copy(),
                actions=actions[i, :L].copy(),
                flips=flips[i, :L].copy(),
                params={k: float(v[i]) for k, v in knobs.items()},
            )
        )
    return demos


def expert_demos(n_robust: int, n_risky: int, p: DubinsParams, rng: np.random.Generator,
                 keep: dict[str, Callable[[Demo], bool]] | None = None,
                 risky_clearance: float = RISKY_CLEARANCE) -> list[Demo]:
    """Exactly ``n_robust`` robust and ``n_risky`` risky successful demos, interleaved.
    ``keep``: per kind, a screen a successful demo must also pass (:func:`replay_screen`);
    ``risky_clearance``: how far below the disc the risky expert's line starts (m)."""
    pools: dict[str, list[Demo]] = {}
    for kind, want in (("robust", n_robust), ("risky", n_risky)):
        got: list[Demo] = []
        screen = (keep or {}).get(kind)
        for _ in range(100):
            if len(got) >= want:
                break
            new = run_expert(kind, max(2 * (want - len(got)), 8), p, rng, risky_clearance)
            got += [d for d in new if screen(d)] if screen is not None else new
        if len(got) < want:
            raise RuntimeError(f"the {kind} demonstrator succeeded too rarely to collect {want} demos"
                               + (" that pass its screen" if screen is not None else ""))
        pools[kind] = got[:want]
    out: list[Demo] = []
    for i in range(max(n_robust, n_risky)):
        for kind in KINDS:
            if i < len(pools[kind]):
                out.append(pools[kind][i])
    return out


def replay_screen(max_p_collision: float, samples: int, p: DubinsParams,
                  rng: np.random.Generator) -> Callable[[Demo], bool]:
    """A demo passes when its recorded actions, replayed open loop from its start under
    ``samples`` fresh draws of the flips, enter the disc in at most ``max_p_collision`` of
    them (the event the safety-margin critic scores; an estimate, with its own stream ``rng``)."""
    from pipeline.sim.dubins import monte_carlo

    def passes(d: Demo) -> bool:
        return monte_carlo(d.states[0], d.actions, p, samples, rng, goal=True)["p_collision"] <= max_p_collision

    return passes


def random_trajectories(n: int, horizon: int, p: DubinsParams, rng: np.random.Generator,
                        task_starts: float = 0.0, saturated: float = 0.0, exit_frames: int = 0) -> list[Demo]:
    """Random exploration for world-model training: successes and failures.

    Initial states are uniform in the arena outside the disc; half of them head
    roughly toward the disc so that collisions are common. A fraction ``task_starts``
    starts instead from the goal task's start states (:func:`sample_start`, near the
    left edge heading +x, which the uniform starts never produce), so that a world model
    trained on them has seen where the demos begin. Actions are piecewise
    constant, each value held for 1-10 steps; a share ``saturated`` of the values is a full
    turn (+-max_omega, either sign) instead of uniform. A trajectory stops when it leaves the
    bounds (as in the paper's data); it continues across the disc so that the world
    model sees what a collision looks like. ``exit_frames`` > 0 keeps that many steps past the
    last state inside the bounds (within ``horizon``): the car leaving the picture, which a world
    model trained on trajectories cut at the edge never sees (it then stalls an imagined car short
    of the edge or drops it there). The draws do not depend on it.
    """
    m = 0.9 * p.bound
    init = np.empty((n, 3))
    filled = 0
    while filled < n:
        cand = rng.uniform(-m, m, (2 * n, 2))
        ok = np.hypot(cand[:, 0], cand[:, 1]) > p.disc_radius + 0.1
        cand = cand[ok][: n - filled]
        init[filled : filled + len(cand), :2] = cand
        filled += len(cand)
    toward = np.arctan2(-init[:, 1], -init[:, 0]) + rng.uniform(-0.5, 0.5, n)
    init[:, 2] = np.where(rng.random(n) < 0.5, toward, rng.uniform(-np.pi, np.pi, n))
    if task_starts > 0:  # (no extra draws otherwise: the streams of task_starts=0 are unchanged)
        pick = rng.random(n) < task_starts
        init[pick] = sample_start(rng, int(pick.sum()))

    actions = np.empty((n, horizon))
    for i in range(n):
        t = 0
        while t < horizon:
            hold = int(rng.integers(1, 11))
            a = rng.uniform(-p.max_omega, p.max_omega)
            if saturated > 0 and rng.random() < saturated:  # (no extra draws at 0: streams unchanged)
                a = p.max_omega if a >= 0 else -p.max_omega
            actions[i, t : t + hold] = a
            t += hold
    flips = sample_flips(rng, (n, horizon), p.flip_prob)
    states = np.empty((n, horizon + 1, 3))
    states[:, 0] = init
    for t in range(horizon):
        states[:, t + 1] = step(states[:, t], actions[:, t], flips[:, t], p)
    out = []
    oob = (np.abs(states[..., :2]) > p.bound).any(axis=-1)  # (n, horizon + 1)
    for i in range(n):
        first_oob = int(oob[i].argmax()) if oob[i].any() else horizon + 1
        L = max(1, min(horizon, first_oob - 1 + exit_frames))  # the frames inside the arena (and exit_frames more)
        out.append(Demo("random", states[i, : L + 1].copy(), actions[i, :L].copy(), flips[i, :L].copy(), {}))
    return out
