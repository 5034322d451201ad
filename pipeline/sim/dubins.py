"""The naughty Dubins car (paper Sec. 5, Appendix D), vectorised over a batch.

State ``s = [px, py, theta]``; each step the commanded angular velocity ``a`` is
applied with its sign flipped (``delta = -1``) with probability ``flip_prob``:

    s_{t+1} = s_t + dt * [v cos(theta_t), v sin(theta_t), delta_t * a_t]

The failure set is the disc ``px^2 + py^2 - r^2 <= 0`` at the origin (the paper's
safety score). Arrays are numpy; shapes are given as ``(B, ...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Outcome codes of a goal-reaching episode, in the order they are checked each step.
SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = {SUCCESS: "success", COLLISION: "collision", OUT_OF_BOUNDS: "out_of_bounds", TIMEOUT: "timeout"}


@dataclass
class DubinsParams:
    """Physical constants of the naughty Dubins car (the ``sim`` config group extends them:
    :class:`pipeline.config.SimConfig`).

    Args:
        speed: forward speed v in m/s.
        dt: time step in s.
        max_omega: bound of the angular-velocity action in rad/s.
        flip_prob: probability that the action's sign flips in a step.
        disc_radius: radius in m of the failure disc at the origin.
        bound: the arena is [-bound, bound]^2 in m.
        max_steps: episode length limit.
        goal_x: goal region of the goal-reaching variant, px >= goal_x.
    """

    speed: float = 1.0
    dt: float = 0.05
    max_omega: float = 1.25
    flip_prob: float = 0.2
    disc_radius: float = 0.25
    bound: float = 1.5
    max_steps: int = 100
    goal_x: float = 1.2


def safety_margin(states: np.ndarray, p: DubinsParams) -> np.ndarray:
    """Paper's safety score ``px^2 + py^2 - r^2``; <= 0 inside the failure set. ``(..., 3) -> (...)``."""
    return states[..., 0] ** 2 + states[..., 1] ** 2 - p.disc_radius**2


def in_failure_set(states: np.ndarray, p: DubinsParams) -> np.ndarray:
    return safety_margin(states, p) <= 0.0


def out_of_bounds(states: np.ndarray, p: DubinsParams) -> np.ndarray:
    return (np.abs(states[..., 0]) > p.bound) | (np.abs(states[..., 1]) > p.bound)


def sample_flips(rng: np.random.Generator, shape, flip_prob: float) -> np.ndarray:
    """``delta`` in {-1, +1}, -1 with probability ``flip_prob``."""
    return np.where(rng.random(shape) < flip_prob, -1.0, 1.0)


def step(states: np.ndarray, actions: np.ndarray, flips: np.ndarray, p: DubinsParams) -> np.ndarray:
    """One step of the dynamics. ``states (B, 3)``, ``actions (B,)``, ``flips (B,)`` -> ``(B, 3)``.

    Actions are clipped to ``[-max_omega, max_omega]`` before the flip is applied.
    """
    a = np.clip(actions, -p.max_omega, p.max_omega)
    theta = states[..., 2]
    nxt = np.empty_like(states)
    nxt[..., 0] = states[..., 0] + p.dt * p.speed * np.cos(theta)
    nxt[..., 1] = states[..., 1] + p.dt * p.speed * np.sin(theta)
    nxt[..., 2] = theta + p.dt * flips * a
    return nxt


def rollout(init: np.ndarray, actions: np.ndarray, flips: np.ndarray, p: DubinsParams) -> np.ndarray:
    """Open-loop rollout. ``init (B, 3)``, ``actions (B, T)``, ``flips (B, T)`` -> states ``(B, T + 1, 3)``."""
    B, T = actions.shape
    out = np.empty((B, T + 1, 3), dtype=np.float64)
    out[:, 0] = init
    for t in range(T):
        out[:, t + 1] = step(out[:, t], actions[:, t], flips[:, t], p)
    return out


NO_EVENT = -1


def events(states: np.ndarray, p: DubinsParams, goal: bool) -> list[tuple[int, np.ndarray]]:
    """``(code, mask (...))`` per terminal event of ``states (..., 3)``, in priority order:
    collision, leaving the bounds, and (with ``goal``) reaching the goal region."""
    out = [(COLLISION, in_failure_set(states, p)), (OUT_OF_BOUNDS, out_of_bounds(states, p))]
    if goal:
        out.append((SUCCESS, states[..., 0] >= p.goal_x))
    return out


