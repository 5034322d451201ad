"""Diagnostic: can the heading be read from the world model's latent finer than from its pixels?

    python bench/latent_heading.py --run-dir R [--pairs 256] [--samples 64] [--probe-steps 6000]
        [--json OUT.json]

``coverage_ratio`` (item 5 of the faithful-imagination issue) reads the end-of-window heading
from the model's *decoded* frames with the simulator's renderer fit. At 32x32 the decoder draws
the 0.08 m nose under a pixel, so that reading errs by about 0.1 rad (median) with a heavy tail,
against a true window spread of about 0.09 rad: the ratio measures the decoder more than the
dynamics ("What the spread ratios measure" in docs/results.md). This bench tries instruments that
read the heading from the latent frame instead, which the encoder computes from the sharp frame:

- ``state_head``: the world model's own state head (``read_latent_state``), trained with the
  autoencoder on ``[px, py, cos, sin]``;
- ``probe``: a fresh MLP from the normalised latent frame to ``(cos, sin)``, fitted here on the
  encoder's latents of the training split's frames (``--probe-steps``, its own seeded generator);
- ``pixels``: the metric's instrument, the renderer fit on the decoded frame (for reference).

Each is measured three ways:

1. its heading error on held-out ``wm_train`` frames whose car is at least 0.2 m inside the
   arena (the autoencoder metric's frames): median, mean, RMS, the share over 0.5 rad;
2. on the coverage metric's windows (held-out windows whose every action turns, its seed and
   selection, ``--pairs``): the true end states under ``--true-samples`` fresh flips, rendered as
   the dataset renders them, encoded (and for ``pixels`` decoded) and read: the pooled heading
   std (RMS of the per-pair std, the metric's form) against the exact one. An instrument that
   reads the truth's spread within a few percent measures spreads, not itself;
3. the model's end-of-window latents over ``--samples`` noises on those windows (the metric's
   draw), read: the pooled ratio to the exact true spread, its 95% interval over pairs and the
   median pair.

``--json`` writes every figure, the per-pair heading stds and the counts.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from common import trained_run, write_json


def error_summary(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    from pipeline.world_models import metrics as M

    e = M._wrap(pred - truth).abs()
    return {"median": float(e.median()), "mean": float(e.mean()), "rms": float(e.pow(2).mean().sqrt()),
            "p99": float(e.quantile(0.99)), "over_0.5_share": float((e > 0.5).float().mean()), "frames": len(e)}


def _pooled(var_model: float, var_true: float) -> float | None:
    """RMS std ratio; None against a reference with no spread (a reader that finds no car reads one constant)."""
    return math.sqrt(var_model / var_true) if var_true > 0 else None


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--pairs", type=int, default=None, help="default: the run's world_model.eval.coverage_pairs")
    ap.add_argument("--samples", type=int, default=None, help="model noises per pair (default: the metric's)")
    ap.add_argument("--true-samples", type=int, default=256)
    ap.add_argument("--probe-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=None, help="default: the run's seed (the metric's pairs)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.probe_steps < 1:
        raise SystemExit("--probe-steps must be >= 1")
    from pipeline.sim.dubins import rollout, sample_flips
    from pipeline.world_models import metrics as M

    run = trained_run(args.run_dir, args.seed)
    R, wm, seed, m, sim, fr, train, held = run.R, run.wm, run.seed, run.model, run.sim, run.frames, run.train, run.held
    pairs = args.pairs or wm["eval"]["coverage_pairs"]
    samples = args.samples or wm["eval"]["coverage_samples"]
    p = sim.params()

    def rows_of(episodes):
        return np.concatenate([np.arange(fr.starts[e], fr.starts[e] + fr.lengths[e]) for e in episodes])

    # 1. the metric's probe (fitted on every training-split frame); errors on held-out frames well inside
    probe, _ = M.heading_probe(m, fr, held, sim, seed, args.probe_steps)
    tr = rows_of(train)
    ho = rows_of(held)
    ho = ho[(np.abs(fr.state[ho, :2]) < sim.bound - 0.2).all(1)]
    zh = M._encode_rows(m, fr, ho)
    th = torch.from_numpy(fr.state[ho, 2]).float()

    def read(name: str, z: torch.Tensor) -> torch.Tensor:
        """Headings of normalised latent frames ``(N, C, h, w)`` by instrument ``name``."""
        out = []
        for a in range(0, len(z), 4096):
            c = z[a:a + 4096]
            if name == "probe":
                out.append(M.probe_headings(probe, c))
            elif name == "state_head":
                out.append(m.read_latent_state(c[:, None])[:, 0, 2])
            else:
                out.append(M._read_frames_state(m, c[:, None], sim)[:, 0, 2])
        return torch.cat(out)

    names = ("probe", "state_head", "pixels")
    out: dict = {"run_dir": str(R), "seed": seed, "probe_steps": args.probe_steps, "probe_train_frames": len(tr)}
    out["heldout_error"] = {k: error_summary(read(k, zh), th) for k in names}

    # 2. and 3. the coverage metric's windows, its draws in its order
    H = m.window
    rng = np.random.default_rng(seed)
    rows = M.coverage_rows(fr, held, H, p.max_omega, pairs, rng)
    n = len(rows)
    if n == 0:
        raise SystemExit(f"{R}: no held-out window turns at every step; nothing to measure")
    gen = torch.Generator().manual_seed(seed)
    Z0 = M._encode_rows(m, fr, rows)
    A = torch.from_numpy(fr.action[rows[:, None] + np.arange(H)[None]])
    lat = M._imagine_rows(m, Z0.repeat_interleave(samples, 0), A.repeat_interleave(samples, 0), gen)[:, -1]
    true_var = ((2 * p.dt * A[..., 0]) ** 2).sum(1) * p.flip_prob * (1 - p.flip_prob)  # exact, the metric's
    T = args.true_samples
    init = np.repeat(fr.state[rows].astype(np.float64), T, 0)
    acts = np.repeat(A[..., 0].numpy().astype(np.float64), T, 0)
    end = rollout(init, acts, sample_flips(rng, acts.shape, p.flip_prob), p)[:, -1]
    zt = torch.cat([m.encode_frames(f) for f in M.render_states(end, sim, m.spec.image_size).split(2048)])
    exact = math.sqrt(float(true_var.mean()))
    out.update(pairs=n, samples_model=samples, samples_true=T, heading_std_true_exact=exact)
    per_pair: dict = {"row": rows.tolist(), "true_exact": true_var.sqrt().tolist()}
    for k in names:
        tv = M.circular_spread(read(k, zt).view(n, T))[1]
        mv = M.circular_spread(read(k, lat).view(n, samples))[1]
        lo, hi = M.pair_bootstrap_interval(mv.numpy(), true_var.numpy(), seed, _pooled)
        out[k] = {"truth_read_std": math.sqrt(float(tv.mean())),
                  "truth_read_over_exact": _pooled(float(tv.mean()), float(true_var.mean())),
                  "model_std": math.sqrt(float(mv.mean())),
                  "coverage_ratio": _pooled(float(mv.mean()), float(true_var.mean())),
                  "coverage_ratio_low": lo, "coverage_ratio_high": hi,
                  "coverage_ratio_median_pair": float((mv.sqrt() / true_var.sqrt()).median()),
                  "model_over_truth_read": _pooled(float(mv.mean()), float(tv.mean()))}
        per_pair[f"truth_{k}"] = tv.sqrt().tolist()
        per_pair[f"model_{k}"] = mv.sqrt().tolist()
    out["per_pair"] = per_pair

    print(f"{len(tr)} training frames for the probe ({args.probe_steps} steps); {len(ho)} held-out frames")
    print(f"{'instrument':<12}{'median':>8}{'mean':>8}{'rms':>8}{'>0.5':>8}   heading error on held-out frames (rad)")
    for k in names:
        e = out["heldout_error"][k]
        print(f"{k:<12}{e['median']:>8.3f}{e['mean']:>8.3f}{e['rms']:>8.3f}{e['over_0.5_share']:>8.3f}")
    print(f"{n} coverage windows x {samples} noises ({T} true flips each); exact true heading std {exact:.4f} rad")
    print(f"{'instrument':<12}{'truth read / exact':>20}{'model / exact':>16}{'95% interval':>16}{'median pair':>13}")
    for k in names:
        r = out[k]
        ci = "n/a" if r["coverage_ratio_low"] is None else f"{r['coverage_ratio_low']:.2f}-{r['coverage_ratio_high']:.2f}"
        print(f"{k:<12}{r['truth_read_over_exact']:>20.3f}{r['coverage_ratio']:>16.3f}{ci:>16}"
              f"{r['coverage_ratio_median_pair']:>13.3f}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
