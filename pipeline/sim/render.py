"""Vectorised RGB rendering of the naughty Dubins car scene.

The arena ``[-bound, bound]^2`` fills the image, y pointing up. The failure disc is red,
the goal region (goal-reaching variant) pale green, the car a blue disc with a yellow
nose disc ahead of it that shows the heading. Edges are anti-aliased by coverage so that
sub-pixel positions remain visible to a learned encoder. The heading is a colour offset
rather than a thin tick because blurry reconstructions and 32x32 downsampling keep the
centroid of each colour but wipe out thin lines.
"""

from __future__ import annotations

import numpy as np

from pipeline.sim.dubins import DubinsParams

BACKGROUND = np.array([235, 235, 235], dtype=np.float32)
DISC = np.array([210, 45, 45], dtype=np.float32)
GOAL = np.array([170, 225, 170], dtype=np.float32)
CAR = np.array([40, 80, 220], dtype=np.float32)
NOSE = np.array([250, 190, 20], dtype=np.float32)

CAR_RADIUS = 0.12  # m
NOSE_OFFSET = 0.15  # m, ahead of the car centre along the heading
NOSE_RADIUS = 0.08  # m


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
    # the heading: a yellow nose disc ahead of the centre. A colour offset survives blur and
    # downsampling (a blurred image keeps each colour's centroid), where a thin line does not
    nx, ny = cx + NOSE_OFFSET * c, cy + NOSE_OFFSET * s
    nose = _coverage(np.sqrt((X - nx) ** 2 + (Y - ny) ** 2) - NOSE_RADIUS, px)[..., None]
    out = out * (1 - nose) + NOSE * nose
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
