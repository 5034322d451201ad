"""Diagnostic: how the imagination's mean and spread follow the truth's, window after window.

    python bench/spread_growth.py --run-dir R [--starts 64] [--samples 64] [--windows 8]
        [--true-samples 256] [--probe-steps 6000] [--json OUT.json]

Item 3's false failures are long pairs whose imagined path ends up nearer the disc than the
truth's ("Which pairs the imagination fails" in docs/results.md). That can be a mean path that
drifts, or a spread that grows faster than the truth's over the windows (each window reads its
heading back from its own last frame, and any error of that reading is added again). This bench
tells the two apart on ``--starts`` frames of the held-out ``wm_train`` episodes (drawn with the
run's seed) from which the recorded path stays at least 0.2 m inside the arena for ``--windows``
windows; each is imagined from that one frame, as a detection pair's first frame:

- the model: ``--samples`` imaginations of the recorded actions from the recorded first frame;
  at the end of each window the heading is read from the latent frame by the metrics' latent
  probe (:func:`pipeline.world_models.metrics.heading_probe`, fitted here on the training split)
  and the position from the decoded frame by the renderer fit (frames where it finds no car are
  left out of the position figures and counted);
- the truth: ``--true-samples`` simulator rollouts of the same actions from the recorded state,
  fresh flips, exact.

Per window k it writes, pooled over the starts (RMS of the per-start stds, as the metrics):
``heading_ratio`` and ``position_ratio`` (model std / true std, with 95% intervals over starts),
``heading_offset`` (the circular mean's distance from the truth's, rad) and ``position_offset``
(the mean position's distance from the truth's, m, and ``position_offset_z`` in units of the
true position std), each beside its floor (``*_offset_floor``: the offset of ``--samples`` more
true rollouts, what that many samples give by chance). A spread ratio that climbs with k is error the windows add; an offset that
climbs at a steady ratio is the mean path's drift. ``heading_offset_corr_first_read``: the
correlation over starts of the signed heading offset with the state head's signed misreading of
the start frame's heading (the first window reads its heading from that one frame).

``--oracle-first-state`` (a diagnostic, not a sampler setting): the first window is conditioned
on the recorded state instead of the state head's reading of the frame, as a model whose
observation holds the proprioceptive state (the paper's ``o = [I, q]``) would be; the windows
after it read their own frames as before.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from common import trained_run, write_json


def _ratio_ci(model: np.ndarray, true: np.ndarray, seed: int, squared: bool) -> tuple:
    """Pooled ratio and its 95% pair-bootstrap interval: RMS of per-start stds (``squared``:
    the inputs are variances) or the mean of per-start stds."""
    from pipeline.world_models import metrics as M

    def r(a: float, b: float):
        if b <= 0:
            return None
        return math.sqrt(a / b) if squared else a / b

    if len(model) == 0:  # no start has a drawn car in this window
        return None, None, None
    return (r(float(model.mean()), float(true.mean())),
            *M.pair_bootstrap_interval(model, true, seed, r))


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--starts", type=int, default=64)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--windows", type=int, default=8)
    ap.add_argument("--true-samples", type=int, default=256)
    ap.add_argument("--probe-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=None, help="default: the run's seed")
    ap.add_argument("--oracle-first-state", action="store_true",
                    help="a diagnostic: the first window is conditioned on the recorded state instead of the "
                         "state head's reading of the first frame (a tiny_latent_diffusion model)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    for k in ("starts", "samples", "windows", "true_samples", "probe_steps"):
        if getattr(args, k) < (2 if k in ("samples", "true_samples") else 1):
            raise SystemExit(f"--{k.replace('_', '-')} must be at least {2 if k in ('samples', 'true_samples') else 1}")
    from pipeline.sim.dubins import rollout, sample_flips
    from pipeline.world_models import metrics as M

    run = trained_run(args.run_dir, args.seed)
    R, seed, m, sim, fr, held = run.R, run.seed, run.model, run.sim, run.frames, run.held
    p = sim.params()
    H, K = m.window, args.windows
    T = K * H
    cand = []
    for e in held:
        a, L = int(fr.starts[e]), int(fr.lengths[e])
        cand += [r for r in range(a, a + L - T) if (np.abs(fr.state[r:r + T + 1, :2]) < sim.bound - 0.2).all()]
    pick = np.random.default_rng([seed, 0x7367]).choice(len(cand), size=min(args.starts, len(cand)), replace=False)
    starts = np.sort(np.array(cand, dtype=np.int64)[pick]) if cand else np.zeros(0, np.int64)
    n = len(starts)
    if n == 0:
        raise SystemExit(f"{R}: no held-out episode stays 0.2 m inside the arena for {T} steps; try fewer --windows")
    probe, probe_stats = M.heading_probe(m, fr, held, sim, seed, args.probe_steps)

    S = args.samples
    # the state head's reading of each start's frame, against the recorded heading (signed)
    read0 = m.read_latent_state(M._encode_rows(m, fr, starts)[:, None])[:, 0]
    first_err = M._wrap(read0[:, 2] - torch.from_numpy(fr.state[starts, 2]).float())
    if args.oracle_first_state:
        truth0 = torch.from_numpy(fr.state[starts]).float().repeat_interleave(S, 0)
        oracle = torch.stack([truth0[:, 0] / m.spec.bound, truth0[:, 1] / m.spec.bound,
                              truth0[:, 2].cos(), truth0[:, 2].sin()], dim=1)
        plain = m._conditioning

        def conditioning(history):  # the first window (one frame of history): the recorded state
            cond, state = plain(history)
            if history.shape[1] == 1 and len(history) == len(oracle):
                state = oracle.repeat(1, state.shape[1] // 4)
            return cond, state

        m._conditioning = conditioning
    gen = torch.Generator().manual_seed(seed)
    Z0 = M._encode_rows(m, fr, starts)
    A = torch.from_numpy(fr.action[starts[:, None] + np.arange(T)[None]])
    lat = M._imagine_rows(m, Z0.repeat_interleave(S, 0), A.repeat_interleave(S, 0), gen)  # (n S, T, C, h, w)
    ends = [k * H - 1 for k in range(1, K + 1)]  # latent index of each window's last frame (step k H)
    head = torch.stack([M.probe_headings(probe, lat[:, t]) for t in ends], 1).view(n, S, K)
    pos = M._read_frames_state(m, lat[:, ends], sim)[..., :2].view(n, S, K, 2)
    absent = M.car_absent(pos.reshape(-1, 2), sim).view(n, S, K)

    TS = args.true_samples
    rng = np.random.default_rng([seed, 0x7368])
    init = np.repeat(fr.state[starts].astype(np.float64), TS, 0)
    acts = np.repeat(A[..., 0].numpy().astype(np.float64), TS, 0)
    true = torch.from_numpy(rollout(init, acts, sample_flips(rng, acts.shape, p.flip_prob), p)).float()
    true = true.view(n, TS, T + 1, 3)[:, :, [k * H for k in range(1, K + 1)]]  # state k H: after window k
    # the offsets' floor: S more true rollouts (fresh flips), as far from the truth's mean as S samples fall by chance
    i2, a2 = np.repeat(fr.state[starts].astype(np.float64), S, 0), np.repeat(A[..., 0].numpy().astype(np.float64), S, 0)
    floor = torch.from_numpy(rollout(i2, a2, sample_flips(rng, a2.shape, p.flip_prob), p)).float()
    floor = floor.view(n, S, T + 1, 3)[:, :, [k * H for k in range(1, K + 1)]]

    rows = []
    for k in range(K):
        mh, mv = M.circular_spread(head[..., k])
        th, tv = M.circular_spread(true[:, :, k, 2])
        keep = ~absent[..., k]
        ok = keep.sum(1) >= 2  # starts with two or more drawn cars in this window
        mp = torch.stack([pos[i, keep[i], k].mean(0) if ok[i] else torch.zeros(2) for i in range(n)])
        ms = torch.stack([pos[i, keep[i], k].std(0).norm() if ok[i] else torch.zeros(()) for i in range(n)])
        tp, tsd = true[:, :, k, :2].mean(1), true[:, :, k, :2].std(1).norm(dim=-1)
        h_ratio, h_lo, h_hi = _ratio_ci(mv.numpy(), tv.numpy(), seed, squared=True)
        p_ratio, p_lo, p_hi = _ratio_ci(ms[ok].numpy(), tsd[ok].numpy(), seed, squared=False)
        off = (mp - tp).norm(dim=-1)[ok]
        signed = M._wrap(mh - th)
        fh, _ = M.circular_spread(floor[:, :, k, 2])
        f_off = (floor[:, :, k, :2].mean(1) - tp).norm(dim=-1)
        corr = float(np.corrcoef(signed.numpy(), first_err.numpy())[0, 1]) if float(first_err.std()) > 0 else None
        rows.append({"window": k + 1, "step": (k + 1) * H,
                     "heading_std_true": math.sqrt(float(tv.mean())), "heading_std_model": math.sqrt(float(mv.mean())),
                     "heading_ratio": h_ratio, "heading_ratio_low": h_lo, "heading_ratio_high": h_hi,
                     "heading_offset": float(signed.abs().mean()),
                     "heading_offset_corr_first_read": corr,
                     "heading_offset_floor": float(M._wrap(fh - th).abs().mean()),
                     "position_offset_floor": float(f_off.mean()),
                     "position_std_true": float(tsd[ok].mean() if ok.any() else tsd.mean()),
                     "position_std_model": float(ms[ok].mean()) if ok.any() else None,
                     "position_ratio": p_ratio, "position_ratio_low": p_lo, "position_ratio_high": p_hi,
                     "position_offset": float(off.mean()) if ok.any() else None,
                     "position_offset_median": float(off.median()) if ok.any() else None,
                     "position_offset_z": float((off / tsd[ok].clamp_min(1e-6)).median()) if ok.any() else None,
                     "car_absent_share": float(absent[..., k].float().mean()), "starts_read": int(ok.sum())})
    out = {"run_dir": str(R), "seed": seed, "starts": n, "candidate_starts": len(cand), "samples": S, "true_samples": TS, "windows": K,
           "window": H, "oracle_first_state": bool(args.oracle_first_state), **probe_stats,
           "first_frame_heading_error_mean_abs": float(first_err.abs().mean()), "per_window": rows}
    print(f"{n} held-out starts (of {len(cand)}) staying 0.2 m inside for {T} steps, {S} imaginations, {TS} true rollouts each "
          f"(probe: held-out heading error median {probe_stats.get('latent_heading_error_median', float('nan')):.3f} rad; "
          f"the state head misreads the start's heading by {out['first_frame_heading_error_mean_abs']:.3f} rad on average"
          f"{'; the first window conditioned on the recorded state' if args.oracle_first_state else ''})")
    print(f"{'window':>6}{'head std true':>14}{'ratio':>7}{'(95%)':>12}{'offset':>8}"
          f"{'floor':>7}{'corr':>6}{'pos std true':>13}{'ratio':>7}{'(95%)':>12}{'offset m':>9}{'floor':>8}{'z (med)':>8}"
          f"{'absent':>8}")
    def nan(v):
        return float("nan") if v is None else v

    for r in rows:
        def ci(lo, hi):
            return "n/a" if lo is None else f"{lo:.2f}-{hi:.2f}"
        print(f"{r['window']:>6}{r['heading_std_true']:>14.3f}{r['heading_ratio']:>7.2f}"
              f"{ci(r['heading_ratio_low'], r['heading_ratio_high']):>12}{r['heading_offset']:>8.3f}{r['heading_offset_floor']:>7.3f}"
              f"{nan(r['heading_offset_corr_first_read']):>6.2f}"
              f"{r['position_std_true']:>13.4f}{nan(r['position_ratio']):>7.2f}"
              f"{ci(r['position_ratio_low'], r['position_ratio_high']):>12}{nan(r['position_offset']):>9.4f}"
              f"{r['position_offset_floor']:>8.4f}{nan(r['position_offset_z']):>8.2f}{r['car_absent_share']:>8.3f}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
