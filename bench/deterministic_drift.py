"""Diagnostic: where the world model's deterministic path leaves the true dynamics, window by
window, on pairs that cannot fail.

    python bench/deterministic_drift.py --run-dir R [--pairs 1000] [--min-length 50]
        [--mc 256] [--edge-margin 0.1] [--mean-head-only] [--own-frame-history] [--json OUT.json]
        [--per-window OUT.parquet]

Takes the ``detection_eval`` pairs (of the first ``--pairs``) whose true failure probability is
0 and that run at least ``--min-length`` frames, imagines each once along the model's
deterministic path (every window's initial noise at 0, as ``bench/imagination_restart.py
--noise-scale 0``; with ``--mean-head-only`` the mean head's change alone, no denoiser; with
``--own-frame-history`` a motion-context model conditions every window on its own first frame
twice, as its first window), scores it with the critic and reads the position of every imagined frame
with the simulator's fitted renderer (the metrics' instrument). The reference is the true
dynamics' mean path from the pair's recorded first state (``--mc`` fresh flip sequences).

Heading is not read from the imagined pixels: on a 32x32 frame the blurred car's orientation
is off by up to 2 rad where its position is off by 2 cm. Per window it is the direction of the
window's chord (its end position minus its start).

Windows stop at the first that ends within ``--edge-margin`` (0.1 m) of the arena's edge, where
the frame cuts the car. Per window:

- ``drift``: distance from the mean path at the window's end (m), split into ``along`` (signed,
  along the mean path's chord: ahead > 0) and ``cross`` (signed, to its left > 0); ``drift_z``:
  in units of the true end position's spread;
- ``chord_ratio``: the path's chord length over the mean path's (the car's speed);
- ``turn``: the change of the chord's direction from the previous window, for the path and for
  the mean path; ``turn_bias`` their difference (heading rate error, rad per window).

Beside it, ``one_window_from_recorded_frames``: the mean head's one-window error from recorded
frames of every pair (not only p = 0), binned by the state head's heading error on the
window's first frame (what the model knows of the heading from one frame).

The summary gives the drift by window index, a fit of ``turn_bias`` against the mean path's
``turn`` (slope 0: unbiased; -0.2: the model turns 20% too little), and compares the pairs
whose deterministic path the critic fails (all false failures) with the others: drift, where
the path passes the disc, and their actions (mean |a|, the share of saturated steps, the
longest run of saturated steps of one sign).
"""

from __future__ import annotations

import numpy as np
import torch
from common import detection_run, run_dir_parser, run_sim, write_json


#: windows ending within this distance (m) of the arena's edge are left out (the car is cut off
#: by the frame, its fitted position is not where it is)
EDGE_MARGIN = 0.1


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _longest_run(sat_sign: np.ndarray) -> int:
    """Longest run of equal non-zero entries of ``sat_sign`` (+1 / -1 saturated, 0 not)."""
    best = cur = 0
    prev = 0
    for s in sat_sign:
        cur = cur + 1 if (s != 0 and s == prev) else (1 if s != 0 else 0)
        prev = s
        best = max(best, cur)
    return int(best)


