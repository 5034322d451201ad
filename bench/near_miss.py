"""Diagnostic: on the pairs that rarely or never fail, is the imagined car nearer the disc (a
bias) or more spread about it (a spread) than the simulated one?

    python bench/near_miss.py --run-dir R [--pairs 1000] [--samples 10] [--max-p 0.05] [--mc 256]
        [--json OUT.json] [--parquet OUT.parquet]

On the ``detection_eval`` pairs (of the first ``--pairs``) whose true failure probability is at
most ``--max-p``, measures each outcome's *clearance*: how close the car comes to the disc's edge
(m, over the pair's frames, until it leaves the arena; negative: it enters), three ways:

- ``sim``: ``--mc`` simulator rollouts with fresh flips, from the true states (exact);
- ``ae``: the first ``--samples`` of those rollouts rendered, through the world model's
  autoencoder (encode, decode) and read back by the simulator's fitted renderer
  (:func:`pipeline.sim.fit.fit_states`): the instrument's own effect on a clearance;
- ``model``: ``--samples`` imaginations from independent noises (the nominal sampler), read the
  same way.

Frames the fit finds no car in (a faded car, read far outside the arena) do not count toward a
clearance. By bin of true p (``by_p``) and of the simulator's mean clearance (``by_clearance``)
it prints and writes each source's mean clearance; the model's mean offset from the
autoencoder's, like for like (``bias``: negative, nearer the disc; ``ae_bias``: the
autoencoder's from the simulator's, the instrument's own); the ratio of the model's per-pair
clearance std to the autoencoder's (``spread_ratio``; ``ae_spread_ratio``: the autoencoder's to
the simulator's); and the share of outcomes whose read clearance is negative (``*_enters``: what
a perfect critic would flag). A pair fails in imagination mostly by bias when the bias is
several of its spreads, mostly by spread when the spread ratio is well above 1 at a bias near 0.
``first_frame``: for the pairs the model fails with its whole path off (mean clearance at
least ``--bias-cut`` below the autoencoder's) and for the others, how badly the model read the
heading of the pair's first frame (its state head on the latent; ``_ae``: the fitted renderer on
the decoded frame): median and share over 0.5 rad.
``by_edge``: the same by how near the pair's recorded path comes to the arena's edge (m; the
paths that reach it mostly leave the arena there, the others stay inside for every step).
``off_path``: per bin of true p, the imagined entering share and the part of it the off-path
pairs make. ``--parquet`` writes one row per pair; ``--from-parquet`` regroups such rows (no
imagining).
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import torch
from common import bootstrap_mean_ci, clearance_of_states, detection_run, run_dir_parser, run_sim, write_json

ONLY_WITHIN = 0.6  # m from the disc centre: frames farther off keep the fit's colour start (a few cm)
CLEARANCE_BINS = (-1.0, 0.05, 0.1, 0.2, 0.5, 10.0)  # m, the simulator's mean clearance of a pair
EDGE_BINS = (-1.0, 0.1, 0.2, 0.35, 10.0)  # m, the recorded path's closest approach to the arena's edge


def _angle(a: float) -> float:
    """``|a|`` wrapped to [0, pi]."""
    return float(abs(math.atan2(math.sin(a), math.cos(a))))


def _mean_std(name: str, c: np.ndarray) -> dict:
    """``<name>_mean`` / ``<name>_std`` of a pair's finite clearances (None where too few)."""
    c = c[np.isfinite(c)]
    return {f"{name}_mean": float(c.mean()) if len(c) else None, f"{name}_std": float(c.std()) if len(c) > 1 else None}