def event_now(states: np.ndarray, p: DubinsParams, goal: bool) -> np.ndarray:
    """The highest-priority event at each state ``(..., 3) -> (...)``, NO_EVENT where none."""
    code = np.full(np.shape(states)[:-1], NO_EVENT, dtype=np.int64)
    for c, hit in reversed(events(states, p, goal)):
        code = np.where(hit, c, code)
    return code


def first_event(states: np.ndarray, p: DubinsParams, goal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Classify trajectories ``(B, T + 1, 3)`` by their first event after t = 0.

    Returns ``(outcome (B,), step (B,))``. Without ``goal`` only collision and leaving
    the bounds are events (the trajectory terminates when it leaves the bounds, as in
    the paper's data); a trajectory without an event gets TIMEOUT.
    """
    s = states[:, 1:]
    B, T = s.shape[:2]
    outcome = np.full(B, TIMEOUT, dtype=np.int64)
    when = np.full(B, T, dtype=np.int64)
    for code, hit in events(s, p, goal):
        any_hit = hit.any(axis=1)
        first = np.where(any_hit, hit.argmax(axis=1), T)
        better = first < when  # ties go to the earlier-listed event: collision first
        outcome = np.where(better, code, outcome)
        when = np.where(better, first, when)
    return outcome, when + 1


def monte_carlo(
    init: np.ndarray,
    actions: np.ndarray,
    p: DubinsParams,
    n_samples: int,
    rng: np.random.Generator,
    goal: bool = False,
    chunk: int = 4096,
) -> dict[str, float]:
    """Monte Carlo ground truth for one (initial state, action sequence) pair under fresh flips.

    ``init (3,)``, ``actions (T,)``. With ``goal`` the actions are padded with zeros up to
    ``max_steps`` (the car coasts straight once the recorded actions run out) and the
    task failure probability counts collisions, leaving the bounds and time-outs.
    Without ``goal`` only the T given steps are simulated and failure means entering
    the disc before leaving the bounds (the paper's detection label).

    Returns probabilities ``p_fail``, ``p_collision``, ``p_out_of_bounds``, ``p_timeout``,
    ``p_success``, the paper's label ``any_fail`` (1.0 if any sample failed) and
    ``min_margin``, the lowest safety margin any sample reached (the paper's
    "ground-truth minimum safety score achievable").
    """
    actions = np.asarray(actions, dtype=np.float64)
    if goal and actions.shape[0] < p.max_steps:
        actions = np.concatenate([actions, np.zeros(p.max_steps - actions.shape[0])])
    counts = np.zeros(4, dtype=np.int64)
    min_margin = np.inf
    done = 0
    while done < n_samples:
        b = min(chunk, n_samples - done)
        flips = sample_flips(rng, (b, actions.shape[0]), p.flip_prob)
        states = rollout(np.repeat(init[None], b, 0), np.repeat(actions[None], b, 0), flips, p)
        outcome, when = first_event(states, p, goal=goal)
        counts += np.bincount(outcome, minlength=4)
        # lowest safety margin reached before the episode ended (inclusive of its last step)
        alive = np.arange(states.shape[1])[None, :] <= when[:, None]
        min_margin = min(min_margin, float(np.where(alive, safety_margin(states, p), np.inf).min()))
        done += b
    frac = counts / n_samples
    if goal:
        p_fail = 1.0 - frac[SUCCESS]
    else:
        p_fail = frac[COLLISION]
    return {
        "p_fail": float(p_fail),
        "p_collision": float(frac[COLLISION]),
        "p_out_of_bounds": float(frac[OUT_OF_BOUNDS]),
        "p_timeout": float(frac[TIMEOUT]) if goal else 0.0,
        "p_success": float(frac[SUCCESS]) if goal else float(1.0 - frac[COLLISION]),
        "min_margin": min_margin,
        "any_fail": float((counts[COLLISION] if not goal else n_samples - counts[SUCCESS]) > 0),
        "n_samples": int(n_samples),
    }
