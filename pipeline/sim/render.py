"""Vectorised RGB rendering of the naughty Dubins car scene.

The arena ``[-bound, bound]^2`` fills the image, y pointing up. The failure disc is red,
the goal region (goal-reaching variant) pale green, the car a blue dot with a thick dark
heading tick. Edges are anti-aliased by coverage so that sub-pixel positions remain
visible to a learned encoder; a thick, long heading tick keeps the heading readable at
small sizes (../shared/DESIGN.md: it cut the heading readout error by a third).
"""

from __future__ import annotations

import numpy as np

from pipeline.sim.dubins import DubinsParams

BACKGROUND = np.array([235, 235, 235], dtype=np.float32)
DISC = np.array([210, 45, 45], dtype=np.float32)
GOAL = np.array([170, 225, 170], dtype=np.float32)
CAR = np.array([40, 80, 220], dtype=np.float32)
TICK = np.array([20, 20, 20], dtype=np.float32)

CAR_RADIUS = 0.12  # m
TICK_LENGTH = 0.36  # m, from the car centre
TICK_HALF_WIDTH = 0.06  # m: over one pixel wide at 32x32, so the heading survives downsampling


def _coverage(signed_dist: np.ndarray, px: float) -> np.ndarray:
    """Fraction of a pixel inside a shape, from the signed distance (negative inside)."""
    return np.clip(0.5 - signed_dist / px, 0.0, 1.0)


def render(states: np.ndarray, p: DubinsParams, size: int = 64, goal: bool = True) -> np.ndarray:
    """Render ``states (B, 3)`` to ``uint8 (B, size, size, 3)``."""
    states = np.asarray(states, dtype=np.float64).reshape(-1, 3)
    px = 2.0 * p.bound / size
    centers = -p.bound + (np.arange(size) + 0.5) * px
    X = centers[None, None, :]  # columns: x grows to the right
    Y = centers[::-1][None, :, None]  # rows: y grows upward
    img = np.broadcast_to(BACKGROUND, (size, size, 3)).astype(np.float32).copy()
    if goal:
        cov = _coverage(p.goal_x - X[0], px)[..., None]  # (1, W, 1) -> broadcast over rows
        img = img * (1 - cov) + GOAL * cov
    r = np.sqrt(X[0] ** 2 + Y[0] ** 2)
    cov = _coverage(r - p.disc_radius, px)[..., None]
    img = img * (1 - cov) + DISC * cov
    out = np.repeat(img[None], states.shape[0], axis=0)

    cx = states[:, 0][:, None, None]
    cy = states[:, 1][:, None, None]
    c, s = np.cos(states[:, 2])[:, None, None], np.sin(states[:, 2])[:, None, None]
    dx, dy = X - cx, Y - cy
    car = _coverage(np.sqrt(dx**2 + dy**2) - CAR_RADIUS, px)[..., None]
    out = out * (1 - car) + CAR * car
    along = dx * c + dy * s  # coordinate along the heading
    across = -dx * s + dy * c
    # signed distance to the segment [0, TICK_LENGTH] x [-w, w] (a thick capsule)
    t = np.clip(along, 0.0, TICK_LENGTH)
    dist = np.sqrt((along - t) ** 2 + across**2) - TICK_HALF_WIDTH
    tick = _coverage(dist, px)[..., None]
    out = out * (1 - tick) + TICK * tick
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