def clearance_of_reads(xy: torch.Tensor, absent: torch.Tensor, p) -> np.ndarray:
    """``(N, T, 2)`` positions read from frames (``absent``: no car found) -> ``(N,)`` closest
    approach to the disc's edge (m) over the frames with a car, before the first frame read
    outside the arena."""
    d = xy.norm(dim=-1) - p.disc_radius
    outside = (xy.abs() > p.bound).any(-1) & ~absent
    left = torch.cumsum(outside.int(), dim=1) > 0
    return torch.where(left | absent, torch.tensor(float("inf")), d).amin(dim=1).numpy()


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=1000, samples=10, description=__doc__.splitlines()[0])
    ap.add_argument("--max-p", type=float, default=0.05)
    ap.add_argument("--mc", type=int, default=256, help="simulator rollouts per pair")
    ap.add_argument("--parquet", type=Path, default=None)
    ap.add_argument("--from-parquet", type=Path, default=None,
                    help="regroup the rows a run wrote with --parquet (the same --pairs / --max-p) instead of imagining")
    ap.add_argument("--bias-cut", type=float, default=0.1,
                    help="m: a failing pair whose imagined mean clearance is this far below the autoencoder's "
                         "is an off-path failure")
    args = ap.parse_args()
    import pandas as pd

    from pipeline.detection import rarity_bins
    from pipeline.sim.dubins import rollout, sample_flips
    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8
    from pipeline.world_models.metrics import car_absent, read_frames

    R, model, frames, gt = detection_run(args)
    sim = run_sim(R)
    p = sim.params()
    size = model.spec.image_size
    n = min(args.pairs, frames.num_episodes)
    pf = gt["p_fail"].to_numpy()[:n]
    pairs = np.nonzero(pf <= args.max_p)[0]
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    S = args.samples
    t0 = time.perf_counter()

    def read(video: torch.Tensor) -> np.ndarray:  # (N, T, 3, S, S) in [0, 1] -> (N,) clearances
        N, T = video.shape[:2]
        st = read_frames(video.reshape(N * T, *video.shape[2:]), sim, only_within=ONLY_WITHIN)[:, :2]
        return clearance_of_reads(st.view(N, T, 2), car_absent(st, sim).view(N, T), p)

    rows = []
    for k, e in enumerate(pairs if args.from_parquet is None else []):
        a, L = int(frames.starts[e]), int(frames.lengths[e])
        acts = frames.action[a:a + L, 0].astype(np.float64)
        init = frames.state[a].astype(np.float64)
        states = rollout(np.repeat(init[None], args.mc, 0), np.repeat(acts[None], args.mc, 0),
                         sample_flips(rng, (args.mc, L), p.flip_prob), p)[:, 1:]
        sim_c = clearance_of_states(states, p)
        video = frames_u8(render(states[:S].reshape(-1, 3), p, size, goal=True)).view(S, L, 3, size, size)
        z = model.encode_frames(video.reshape(S * L, 3, size, size))
        ae_c = read(model.decode(z.view(S, L, *z.shape[1:])).reshape(S, L, 3, size, size))  # (one view)
        first = model.encode_frames(frames_u8(frames.images[a:a + 1]))[:, None].repeat(S, 1, 1, 1, 1)
        K = -(-L // model.window)
        noise = torch.randn(S, K, *model.noise_shape(), generator=gen)
        lat = model.imagine(first, torch.from_numpy(frames.action[a:a + L]).float()[None].repeat(S, 1, 1), noise)
        model_c = read(model.decode(lat).reshape(S, L, 3, size, size))
        # how well the model reads the heading of the pair's first frame, which the whole imagination starts from
        h_head = float(model.read_latent_state(first[:1])[0, 0, 2]) if hasattr(model, "read_latent_state") else None
        h_fit = float(read_frames(model.decode(first[:1]).reshape(1, 3, size, size), sim)[0, 2])
        rows.append({
            "episode_index": int(gt["episode_index"].to_numpy()[e]), "p_fail": float(pf[e]),
            **_mean_std("sim", sim_c), **_mean_std("ae", ae_c), **_mean_std("model", model_c),
            "model_enters": float((model_c < 0).mean()), "ae_enters": float((ae_c < 0).mean()),
            "sim_enters": float((sim_c < 0).mean()),
            "first_heading_error_state_head": None if h_head is None else _angle(h_head - init[2]),
            "first_heading_error_ae": _angle(h_fit - init[2]),
        })
        if (k + 1) % 100 == 0:
            print(f"{k + 1} / {len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    table = pd.DataFrame(rows) if args.from_parquet is None else pd.read_parquet(args.from_parquet)
    if "edge_distance" not in table:  # the recorded path's closest approach to the edge (rows of older runs too)
        at = {int(ep): i for i, ep in enumerate(gt["episode_index"].to_numpy())}
        span = [(int(frames.starts[at[int(ep)]]), int(frames.lengths[at[int(ep)]])) for ep in table["episode_index"]]
        table["edge_distance"] = [float(p.bound - np.abs(frames.state[a:a + L, :2]).max()) for a, L in span]
        table["steps"] = [L for _, L in span]

    def summary(t: pd.DataFrame, name: str) -> dict | None:
        t = t.dropna(subset=["sim_mean", "ae_mean", "model_mean"])
        if t.empty:
            return None
        bias = (t["model_mean"] - t["ae_mean"]).to_numpy()  # like for like: both read through the autoencoder
        sd = t.dropna(subset=["sim_std", "ae_std", "model_std"])
        ratio = (lambda a, b: float(sd[a].mean() / sd[b].mean()) if len(sd) and sd[b].mean() > 0 else None)
        return {"group": name, "pairs": len(t), "sim_mean": float(t["sim_mean"].mean()),
                "ae_mean": float(t["ae_mean"].mean()), "model_mean": float(t["model_mean"].mean()),
                "bias": float(bias.mean()), "bias_ci95": list(bootstrap_mean_ci(bias, seed=args.seed)),
                "bias_median": float(np.median(bias)),
                "ae_bias": float((t["ae_mean"] - t["sim_mean"]).mean()),
                "spread_ratio": ratio("model_std", "ae_std"), "ae_spread_ratio": ratio("ae_std", "sim_std"),
                "sim_std": float(sd["sim_std"].mean()) if len(sd) else None,
                "model_std": float(sd["model_std"].mean()) if len(sd) else None,
                "sim_enters": float(t["sim_enters"].mean()), "ae_enters": float(t["ae_enters"].mean()),
                "model_enters": float(t["model_enters"].mean())}

    def show(title: str, groups: list[dict]) -> None:
        print(title)
        print(f"{'':<18}{'pairs':>6}{'sim':>8}{'ae':>8}{'model':>8}{'bias (model - ae)':>25}{'ae-sim':>8}"
              f"{'spread':>8}{'ae/sim':>8}{'enters sim/ae/model':>22}")
        nan = float("nan")
        for g in groups:
            ci = g["bias_ci95"]
            print(f"{g['group']:<18}{g['pairs']:>6}{g['sim_mean']:>8.3f}{g['ae_mean']:>8.3f}{g['model_mean']:>8.3f}"
                  f"{g['bias']:>+9.3f} ({ci[0]:+.3f}, {ci[1]:+.3f}){g['ae_bias']:>+8.3f}"
                  f"{g['spread_ratio'] if g['spread_ratio'] is not None else nan:>8.2f}"
                  f"{g['ae_spread_ratio'] if g['ae_spread_ratio'] is not None else nan:>8.2f}"
                  f"{g['sim_enters']:>10.3f} / {g['ae_enters']:.3f} / {g['model_enters']:.3f}")

    b, labels = rarity_bins(table["p_fail"].to_numpy())
    by_p = [g for i, lab in enumerate(labels) if (g := summary(table[b == i], lab)) is not None]
    def binned(column: str, edges, prefix: str = "") -> list[dict]:
        c = table[column].to_numpy(dtype=float)
        return [g for lo, hi in itertools.pairwise(edges)
                if (g := summary(table[(c >= lo) & (c < hi)], f"{prefix}{lo:.2f}-{hi:.2f} m")) is not None]

    by_clearance = binned("sim_mean", CLEARANCE_BINS)
    by_edge = binned("edge_distance", EDGE_BINS, "edge ")
    print(f"{len(table)} pairs with p <= {args.max_p} of the first {n}; clearance to the disc's edge (m), "
          f"mean over each pair's outcomes; bias and spread ratio: the model against the simulator's rollouts "
          f"through the autoencoder")
    show("by true p", by_p)
    show("by the simulator's mean clearance", by_clearance)
    show("by the recorded path's closest approach to the arena's edge", by_edge)
    # the pairs the imagination fails with its whole path off (its mean clearance well below the
    # autoencoder's), against the others: how often the model misread the first frame's heading
    off = (table["model_enters"] > 0) & (table["model_mean"] - table["ae_mean"] < -args.bias_cut)
    first_frame = {}
    for name, sel in (("off_path_failures", off), ("others", ~off)):
        g = table[sel]
        first_frame[name] = {"pairs": int(sel.sum())} | {
            f"{k}_{stat}": (float(v.median()) if stat == "median" else float((v > 0.5).mean())) if len(v) else None
            for k in ("first_heading_error_state_head", "first_heading_error_ae")
            for v in [g[k].dropna()] for stat in ("median", "over_0.5_share")}
    # how much of each bin's imagined entering the off-path pairs make
    off_path = {lab: {"pairs": int(sel.sum()), "off_path_pairs": int((off & sel).sum()),
                      "model_enters": float(table.loc[sel, "model_enters"].mean()),
                      "model_enters_from_off_path": float(table.loc[off & sel, "model_enters"].sum() / sel.sum())}
                for i, lab in enumerate(labels) if (sel := pd.Series(b == i, index=table.index)).any()}
    print("imagined entering, and the part of it the off-path pairs make: " + "; ".join(
        f"{k}: {v['model_enters']:.4f}, {v['model_enters_from_off_path']:.4f} ({v['off_path_pairs']} of {v['pairs']} pairs)"
        for k, v in off_path.items()))
    print(f"first frame's heading misread (pairs the model fails with its mean clearance {args.bias_cut} m or more "
          "below the autoencoder's, against the others): " + "; ".join(
              f"{k}: {v['pairs']} pairs, state head median {v['first_heading_error_state_head_median']:.3f} rad, "
              f"over 0.5 rad {v['first_heading_error_state_head_over_0.5_share']:.3f}"
              for k, v in first_frame.items() if v["pairs"] and v["first_heading_error_state_head_median"] is not None))
    if args.parquet is not None:
        table.to_parquet(args.parquet, index=False)
        print(f"wrote {args.parquet}")
    write_json(args.json, {"run_dir": str(R), "pairs_scanned": int(n), "pairs": len(table),
                           "max_p": args.max_p, "samples": S, "mc": args.mc, "seed": args.seed,
                           "model_set": args.model_set, "by_p": by_p, "by_clearance": by_clearance, "by_edge": by_edge,
                           "bias_cut": args.bias_cut, "first_frame": first_frame, "off_path": off_path,
                           "seconds": time.perf_counter() - t0})


if __name__ == "__main__":
    main()
