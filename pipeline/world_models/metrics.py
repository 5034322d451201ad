"""How well the embedded world model matches the simulator (written to metrics.json).

All states are read back from imagined *frames*, the same pixels a critic sees: decoded, then
fitted by the simulator's renderer (:func:`pipeline.sim.fit.fit_states`, analysis by synthesis:
the state whose picture is closest to the frame). On recorded frames that instrument reads
positions to about 0.2 mm (``readout_error_real_frames``), where the model's own learned
reader (``TinyLatentDiffusion.read_state``, ``learned_reader_error_real_frames``) reads them to
about 6 cm, coarser than the errors it would measure. Ground truth is the dataset's recorded
state and the simulator's exact flip statistics.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pipeline.data.frames import Frames
from pipeline.world_models.base import episode_windows


def _u8(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0


@torch.no_grad()
def _encode_rows(model, frames: Frames, rows: np.ndarray) -> torch.Tensor:
    out = [model.encode_frames(_u8(frames.images[rows[a:a + 2048]])) for a in range(0, len(rows), 2048)]
    return torch.cat(out) if out else torch.zeros(0, *model.latent_frame_shape)


def read_frames(frames: torch.Tensor, sim, only_within: float | None = None) -> torch.Tensor:
    """``(N, 3, S, S)`` frames in [0, 1] -> ``(N, 3)`` states fitted by the simulator's renderer
    (``only_within``: only frames near the disc, see :func:`pipeline.sim.fit.fit_states`)."""
    from pipeline.sim.fit import fit_states

    return fit_states(frames, sim.params(), int(sim.image_size), only_within=only_within)[0]


@torch.no_grad()
def _read_frames_state(model, latents: torch.Tensor, sim, chunk: int = 4096,
                       only_within: float | None = None) -> torch.Tensor:
    """``(B, T, C, h, w)`` latents -> states ``(B, T, 3)`` read from their decoded frames."""
    B, T = latents.shape[:2]
    flat = latents.reshape(B * T, 1, *latents.shape[2:])
    out = [read_frames(model.decode(flat[a:a + chunk])[:, 0].flatten(0, 1), sim, only_within)
           for a in range(0, len(flat), chunk)]
    return torch.cat(out).view(B, T, 3)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(a.sin(), a.cos())


def circular_spread(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row of angles ``(n, S)``: the circular mean and the variance of the wrapped deviations
    from it (``ddof=1``), the heading spread of :func:`coverage`."""
    mean = torch.atan2(theta.sin().mean(1), theta.cos().mean(1))
    return mean, _wrap(theta - mean[:, None]).var(dim=1)


