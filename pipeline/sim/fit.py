"""Reading the car's state from a frame by analysis-by-synthesis: the instrument of the
embedded world model's metrics.

A learned reader is as coarse as its training (the strided regressors of the project read
positions to about 6 cm, headings to about 0.08 rad at 32 x 32). The simulator's renderer is
known exactly, so the state of a frame can instead be *fitted*: the ``[px, py, theta]`` whose
rendering (at the simulator's resolution, area-averaged to the frame's, as the datasets are)
is closest to the frame in pixels. On recorded frames that recovers the state to a small
fraction of a pixel (``bench/imagination_diagnostic.py`` measures it); on a decoded
imagination it is the state whose picture the model drew, whatever blur surrounds it.

The start comes from the frame's colours alone: the car's and the nose's colour masses
(their centroids give the position, and the nose's offset from the car the heading), then a
few Gauss-Newton steps (Levenberg-Marquardt damped) on the pixel residual. A frame without
the car (it left the arena: a fitted car explains less than a fifth of what the carless scene
leaves unexplained) reads as a state far outside the arena. ``fit_states`` also returns the pixel residual of the fit.
"""

from __future__ import annotations

import math

import torch

from pipeline.sim.dubins import DubinsParams
from pipeline.sim.render import BACKGROUND, CAR, CAR_RADIUS, DISC, GOAL, NOSE, NOSE_OFFSET, NOSE_RADIUS


def _coverage(signed_dist: torch.Tensor, px: float) -> torch.Tensor:
    return (0.5 - signed_dist / px).clamp(0.0, 1.0)


def render_torch(states: torch.Tensor, p: DubinsParams, size: int, goal: bool = True) -> torch.Tensor:
    """:func:`pipeline.sim.render.render` in torch, differentiable in ``states (B, 3)`` and
    without the final rounding: ``(B, 3, size, size)`` in [0, 1]."""
    px = 2.0 * p.bound / size
    corner = torch.full((len(states),), 0.5 * px - p.bound, dtype=states.dtype)
    return _render_crop(states, p, corner, -corner, size, px, goal)