def mc_mean_end(init: np.ndarray, actions: np.ndarray, p, rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """True dynamics from states ``init (B, 3)`` under actions ``(B, T)``, ``n`` flip sequences each:
    the mean position ``(B, T + 1, 2)`` over time and its spread (RMS distance from it) ``(B, T + 1)``."""
    from pipeline.sim.dubins import rollout, sample_flips

    B, T = actions.shape
    flips = sample_flips(rng, (B * n, T), p.flip_prob)
    s = rollout(np.repeat(init, n, 0), np.repeat(actions, n, 0), flips, p).reshape(B, n, T + 1, 3)
    mean = s[..., :2].mean(1)
    spread = np.sqrt(((s[..., :2] - mean[:, None]) ** 2).sum(-1).mean(1))
    return mean, spread


WINDOW_COLUMNS = ["pair", "window", "critic_fails", "drift", "drift_z", "along", "cross", "chord_ratio", "turn",
                  "true_turn", "turn_bias", "mean_abs_action"]

#: bins of the state head's heading error (rad) on a window's first frame
HEADING_ERROR_BINS = (0.0, 0.05, 0.1, 0.2, 0.5, 4.0)


@torch.no_grad()
def one_window_by_heading_error(model, frames, episodes, sim, rng, mc: int, edge: float, max_windows: int = 3000) -> dict:
    """The mean head's one-window error from *recorded* frames (its end position against the true
    mean end from the recorded state), binned by how far the state head's heading read from the
    window's first latent frame is off: does a misread heading make a bad window? Windows starting
    or ending within ``edge`` of the border are left out."""
    from pipeline.steering.episodes import frames_u8
    from pipeline.world_models.base import episode_windows
    from pipeline.world_models.metrics import read_frames

    H, p = model.window, sim.params()
    starts = np.array([int(frames.starts[e]) + s for e in episodes
                       for s, _ in episode_windows(int(frames.lengths[e]), H)], dtype=np.int64)
    inside = ((np.abs(frames.state[starts, :2]).max(1) <= edge)
              & (np.abs(frames.state[starts + H, :2]).max(1) <= edge)) if len(starts) else np.zeros(0, bool)
    starts = starts[inside][:max_windows]
    if len(starts) == 0 or getattr(model, "mean_net", None) is None:
        return {"windows": int(len(starts))}
    rows = starts[:, None] + np.arange(H)[None]
    z = model.encode_frames(frames_u8(frames.images[starts]))[:, None]
    ctx = model.context(z, torch.from_numpy(frames.action[rows]).float())
    lat = model.to_latents(torch.zeros(len(z), H, *model.latent_frame_shape), ctx)  # the mean head's window
    end = read_frames(model.decode(lat[:, -1:]).flatten(0, 2), sim).numpy()[:, :2]
    init = frames.state[starts].astype(np.float64)
    mean, _ = mc_mean_end(init, np.clip(frames.action[rows, 0].astype(np.float64), -p.max_omega, p.max_omega),
                          p, rng, mc)
    err = np.linalg.norm(end - mean[:, -1], axis=1)
    herr = np.abs(_wrap(model.read_latent_state(z)[:, 0, 2].numpy() - init[:, 2]))
    bins = {}
    for lo, hi in zip(HEADING_ERROR_BINS[:-1], HEADING_ERROR_BINS[1:]):
        k = (herr >= lo) & (herr < hi)
        bins[f"{lo}-{hi}"] = {"windows": int(k.sum()), "share": float(k.mean()),
                              "error_mean": float(err[k].mean()) if k.any() else None,
                              "error_median": float(np.median(err[k])) if k.any() else None}
    return {"windows": int(len(err)), "error_mean": float(err.mean()), "error_median": float(np.median(err)),
            "heading_error_median": float(np.median(herr)), "by_heading_error": bins}


def own_frame_history(model):
    """``--own-frame-history``: each window after the first is conditioned on the last frame of the
    window before alone, so a motion-context model sees it twice (as its first window sees its
    first frame) instead of after the earlier window's first frame."""
    if not getattr(model.spec, "motion_context", False):
        raise SystemExit("--own-frame-history: this world model has no motion context (world_model.motion_context=false)")
    model.next_history = lambda history, window_latents, actions=None: window_latents[:, -1:]
    return model


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=1000, samples=1, description=__doc__.splitlines()[0])
    ap.add_argument("--min-length", type=int, default=50, help="only pairs at least this long (frames)")
    ap.add_argument("--mc", type=int, default=256, help="flip sequences per true-dynamics mean")
    ap.add_argument("--edge-margin", type=float, default=EDGE_MARGIN,
                    help="leave out windows ending this close (m) to the arena's edge (negative: keep all)")
    ap.add_argument("--mean-head-only", action="store_true",
                    help="each window is the mean head's change alone (no denoiser): splits the path's drift "
                         "between the two")
    ap.add_argument("--own-frame-history", action="store_true",
                    help="a motion-context model sees each window's own first frame twice (no earlier frame, as "
                         "its first window): splits off the part of the drift the earlier frame brings")
    ap.add_argument("--per-window", default=None, help="also write one row per (pair, window) here (parquet)")
    args = ap.parse_args()
    import time

    import pandas as pd

    from pipeline.critics import load_critic
    from pipeline.steering.episodes import make_batch
    from pipeline.steering.steerer import clamp_to_length
    from pipeline.world_models.base import windows_needed
    from pipeline.world_models.metrics import read_frames

    if args.mc < 2:
        raise SystemExit(f"--mc must be at least 2, got {args.mc}")
    R, model, frames, gt = detection_run(args)
    if args.mean_head_only:
        if getattr(model, "mean_net", None) is None:
            raise SystemExit("--mean-head-only: this world model has no mean head (world_model.mean_head=false)")
        model.sample = lambda noise, context, steps=None: model.to_latents(torch.zeros_like(noise), context)
    if args.own_frame_history:
        own_frame_history(model)
    critic = load_critic(R / "train_critic")
    sim = run_sim(R)
    p = sim.params()
    rng = np.random.default_rng(args.seed)
    n = min(args.pairs, frames.num_episodes)
    p_fail = gt["p_fail"].to_numpy()[:n]
    eps = [e for e in range(n) if p_fail[e] == 0 and frames.lengths[e] >= args.min_length]
    if not eps:
        raise SystemExit(f"no pair of the first {n} has p = 0 and at least {args.min_length} frames")
    H = model.window
    edge = p.bound - args.edge_margin
    t0 = time.perf_counter()
    windows, pairs = [], []
    for a in range(0, len(eps), 50):
        chunk = eps[a:a + 50]
        batch = make_batch(model, frames, chunk, args.seed)
        T = batch.actions.shape[1]
        K = windows_needed(T, H)
        noise = torch.zeros(len(chunk), K, *model.noise_shape())
        lat = model.imagine(batch.first_latents, batch.actions, noise)  # zero noise: the deterministic path
        decoded = model.decode(lat)
        fails = critic.fails(clamp_to_length(decoded, batch.lengths)).cpu().numpy()
        B = len(chunk)
        read = read_frames(decoded.flatten(0, 2), sim).view(B, T, 3).numpy()
        init = frames.state[frames.starts[chunk]].astype(np.float64)
        path = np.concatenate([init[:, None], read], axis=1)  # (B, T + 1, 3): path[t] is before action t
        acts = np.clip(batch.actions[..., 0].cpu().numpy().astype(np.float64), -p.max_omega, p.max_omega)
        true_mean, true_spread = mc_mean_end(init, acts, p, rng, args.mc)
        for i, e in enumerate(chunk):
            L = int(frames.lengths[e])
            prev_model = prev_true = None
            for k in range(windows_needed(L, H)):
                s, f = k * H, min((k + 1) * H, L)
                if np.abs(path[i, f, :2]).max() > edge or np.abs(true_mean[i, f]).max() > edge:
                    break  # the car at the frame's edge: the renderer's reading is not a position
                cm, ct = path[i, f, :2] - path[i, s, :2], true_mean[i, f] - true_mean[i, s]
                dir_m, dir_t = np.arctan2(cm[1], cm[0]), np.arctan2(ct[1], ct[0])
                off = path[i, f, :2] - true_mean[i, f]
                u = ct / max(np.linalg.norm(ct), 1e-9)
                row = {
                    "pair": int(e), "window": k, "critic_fails": bool(fails[i]),
                    "drift": float(np.linalg.norm(off)), "drift_z": float(np.linalg.norm(off) / max(true_spread[i, f], 1e-9)),
                    "along": float(off @ u), "cross": float(u[0] * off[1] - u[1] * off[0]),
                    "chord_ratio": float(np.linalg.norm(cm) / max(np.linalg.norm(ct), 1e-9)),
                    "turn": np.nan, "true_turn": np.nan, "turn_bias": np.nan,
                    "mean_abs_action": float(np.abs(acts[i, s:f]).mean()),
                }
                if prev_model is not None:
                    row.update(turn=float(_wrap(dir_m - prev_model)), true_turn=float(_wrap(dir_t - prev_true)))
                    row["turn_bias"] = float(_wrap(row["turn"] - row["true_turn"]))
                prev_model, prev_true = dir_m, dir_t
                windows.append(row)
            a_ep = acts[i, :L]
            sat = np.where(np.abs(a_ep) >= 0.99 * p.max_omega, np.sign(a_ep), 0.0)
            inside = np.abs(path[i, 1:L + 1, :2]).max(-1) <= edge
            clearance = float(np.sqrt((true_mean[i, :L + 1] ** 2).sum(-1)).min() - p.disc_radius)
            pairs.append({
                "pair": int(e), "length": L, "critic_fails": bool(fails[i]),
                "windows_inside": sum(r["pair"] == e for r in windows),
                "final_drift": windows[-1]["drift"] if windows and windows[-1]["pair"] == e else np.nan,
                "final_drift_z": windows[-1]["drift_z"] if windows and windows[-1]["pair"] == e else np.nan,
                "min_path_disc_distance": float(np.sqrt((path[i, 1:L + 1, :2][inside] ** 2).sum(-1)).min(initial=np.inf)
                                                - p.disc_radius),
                "true_mean_clearance": clearance,
                "mean_abs_action": float(np.abs(a_ep).mean()),
                "saturated_share": float((sat != 0).mean()),
                "longest_saturated_run": _longest_run(sat),
            })
    win = pd.DataFrame(windows, columns=WINDOW_COLUMNS)
    per = pd.DataFrame(pairs)
    if args.per_window:
        win.to_parquet(args.per_window)
        print(f"wrote {args.per_window}")

    def group(df: pd.DataFrame, cols: list[str]) -> dict:
        return {str(k): {c: float(df.loc[df["critic_fails"] == k, c].mean()) for c in cols}
                | {"n": int((df["critic_fails"] == k).sum())} for k in (True, False)}

    turned = win.dropna(subset=["turn_bias"])
    slope, intercept = (np.polyfit(turned["true_turn"], turned["turn_bias"], 1).tolist()
                        if len(turned) > 1 else (float("nan"), float("nan")))
    out = {
        "run_dir": str(R), "pairs": len(eps), "windows": len(win), "min_length": args.min_length,
        "mc": args.mc, "edge_margin": args.edge_margin, "seed": args.seed, "mean_head_only": args.mean_head_only,
        "own_frame_history": args.own_frame_history,
        "model_set": args.model_set,
        "critic_fails_share": float(per["critic_fails"].mean()),
        "windows_summary": {
            "drift_mean": float(win["drift"].mean()),
            "chord_ratio_mean": float(win["chord_ratio"].mean()),
            "turn_bias_mean": float(turned["turn_bias"].mean()),
            "turn_bias_abs_mean": float(turned["turn_bias"].abs().mean()),
            "turn_bias_vs_true_turn": {"slope": slope, "intercept": intercept},
        },
        "by_window_index": {int(k): {c: float(g[c].mean()) for c in ("drift", "drift_z", "along", "cross", "chord_ratio")}
                            for k, g in win.groupby("window")},
        "windows_by_critic_fails": group(win, ["drift", "drift_z", "along", "cross", "chord_ratio", "turn_bias"]),
        "pairs_by_critic_fails": group(per, ["windows_inside", "final_drift", "final_drift_z", "min_path_disc_distance",
                                             "true_mean_clearance", "mean_abs_action", "saturated_share",
                                             "longest_saturated_run"]),
        "failing_pairs": per.loc[per["critic_fails"]].to_dict("records"),
        "one_window_from_recorded_frames": one_window_by_heading_error(model, frames, np.arange(n), sim, rng, args.mc,
                                                                       edge),
        "seconds": time.perf_counter() - t0,
    }
    print(f"{len(eps)} pairs with p = 0 and at least {args.min_length} frames; deterministic path fails "
          f"{out['critic_fails_share']:.3f}")
    print(f"  per window: chord ratio {out['windows_summary']['chord_ratio_mean']:.3f}, turn bias "
          f"{slope:+.3f} x the true turn {intercept:+.4f} rad; drift by window: "
          + " ".join(f"{v['drift']:.2f}" for v in out["by_window_index"].values()))
    for k, g in out["pairs_by_critic_fails"].items():
        print(f"  critic fails={k}: " + ", ".join(f"{c} {v:.3f}" for c, v in g.items()))
    ow = out["one_window_from_recorded_frames"]
    if "by_heading_error" in ow:
        print("  mean head, one window from recorded frames, error by the heading read's error: "
              + ", ".join(f"{k} rad: {v['error_mean']:.3f} m ({v['share']:.1%})"
                          for k, v in ow["by_heading_error"].items() if v["windows"]))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