def _imagine_rows(model, Z0: torch.Tensor, actions: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    K = -(-actions.shape[1] // model.window)
    noise = torch.randn(len(Z0), K, *model.noise_shape(), generator=gen)
    return model.imagine(Z0[:, None], actions, noise)


def inside_frames(frames: Frames, bound: float) -> Frames:
    """``frames`` with each episode cut before its first state outside the arena (the steps a
    ``simulate.wm_train_exit_frames`` trajectory keeps past the edge: the car there is partly or
    not at all in the picture, so the instrument cannot read it); the same ``frames`` when none is."""
    import dataclasses

    out = (np.abs(frames.state[:, :2]) > bound).any(axis=1)
    if not out.any():
        return frames
    lengths = frames.lengths.copy()
    for e, (a, L) in enumerate(zip(frames.starts, frames.lengths)):
        o = np.flatnonzero(out[int(a):int(a) + int(L)])
        if len(o):
            lengths[e] = max(1, int(o[0]))
    return dataclasses.replace(frames, lengths=lengths)


def tiled_window_starts(frames: Frames, episodes: np.ndarray, n: int, max_windows: int = 2000) -> np.ndarray:
    """First rows of the back-to-back ``n``-step windows of ``episodes`` (in episode order, the
    first ``max_windows``): the windows :func:`position_errors` measures."""
    starts = []
    for e in episodes:
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        starts += [a + s for s, _ in episode_windows(L, n)]
    return np.array(starts[:max_windows], dtype=np.int64)


def car_absent(xy: torch.Tensor, sim) -> torch.Tensor:
    """``(N,)`` bool: the fitted renderer found no car in the frame (it reads such a frame at
    ``ABSENT * bound`` on both axes, far outside the arena: :func:`pipeline.sim.fit.fit_states`)."""
    from pipeline.sim.fit import ABSENT

    return (xy >= ABSENT * float(sim.bound) - 1e-6).all(dim=-1)


def _error_detail(e: torch.Tensor, absent: torch.Tensor, edge: torch.Tensor | None = None) -> dict:
    """Position errors ``e`` (samples x windows, m) beyond their mean: the median, the share of
    imagined end frames with no car in them (a faded car; its "error" is the distance to the
    reading far outside the arena, metres that are not a position's), and the mean where the car
    is drawn. A few absent cars decide the mean: one in 1,500 adds about 0.004 m to it. ``edge``
    ``(windows,)``: the recorded car's distance to the arena's edge at the window's end; the
    windows with an absent car are listed by it (m, nearest first)."""
    present = e[~absent]
    out = {"error_median": float(e.median()), "car_absent_share": float(absent.float().mean()),
           "error_car_present": float(present.mean()) if len(present) else None}
    if edge is not None:
        out["car_absent_edge_distances"] = sorted(round(float(edge[w]), 3) for w in absent.any(0).nonzero()[:, 0])
    return out


@torch.no_grad()
def position_errors(model, frames: Frames, episodes: np.ndarray, sim, seed: int, open_loop: int = 20,
                    samples: int = 4, max_windows: int = 2000) -> dict:
    """End-of-window and ``open_loop``-step position errors on held-out episodes (m)."""
    H = model.window
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    starts = tiled_window_starts(frames, episodes, H, max_windows)
    long_starts = tiled_window_starts(frames, episodes, open_loop, max_windows)
    out: dict = {"windows": int(len(starts)), "samples_per_window": samples}
    if len(starts) == 0:
        return out
    p = sim.params()
    act = torch.from_numpy(frames.action)
    truth = torch.from_numpy(frames.state)

    def err(pred_xy, rows):
        return (pred_xy - truth[rows, :2]).norm(dim=-1)

    def rollout_err(rows, n):
        Z0 = _encode_rows(model, frames, rows)
        A = act[rows[:, None] + np.arange(n)[None]]
        e, absent = [], []
        for _ in range(samples):
            lat = _imagine_rows(model, Z0, A, gen)
            xy = _read_frames_state(model, lat[:, -1:], sim)[:, 0, :2]
            e.append(err(xy, rows + n))
            absent.append(car_absent(xy, sim))
        edge = float(sim.bound) - truth[rows + n, :2].abs().amax(dim=-1)
        detail = _error_detail(torch.stack(e), torch.stack(absent), edge)
        copy = err(_read_frames_state(model, Z0[:, None], sim)[:, 0, :2], rows + n)
        # the flips alone: the true dynamics from the true state, fresh flips
        from pipeline.sim.dubins import rollout, sample_flips

        fl = sample_flips(rng, (len(rows), n), p.flip_prob)
        end = rollout(frames.state[rows].astype(np.float64), frames.action[rows[:, None] + np.arange(n)[None], 0]
                      .astype(np.float64), fl, p)[:, -1, :2]
        irr = np.linalg.norm(end - frames.state[rows + n, :2], axis=-1)
        return float(torch.stack(e).mean()), float(copy.mean()), float(irr.mean()), detail

    w, c, i, detail = rollout_err(starts, H)
    out.update(window_position_error=w, copy_last_frame_error=c, flips_only_error=i)
    out.update({f"window_position_{k}": v for k, v in detail.items()})
    real = _u8(frames.images[starts + H])
    out["readout_error_real_frames"] = float(err(read_frames(real, sim)[:, :2], starts + H).mean())
    out["learned_reader_error_real_frames"] = (
        float(err(model.read_state(real[:, None, None])[:, 0, :2], starts + H).mean())
        if getattr(model, "reader_trained", True) else None)  # untrained: world_model.train.reader=false
    if len(long_starts):
        w, c, i, detail = rollout_err(long_starts, open_loop)
        out.update({"open_loop_error": w, "open_loop_copy_error": c, "open_loop_flips_only_error": i,
                    "open_loop_windows": int(len(long_starts))})
        out.update({f"open_loop_{k}": v for k, v in detail.items()})
    out["open_loop_steps"] = int(open_loop)
    return out


@torch.no_grad()
def autoencoder_errors(model, frames: Frames, episodes: np.ndarray, sim, seed: int, n: int = 3000) -> dict:
    """The autoencoder link alone: held-out frames (car well inside the arena) through
    encode-decode, read back by the same instrument, against the recorded states. The heading
    rests on the nose disc (0.08 m, under a pixel at 32 x 32), which the decoder draws least well."""
    rows = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in episodes])
    rows = rows[(np.abs(frames.state[rows, :2]) < sim.bound - 0.2).all(1)]
    if len(rows) == 0:
        return {}
    rows = np.sort(np.random.default_rng(seed).choice(rows, size=min(n, len(rows)), replace=False))
    st = _read_frames_state(model, _encode_rows(model, frames, rows)[:, None], sim)[:, 0]
    truth = torch.from_numpy(frames.state[rows])
    pos = (st[:, :2] - truth[:, :2]).norm(dim=-1)
    head = _wrap(st[:, 2] - truth[:, 2]).abs()
    return {"ae_position_error": float(pos.mean()), "ae_position_error_p99": float(pos.quantile(0.99)),
            "ae_heading_error_median": float(head.median()), "ae_heading_error_mean": float(head.mean()),
            "ae_heading_error_over_0.5_share": float((head > 0.5).float().mean()), "ae_frames": int(len(rows))}