def _colour_start(frames: torch.Tensor, p: DubinsParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Position from the car's colour mass, heading from the nose's offset to it; and the car's
    colour mass as a share of a whole car's (about 0 when the car is not in the picture)."""
    S = frames.shape[-1]
    pxl = 2.0 * p.bound / S
    centers = -p.bound + (torch.arange(S, dtype=frames.dtype) + 0.5) * pxl
    X = centers[None, None, :].expand(1, S, S)
    Y = centers.flip(0)[None, :, None].expand(1, S, S)

    def mass(colour):
        ref = torch.tensor(colour, dtype=frames.dtype)[None, :, None, None] / 255.0
        w = (1.0 - (frames - ref).abs().sum(1) / 0.6).clamp_min(0) ** 2  # near that colour
        tot = w.sum((1, 2)).clamp_min(1e-6)
        return (w * X).sum((1, 2)) / tot, (w * Y).sum((1, 2)) / tot, w.sum((1, 2))

    cx, cy, m = mass(CAR)
    nx, ny, _ = mass(NOSE)
    whole = math.pi * (CAR_RADIUS ** 2 - NOSE_RADIUS ** 2 / 2) / pxl ** 2  # the nose hides part of the car
    return torch.stack([cx, cy, torch.atan2(ny - cy, nx - cx)], dim=1), m / whole


def _render_crop(states: torch.Tensor, p: DubinsParams, x0: torch.Tensor, y0: torch.Tensor, n: int, pxl: float,
                 goal: bool) -> torch.Tensor:
    """The scene of ``states (B, 3)`` on ``n x n`` pixels of size ``pxl`` whose top-left pixel centre
    is at ``(x0, y0)`` per sample (y pointing up, so rows go down): ``(B, 3, n, n)`` in [0, 1]."""
    dt = states.dtype
    k = torch.arange(n, dtype=dt)
    X = (x0[:, None] + k[None] * pxl)[:, None, :]  # (B, 1, n)
    Y = (y0[:, None] - k[None] * pxl)[:, :, None]  # (B, n, 1)
    col = {name: torch.tensor(v, dtype=dt)[None, :, None, None] for name, v in
           (("bg", BACKGROUND), ("disc", DISC), ("goal", GOAL), ("car", CAR), ("nose", NOSE))}
    img = col["bg"].expand(len(states), 3, n, n)
    if goal:
        cov = _coverage(p.goal_x - X, pxl)[:, None]
        img = img * (1 - cov) + col["goal"] * cov
    cov = _coverage((X ** 2 + Y ** 2).sqrt() - p.disc_radius, pxl)[:, None]
    img = img * (1 - cov) + col["disc"] * cov
    cx, cy = states[:, 0, None, None], states[:, 1, None, None]
    c, s = states[:, 2, None, None].cos(), states[:, 2, None, None].sin()
    car = _coverage(((X - cx) ** 2 + (Y - cy) ** 2 + 1e-12).sqrt() - CAR_RADIUS, pxl)[:, None]
    img = img * (1 - car) + col["car"] * car
    nx, ny = cx + NOSE_OFFSET * c, cy + NOSE_OFFSET * s
    nose = _coverage(((X - nx) ** 2 + (Y - ny) ** 2 + 1e-12).sqrt() - NOSE_RADIUS, pxl)[:, None]
    img = img * (1 - nose) + col["nose"] * nose
    return img / 255.0


#: a frame has no car when the fitted car's pixel cost is above this share of the cost of no car
ABSENT_SHARE = 0.8
#: a fit whose cost is above this share of the carless scene's is retried at the opposite heading
RETRY_SHARE = 0.05
#: where a frame without the car is read, in units of ``bound`` (outside the arena)
ABSENT = 3.0
#: the Jacobian's central-difference steps in px, py (m) and theta (rad)
_STEP = torch.tensor([1e-3, 1e-3, 1e-2])
_EYE = torch.eye(3)
#: half-width of the fitted window around the car, m (car and nose reach 0.23 m from the centre)
CROP_HALF_WIDTH = 0.4


def _solve(x, y, x0, y0, p: DubinsParams, side: int, f: int, sub: float, goal: bool, iters: int):
    """Levenberg-Marquardt on the pixel residual of the crops ``y`` (top-left sub-pixel centres
    ``x0, y0``; ``side`` sub-pixels rendered, area-averaged by ``f``) from the states ``x``:
    the fitted states, their cost, and the cost of the carless scene."""

    def resid(st):
        img = _render_crop(st, p, x0, y0, side, sub, goal)
        if f > 1:
            img = torch.nn.functional.avg_pool2d(img, f)
        return (img - y).flatten(1)

    r = resid(x)
    cost = (r ** 2).sum(1)
    lam = torch.full((len(x),), 1e-3)
    for _ in range(iters):
        # the Jacobian by central differences (3 parameters: 6 renders of the small window)
        J = torch.stack([(resid(x + _STEP[k] * _EYE[k]) - resid(x - _STEP[k] * _EYE[k])) / (2 * _STEP[k])
                         for k in range(3)], dim=2)
        JtJ = J.transpose(1, 2) @ J
        g = J.transpose(1, 2) @ r[..., None]
        A = JtJ + lam[:, None, None] * (torch.diagonal(JtJ, dim1=1, dim2=2).clamp_min(1e-9)[:, :, None] * _EYE)
        xn = x - torch.linalg.solve(A, g)[..., 0]
        rn = resid(xn)
        cn = (rn ** 2).sum(1)
        ok = cn < cost
        x = torch.where(ok[:, None], xn, x)
        r = torch.where(ok[:, None], rn, r)
        cost = torch.where(ok, cn, cost)
        lam = torch.where(ok, lam * 0.3, lam * 10).clamp(1e-7, 1e7)
    far = torch.tensor([ABSENT * p.bound, ABSENT * p.bound, 0.0]).expand(len(x), 3)
    return x, cost, (resid(far) ** 2).sum(1)


def fit_states(frames: torch.Tensor, p: DubinsParams, render_size: int, goal: bool = True, iters: int = 8,
               init: torch.Tensor | None = None, chunk: int = 1024,
               only_within: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``frames (N, 3, S, S)`` in [0, 1] -> fitted states ``(N, 3)`` and the RMS pixel residual ``(N,)``
    over the window fitted around the car.

    ``only_within``: fit only the frames whose colour start lies within this distance (m) of the
    disc centre; the others keep the colour start (a few cm off) and a residual of NaN. Enough
    to decide "inside the disc" at a fraction of the cost.

    Renders at ``render_size`` (the simulator's ``sim.image_size``) and area-averages to ``S``, on a
    window of the frame around the start (``CROP_HALF_WIDTH``): the rest of the frame does not
    depend on the state.
    """
    frames = frames.detach().float()
    N, _, S, _ = frames.shape
    if render_size % S:
        raise ValueError(f"fit_states: render_size {render_size} must be a multiple of the frame size {S}")
    f = render_size // S
    pix = 2.0 * p.bound / S  # frame pixel
    n = int(-(-2 * CROP_HALF_WIDTH // pix)) + 1  # crop side in frame pixels
    if only_within is not None:
        start, _ = _colour_start(frames, p)
        near = start[:, :2].norm(dim=1) <= only_within
        states, res = start.clone(), torch.full((N,), float("nan"))
        if near.any():
            states[near], res[near] = fit_states(frames[near], p, render_size, goal, iters, None, chunk)
        return states, res
    out, res = [], []
    for a in range(0, N, chunk):
        y_full = frames[a:a + chunk]
        B = len(y_full)
        start, _ = _colour_start(y_full, p)
        x = (start if init is None else init[a:a + chunk].detach().float()).clone()
        # the crop: frame pixels [j0, j0 + n) x [i0, i0 + n) around the start, inside the frame
        j0 = ((x[:, 0] + p.bound) / pix - n / 2).round().long().clamp(0, S - n)
        i0 = ((p.bound - x[:, 1]) / pix - n / 2).round().long().clamp(0, S - n)
        ar = torch.arange(n)
        rows = (i0[:, None] + ar[None])[:, :, None].expand(B, n, n)
        cols = (j0[:, None] + ar[None])[:, None, :].expand(B, n, n)
        bidx = torch.arange(B)[:, None, None].expand(B, n, n)
        y = y_full.permute(0, 2, 3, 1)[bidx, rows, cols].permute(0, 3, 1, 2)  # (B, 3, n, n)
        sub = pix / f
        x0 = -p.bound + j0.float() * pix + sub / 2  # centre of the crop's top-left sub-pixel
        y0 = p.bound - i0.float() * pix - sub / 2

        crop = (p, n * f, f, sub, goal, iters)
        x, cost, empty = _solve(x, y, x0, y0, *crop)
        # where the fit explains the car poorly (the nose can hide at the arena's edge or blur into
        # the goal's colour, and the colour heading is then wrong), a second start at the opposite
        # heading; the better fit wins
        redo = (cost > RETRY_SHARE * empty).nonzero()[:, 0]
        if len(redo):
            x2, cost2, _ = _solve(x[redo] + torch.tensor([0.0, 0.0, math.pi]), y[redo], x0[redo], y0[redo], *crop)
            better = cost2 < cost[redo]
            x[redo[better]], cost[redo[better]] = x2[better], cost2[better]
        x[:, 2] = torch.atan2(x[:, 2].sin(), x[:, 2].cos())
        # no car in the picture (it left the arena): the fitted car explains less than a fifth of what
        # the scene without a car leaves unexplained. Read far outside the arena, never in the disc
        absent = cost > ABSENT_SHARE * empty
        x = torch.where(absent[:, None], torch.tensor([ABSENT * p.bound, ABSENT * p.bound, 0.0]), x)
        out.append(x)
        res.append((cost / (3 * n * n)).sqrt())
    return torch.cat(out), torch.cat(res)
