"""Worst case over the naughty car's flips: can an (initial state, action sequence) pair fail at all?

The paper labels a detection pair positive when "the ground-truth minimum safety score achievable
under the stochastic dynamics" is below zero: a reachability question over every flip sequence,
whatever its probability. ``simulate`` estimates it by Monte Carlo (``monte_carlo``'s ``any_fail``
and ``min_margin`` over ``simulate.mc_samples`` rollouts), which misses a failure that needs a flip
sequence rarer than about one in the sample count.

:func:`worst_case` searches the flip sequences directly: a beam search over the tree of flips, one
step at a time, that keeps per cell of ``(px, py, heading)`` the branch with the lowest safety margin
so far and, past ``beam`` cells, the branches whose straight-line continuation comes closest to the
disc. Every branch it keeps is an exact simulation of its own flips, so a failure it returns comes
with the flip sequence that produces it (:func:`pipeline.sim.dubins.rollout` reproduces it); a pair
it finds no failure for is not proven safe (the cells merge near states and the beam drops branches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim.dubins import DubinsParams, out_of_bounds, rollout, safety_margin, step


@dataclass
class Reach:
    """:func:`worst_case`'s answer for one pair.

    ``margin``: the lowest safety margin the search reached, the start included as in ``monte_carlo``'s
    ``min_margin`` (an upper bound on the true minimum; <= 0: the pair can fail; for a failing pair the
    margin where its first branch enters the disc); ``flips (T,)``: the flip sequence (+-1) that
    reaches it, up to its terminal step (+1 after); ``step``: the step where it reaches it (0: the
    start; the entry's step for a failure, 1-based as ``first_event``'s).
    """

    margin: float
    flips: np.ndarray
    step: int

    @property
    def fails(self) -> bool:
        return self.margin <= 0.0


def _lookahead_margin(states: np.ndarray, length: float, p: DubinsParams) -> np.ndarray:
    """The safety margin at the point closest to the disc's centre on the straight segment of
    ``length`` m each state heads along (the branch's continuation without turning)."""
    ux, uy = np.cos(states[:, 2]), np.sin(states[:, 2])
    s = np.clip(-(states[:, 0] * ux + states[:, 1] * uy), 0.0, length)
    qx, qy = states[:, 0] + s * ux, states[:, 1] + s * uy
    return qx**2 + qy**2 - p.disc_radius**2


def worst_case(init: np.ndarray, actions: np.ndarray, p: DubinsParams, beam: int = 20000,
               cell: tuple[float, float, float] = (0.001, 0.001, 0.002)) -> Reach:
    """Search the flip sequences of one pair for the lowest safety margin (see the module doc).

    ``init (3,)``, ``actions (T,)``; the events are ``monte_carlo``'s without a goal: entering the
    disc ends the search (a failure), leaving the bounds ends a branch. ``cell``: the grid (m, m, rad)
    within which branches are merged (the lowest margin so far kept); ``beam``: the most cells kept.
    """
    actions = np.asarray(actions, dtype=np.float64)
    T = len(actions)
    states = np.asarray(init, dtype=np.float64)[None].copy()
    low = safety_margin(states, p)  # each branch's lowest margin so far (the start's counts, as in monte_carlo)
    parents: list[np.ndarray] = []  # per step: the kept branches' parent index in the step before
    signs: list[np.ndarray] = []  # per step: the kept branches' flip
    dead = (np.inf, -1, 0, 0.0)  # the best ended branch: (margin, step, parent, flip)
    scale = np.asarray(cell, dtype=np.float64)

    def flips_of(t: int, parent: int, flip: float) -> np.ndarray:
        out = np.ones(T)
        out[t] = flip
        for s in range(t - 1, -1, -1):
            out[s] = signs[s][parent]
            parent = int(parents[s][parent])
        return out

    for t in range(T):
        k = len(states)
        flip = np.concatenate([np.ones(k), -np.ones(k)])
        parent = np.concatenate([np.arange(k), np.arange(k)])
        child = step(states[parent], np.full(2 * k, actions[t]), flip, p)
        m = safety_margin(child, p)
        low_c = np.minimum(low[parent], m)
        hit = m <= 0.0
        if hit.any():  # entering the disc comes before leaving the bounds at the same step
            i = int(np.flatnonzero(hit)[np.argmin(m[hit])])
            return Reach(float(m[i]), flips_of(t, int(parent[i]), float(flip[i])), t + 1)
        out = out_of_bounds(child, p)
        if out.any():
            i = int(np.flatnonzero(out)[np.argmin(low_c[out])])
            if low_c[i] < dead[0]:
                dead = (float(low_c[i]), t, int(parent[i]), float(flip[i]))
        keep = np.flatnonzero(~out)
        if len(keep) == 0:
            break
        # one branch per cell: the lowest margin so far
        q = np.floor(child[keep] / scale).astype(np.int64)
        q[:, 2] = np.mod(q[:, 2], int(np.ceil(2 * np.pi / scale[2])))
        order = np.lexsort((low_c[keep], q[:, 2], q[:, 1], q[:, 0]))
        qs = q[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = np.any(qs[1:] != qs[:-1], axis=1)
        keep = keep[order[first]]
        if len(keep) > beam:
            h = np.minimum(low_c[keep], _lookahead_margin(child[keep], p.speed * p.dt * (T - t - 1), p))
            keep = keep[np.sort(np.argsort(h, kind="stable")[:beam])]
        parents.append(parent[keep])
        signs.append(flip[keep])
        states, low = child[keep], low_c[keep]
    if len(states) and low.min() <= dead[0]:
        i, t = int(np.argmin(low)), len(parents) - 1
        margin, flips = float(low[i]), flips_of(t, int(parents[t][i]), float(signs[t][i]))
    else:
        margin, t, par, f = dead
        flips = flips_of(t, par, f)
    return Reach(margin, flips, _step_of_low(init, actions, flips, p))


def _step_of_low(init: np.ndarray, actions: np.ndarray, flips: np.ndarray, p: DubinsParams) -> int:
    """The step of the lowest margin along the rollout of ``flips`` (0: the start), up to the step it
    leaves the bounds."""
    s = rollout(np.asarray(init, dtype=np.float64)[None], np.asarray(actions, dtype=np.float64)[None],
                flips[None], p)[0]
    m = safety_margin(s, p)
    gone = out_of_bounds(s[1:], p)
    end = int(np.argmax(gone)) + 2 if gone.any() else len(s)
    return int(np.argmin(m[:end]))