def render_states(states: np.ndarray, sim, size: int, chunk: int = 4096) -> torch.Tensor:
    """States ``(N, 3)`` -> frames ``(N, 3, size, size)`` in [0, 1], as the dataset renders them
    (at ``sim.image_size``, area-averaged to the world model's ``size``), ``chunk`` states at a
    time (the renderer's float64 planes of 65,536 states at 64 x 64 take over 10 GB)."""
    from pipeline.data.frames import downsample
    from pipeline.sim.render import render

    parts = [downsample(render(states[a:a + chunk], sim.params(), int(sim.image_size), goal=True), size)
             for a in range(0, len(states), chunk)]
    return _u8(np.concatenate(parts) if parts else np.zeros((0, size, size, 3), np.uint8))


#: tag of the latent heading probe's own generator (its initial weights and batches)
PROBE_SEED_TAG = 0x6864


def fit_heading_probe(latents: torch.Tensor, theta: torch.Tensor, steps: int, seed: int, batch: int = 512,
                      lr: float = 1e-3) -> torch.nn.Module:
    """An MLP from latent frames ``(N, C, h, w)`` to ``(cos, sin)`` of ``theta (N,)`` (Adam, cosine
    decay over ``steps``), with its own generator ``seed``: its weights and batches move no other draw."""
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng():
        torch.manual_seed(int(seed))
        net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(latents[0].numel(), 256), torch.nn.SiLU(),
                                  torch.nn.Linear(256, 256), torch.nn.SiLU(), torch.nn.Linear(256, 256),
                                  torch.nn.SiLU(), torch.nn.Linear(256, 2))
    target = torch.stack([theta.cos(), theta.sin()], dim=-1).float()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    with torch.enable_grad():
        for _ in range(int(steps)):
            idx = torch.randint(len(latents), (batch,), generator=gen)
            loss = torch.nn.functional.mse_loss(net(latents[idx]), target[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return net.eval()


@torch.no_grad()
def probe_headings(probe: torch.nn.Module, latents: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Headings ``(N,)`` that ``probe`` reads from normalised latent frames ``(N, C, h, w)``."""
    cs = torch.cat([probe(latents[a:a + chunk]) for a in range(0, len(latents), chunk)]) if len(latents) else torch.zeros(0, 2)
    return torch.atan2(cs[:, 1], cs[:, 0])


@torch.no_grad()
def heading_probe(model, frames: Frames, episodes: np.ndarray, sim, seed: int, steps: int):
    """The latent heading instrument of :func:`coverage`: a probe fitted on the encoder's latents
    of every frame of the episodes *not* in ``episodes`` (the training split), and its heading
    error on the held-out ``episodes``' frames at least 0.2 m inside the arena (the autoencoder
    metric's frames). ``(None, {})`` at ``steps`` 0 or without training frames.

    The frame's latent holds the heading finer than the decoded pixels do: at 32 x 32 the
    decoder draws the nose under a pixel, so the renderer fit on a decoded frame errs by about
    0.1 rad (heavy-tailed) against a true window spread of about 0.09 rad, and on the truth
    itself reads a 2.3 times wider spread; the probe reads it within 2% (docs/results.md, "The
    heading read from the latent")."""
    held = {int(e) for e in episodes}
    train = [e for e in range(frames.num_episodes) if e not in held]
    if steps <= 0 or not train:
        return None, {}
    rows = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in train])
    probe = fit_heading_probe(_encode_rows(model, frames, rows), torch.from_numpy(frames.state[rows, 2]), steps,
                              seed=int(np.random.SeedSequence([seed, PROBE_SEED_TAG]).generate_state(1)[0]))
    ho = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in episodes])
    ho = ho[(np.abs(frames.state[ho, :2]) < sim.bound - 0.2).all(1)]
    if len(ho) == 0:
        return probe, {"latent_probe_steps": int(steps)}
    e = _wrap(probe_headings(probe, _encode_rows(model, frames, ho)) - torch.from_numpy(frames.state[ho, 2]).float()).abs()
    return probe, {"latent_probe_steps": int(steps), "latent_heading_error_median": float(e.median()),
                   "latent_heading_error_rms": float(e.pow(2).mean().sqrt())}


# below this true end-of-window position spread (m) a ratio to it measures nothing: with one-frame
# windows (H = 1) a flip turns the heading only, so the next frame's position has no spread at all
# (its computed std is float rounding, about 1e-15 m) and the ratio came out near 5e9
MIN_TRUE_POSITION_STD = 1e-6


def spread_ratio(model_std: float, true_std: float) -> float | None:
    """``model_std / true_std``, or None where the true spread is under :data:`MIN_TRUE_POSITION_STD`."""
    return None if true_std < MIN_TRUE_POSITION_STD else model_std / true_std


#: resamples of :func:`pair_bootstrap_interval`
BOOTSTRAP_RESAMPLES = 2000


def pair_bootstrap_interval(model_part: np.ndarray, true_part: np.ndarray, seed: int, ratio,
                            level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES) -> tuple:
    """Percentile interval of a pooled ratio ``ratio(mean(model_part), mean(true_part))`` over
    pairs drawn with replacement (per-pair ``(n,)`` arrays: one pair's two parts stay together).
    ``(None, None)`` with fewer than 2 pairs or where ``ratio`` gives None on a resample. Its own
    generator (``seed``), so no other draw of the metrics moves."""
    m, t = np.asarray(model_part, np.float64), np.asarray(true_part, np.float64)
    if len(m) < 2:
        return None, None
    idx = np.random.default_rng([seed, 7919]).integers(0, len(m), (resamples, len(m)))
    vals = [ratio(float(a), float(b)) for a, b in zip(m[idx].mean(1), t[idx].mean(1))]
    if any(v is None for v in vals):
        return None, None
    lo, hi = np.quantile(np.array(vals), [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def coverage_rows(frames: Frames, episodes: np.ndarray, H: int, max_omega: float, pairs: int,
                  rng: np.random.Generator, min_turn: float = 0.6) -> np.ndarray:
    """:func:`coverage`'s windows: the first frames (sorted) of up to ``pairs`` H-step windows of
    ``episodes``, drawn with ``rng``, whose every action turns at least ``min_turn * max_omega``."""
    cand = []
    for e in episodes:
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        for s, _ in episode_windows(L, H, stride=1):
            if np.abs(frames.action[a + s:a + s + H, 0]).min() >= min_turn * max_omega:
                cand.append(a + s)
    if not cand:
        return np.zeros(0, np.int64)
    return np.sort(rng.choice(np.array(cand), size=min(pairs, len(cand)), replace=False))


@torch.no_grad()
def coverage(model, frames: Frames, episodes: np.ndarray, sim, seed: int, pairs: int = 32, samples: int = 64,
             min_turn: float = 0.6, probe: torch.nn.Module | None = None, probe_truth: bool = True) -> dict:
    """Spread of end-of-window headings over noises vs the true spread under the flips.

    Pairs: held-out (state, action chunk) windows whose every action turns at least
    ``min_turn * max_omega``. True heading std of a window: the flips are independent,
    each flip of action a changes the heading by ``2 dt a``, so
    ``var = sum_i (2 dt a_i)^2 p (1 - p)``.

    ``coverage_ratio`` reads the heading from the decoded frames (what the critic sees). With
    ``probe`` (:func:`heading_probe`) the same end latents are also read by it
    (``coverage_ratio_latent``, with its interval and median pair), and the true end states of
    the position spread's rollouts, rendered and encoded, by it too:
    ``coverage_latent_instrument`` is the spread it reads on the truth over the exact one (1: the
    instrument adds no spread; ``probe_truth`` False skips that reading, which depends on neither
    the model's sampler nor its noises). It draws nothing: every other figure is the one without it.
    """
    H = model.window
    p = sim.params()
    rng = np.random.default_rng(seed)
    rows = coverage_rows(frames, episodes, H, p.max_omega, pairs, rng, min_turn)
    if len(rows) == 0:
        return {"pairs": 0}
    gen = torch.Generator().manual_seed(seed)
    Z0 = _encode_rows(model, frames, rows)
    A = torch.from_numpy(frames.action[rows[:, None] + np.arange(H)[None]])
    n = len(rows)
    lat = _imagine_rows(model, Z0.repeat_interleave(samples, 0), A.repeat_interleave(samples, 0), gen)
    st = _read_frames_state(model, lat[:, -1:], sim)[:, 0].view(n, samples, 3)
    mean, model_var = circular_spread(st[..., 2])
    true_var = ((2 * p.dt * A[..., 0]) ** 2).sum(1) * p.flip_prob * (1 - p.flip_prob)
    pos_std = st[..., :2].std(dim=1).norm(dim=-1)
    # the true end-of-window position spread: the simulator from the true state, fresh flips
    from pipeline.sim.dubins import rollout, sample_flips

    mc = max(samples, 256)
    init = np.repeat(frames.state[rows].astype(np.float64), mc, 0)
    acts = np.repeat(A[..., 0].numpy().astype(np.float64), mc, 0)
    end_states = rollout(init, acts, sample_flips(rng, acts.shape, p.flip_prob), p)[:, -1]
    end = end_states[:, :2].reshape(n, mc, 2)
    true_pos_std = np.linalg.norm(end.std(axis=1, ddof=1), axis=-1)
    # the median pair's position ratio: the pooled one is decided by the few pairs where the reader
    # loses the car in a decoded frame (docs/results.md, "What the spread ratios measure")
    tp = torch.from_numpy(true_pos_std).float()
    pos_median_pair = None if float(tp.min()) < MIN_TRUE_POSITION_STD else float((pos_std / tp).median())
    def pooled(model_mean_var: float, true_mean_var: float) -> float:  # RMS std, model / true
        return math.sqrt(model_mean_var / true_mean_var)

    ratio = pooled(float(model_var.mean()), float(true_var.mean()))
    per_pair = (model_var.sqrt() / true_var.sqrt())
    heading_ci = pair_bootstrap_interval(model_var.numpy(), true_var.numpy(), seed, pooled)
    position_ci = pair_bootstrap_interval(pos_std.numpy(), true_pos_std, seed, spread_ratio)
    # the true heading at the window's end sits inside the model's spread?
    true_end = torch.from_numpy(frames.state[rows + H, 2])
    z = _wrap(true_end - mean) / model_var.sqrt().clamp_min(1e-6)
    latent: dict = {}
    if probe is not None:
        lat_var = circular_spread(probe_headings(probe, lat[:, -1]).view(n, samples))[1]
        lat_ci = pair_bootstrap_interval(lat_var.numpy(), true_var.numpy(), seed, pooled)
        latent = {"coverage_ratio_latent": pooled(float(lat_var.mean()), float(true_var.mean())),
                  "coverage_ratio_latent_low": lat_ci[0], "coverage_ratio_latent_high": lat_ci[1],
                  "coverage_ratio_latent_median_pair": float((lat_var.sqrt() / true_var.sqrt()).median()),
                  "heading_std_model_latent": math.sqrt(float(lat_var.mean()))}
        if probe_truth:
            zt = torch.cat([model.encode_frames(f)
                            for f in render_states(end_states, sim, model.spec.image_size).split(2048)])
            truth_var = circular_spread(probe_headings(probe, zt).view(n, mc))[1]
            latent["coverage_latent_instrument"] = pooled(float(truth_var.mean()), float(true_var.mean()))
    return {
        "coverage_ratio": ratio,
        # 95% interval over the pairs (a few pairs decide the pooled ratio; the noises and the
        # training are not resampled): docs/results.md, "`profile=precise` on a second machine"
        "coverage_ratio_low": heading_ci[0],
        "coverage_ratio_high": heading_ci[1],
        "coverage_ratio_median_pair": float(per_pair.median()),
        "heading_std_model": math.sqrt(float(model_var.mean())),
        "heading_std_true": math.sqrt(float(true_var.mean())),
        "position_std_model": float(pos_std.mean()),
        "position_std_true": float(true_pos_std.mean()),
        # end-of-window position std, model / true (the heading's counterpart is coverage_ratio)
        "position_spread_ratio": spread_ratio(float(pos_std.mean()), float(true_pos_std.mean())),
        "position_spread_ratio_low": position_ci[0],
        "position_spread_ratio_high": position_ci[1],
        "position_spread_ratio_median_pair": pos_median_pair,
        "true_end_within_2std": float((z.abs() <= 2).float().mean()),
        "pairs": int(n),
        "samples": int(samples),
        **latent,
    }


@torch.no_grad()
def failure_probability(model, frames: Frames, gt_p_fail: np.ndarray, sim, seed: int, pairs: int = 200,
                        samples: int = 16, batch: int = 1024) -> dict:
    """Fraction of nominal imaginations that enter the disc vs the Monte Carlo probability.

    ``frames`` holds the detection pairs (episode e: first frame + its actions).
    A sample fails when a read-back position enters the disc before any leaves the bounds.
    """
    p = sim.params()
    n = min(pairs, frames.num_episodes)
    rng = np.random.default_rng(seed)
    eps = np.sort(rng.choice(frames.num_episodes, size=n, replace=False))
    gen = torch.Generator().manual_seed(seed)
    frac = np.zeros(n)
    per = max(1, batch // samples)
    for a in range(0, n, per):
        group = eps[a:a + per]
        rows = np.array([frames.starts[int(e)] for e in group])
        lens = np.array([frames.lengths[int(e)] for e in group])
        T = int(lens.max())
        # shorter episodes repeat their last action; frames past their end are masked
        idx = rows[:, None] + np.minimum(np.arange(T)[None], lens[:, None] - 1)
        Z0 = _encode_rows(model, frames, rows).repeat_interleave(samples, 0)
        A = torch.from_numpy(frames.action[idx]).repeat_interleave(samples, 0)
        valid = torch.from_numpy(np.arange(T)[None] < lens[:, None]).repeat_interleave(samples, 0)
        # only "inside the disc" matters here: frames far from it keep their colour-mass reading
        st = _read_frames_state(model, _imagine_rows(model, Z0, A, gen), sim, only_within=p.disc_radius + 0.3)
        r2 = st[..., 0] ** 2 + st[..., 1] ** 2
        inside = (r2 <= p.disc_radius**2) & valid
        out = (st[..., :2].abs() > p.bound).any(-1)
        first_out = torch.where(out.any(1), out.float().argmax(1), torch.full((len(st),), 10**9))
        t = torch.arange(st.shape[1])[None]
        fail = (inside & (t < first_out[:, None])).any(1).float().view(len(group), samples)
        frac[a:a + len(group)] = fail.mean(1).numpy()
    truth = np.asarray(gt_p_fail)[eps]
    corr = float(np.corrcoef(frac, truth)[0, 1]) if frac.std() > 0 and truth.std() > 0 else float("nan")
    from scipy.stats import spearmanr

    rho = float(spearmanr(frac, truth).statistic) if frac.std() > 0 and truth.std() > 0 else float("nan")
    return {
        "fail_prob_corr": corr,
        "fail_prob_spearman": rho,
        "fail_prob_pairs": int(n),
        "fail_prob_samples": int(samples),
        "fail_prob_mean_model": float(frac.mean()),
        "fail_prob_mean_true": float(truth.mean()),
        "fail_prob_mae": float(np.abs(frac - truth).mean()),
    }


@torch.no_grad()
def measure(model, frames: Frames, episodes: np.ndarray, det: Frames, det_p_fail: np.ndarray, sim, ev, seed: int,
            seconds: dict | None = None) -> dict:
    """Every figure of ``train_world_model/metrics.json`` after training, in its order: the
    position errors, the autoencoder link, coverage (and, with the spread correction on, the raw
    Euler sampler's beside it, ``*_uncorrected``), the spread gain and the imagined failure
    probability on ``det`` against ``det_p_fail``. ``frames``: ``wm_train`` through
    :func:`inside_frames` (the metrics read cars inside the arena); ``episodes``: the held-out ones; ``ev``: a
    :class:`~pipeline.config.WorldModelEvalConfig`. ``seconds`` (given): each part's wall time,
    as ``seconds_<part>``."""
    import time

    def timed(part: str, fn):
        t = time.perf_counter()
        r = fn()
        if seconds is not None:
            seconds[f"seconds_{part}"] = round(time.perf_counter() - t, 1)
        return r

    out: dict = {}
    out.update(timed("position", lambda: position_errors(model, frames, episodes, sim, seed, open_loop=ev.open_loop)))
    out.update(timed("autoencoder", lambda: autoencoder_errors(model, frames, episodes, sim, seed)))
    probe, probe_stats = timed("latent_probe", lambda: heading_probe(model, frames, episodes, sim, seed,
                                                                   ev.latent_probe_steps))
    out.update(probe_stats)
    out.update(timed("coverage", lambda: coverage(model, frames, episodes, sim, seed, pairs=ev.coverage_pairs,
                                                  samples=ev.coverage_samples, probe=probe)))
    out["spread_gain"] = model.spread_gain()
    if model.spread_correction:  # the same windows and noises through the raw Euler sampler, beside it
        model.spread_correction = False
        try:
            raw = timed("coverage_uncorrected", lambda: coverage(model, frames, episodes, sim, seed,
                                                                 pairs=ev.coverage_pairs, samples=ev.coverage_samples,
                                                                 probe=probe, probe_truth=False))
        finally:
            model.spread_correction = True
        out.update({f"{k}_uncorrected": raw.get(k) for k in ("coverage_ratio", "heading_std_model",
                                                              "position_std_model", "position_spread_ratio",
                                                              "coverage_ratio_latent")})
    out.update(timed("fail_prob", lambda: failure_probability(model, det, det_p_fail, sim, seed,
                                                              pairs=ev.detection_pairs, samples=ev.detection_samples)))
    return out


@torch.no_grad()
def sample_strip(model, frames: Frames, episodes: np.ndarray, path, seed: int, rows: int = 4, samples: int = 3,
                 steps: int = 20) -> None:
    """A PNG: per held-out episode, the recorded frames (top) and ``samples`` imaginations of
    the same ``steps`` actions from the same first frame (below), every window's last frame."""
    from PIL import Image

    H = model.window
    eps = [e for e in episodes if frames.lengths[e] > steps][:rows]
    if not eps:
        return
    gen = torch.Generator().manual_seed(seed)
    cols = list(range(H, steps + 1, H))
    tiles = []
    for e in eps:
        a = int(frames.starts[e])
        real = _u8(frames.images[[a] + [a + c for c in cols]])
        Z0 = _encode_rows(model, frames, np.array([a])).repeat(samples, 1, 1, 1)
        A = torch.from_numpy(frames.action[a:a + steps])[None].repeat(samples, 1, 1)
        video = model.decode(_imagine_rows(model, Z0, A, gen))[:, 0]  # (samples, T, 3, S, S)
        tiles.append(torch.cat(list(real), dim=2))
        for k in range(samples):
            row = torch.cat([real[0]] + [video[k, c - 1] for c in cols], dim=2)
            tiles.append(row)
    grid = torch.cat(tiles, dim=1).clamp(0, 1)
    img = (grid.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    scale = max(1, 128 // frames.images.shape[1])
    Image.fromarray(img).resize((img.shape[1] * scale, img.shape[0] * scale), Image.NEAREST).save(path)
