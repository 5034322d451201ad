"""Diagnostic: how much of the world model's measured spread is the instrument's.

    python bench/spread_instrument.py --run-dir R [--json OUT.json]

``coverage_ratio`` and ``position_spread_ratio`` (``train_world_model/metrics.json``) compare
the spread of the model's end-of-window states over noises, read from its *decoded* frames,
with the true spread under the flips, computed exactly from the states. The readout of a
decoded frame has its own error (the autoencoder draws the 0.08 m nose least well:
``ae_heading_error_median`` about 0.1 rad against a true heading spread of about 0.1 rad), and
that error varies from one end state to the next, so it adds spread that the dynamics do not
have.

This bench measures the same pairs (the metric's own selection: held-out ``wm_train`` windows
whose every action turns at least 0.6 of the maximum rate, ``--pairs``, the metric's seed) four
ways, as the standard deviation of the end-of-window heading and position:

- ``true``: the simulator's end states under fresh flips (``--true-samples`` per pair), exact;
- ``true_rendered``: those end states rendered as the dataset renders them and read back by
  the same instrument (the renderer fit) without the autoencoder: the instrument alone;
- ``true_through_ae``: the same frames encoded and decoded by the world model's autoencoder,
  then read: the truth through the instrument the model's frames go through;
- ``model``: the model's end frames over ``--samples`` noises, decoded and read (the metric).

It also measures the floor of ``window_position_error`` (the metric's windows; the true dynamics
under one fresh flip draw, against the recorded end): exact (``flips_only_error``, as the metric
has it) and through the autoencoder and reader (what a perfect dynamics model would score).

``model / true`` is the metric as written (up to the sample counts); ``model / true_through_ae``
compares like with like, both through the decoder and reader. If the second ratio is near 1
while the first is far from it, the instrument, not the dynamics, makes the gap.

``--json`` writes the four spreads, the model's ratio to each of the three true ones, the
autoencoder's error on the true ends, the window error's floor, per-pair spreads and the counts.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from common import trained_run, write_json


def _spreads(states: torch.Tensor) -> dict:
    """``states (n, S, 3)`` -> per-pair heading variance and position std (the metric's forms)."""
    from pipeline.world_models.metrics import circular_spread

    return {"heading_var": circular_spread(states[..., 2])[1], "pos_std": states[..., :2].std(dim=1).norm(dim=-1)}


def _read_through_ae(model, frames: torch.Tensor, sim) -> torch.Tensor:
    """Frames ``(N, 3, S, S)`` -> states ``(N, 3)`` read after the world model's encoder and decoder."""
    from pipeline.world_models import metrics as M

    z = torch.cat([model.encode_frames(frames[a:a + 2048]) for a in range(0, len(frames), 2048)])
    return M._read_frames_state(model, z[:, None], sim)[:, 0]


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--pairs", type=int, default=None, help="default: the run's world_model.eval.coverage_pairs")
    ap.add_argument("--samples", type=int, default=None, help="model noises per pair (default: the metric's)")
    ap.add_argument("--true-samples", type=int, default=256)
    ap.add_argument("--seed", type=int, default=None, help="default: the run's seed (the metric's pairs)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from pipeline.sim.dubins import rollout, sample_flips
    from pipeline.world_models import metrics as M

    run = trained_run(args.run_dir, args.seed)
    R, wm, seed, m, sim, fr, held = run.R, run.wm, run.seed, run.model, run.sim, run.frames, run.held
    pairs = args.pairs or wm["eval"]["coverage_pairs"]
    samples = args.samples or wm["eval"]["coverage_samples"]
    p = sim.params()
    H = m.window
    # the metric's selection (pipeline.world_models.metrics.coverage), to the draw
    rng = np.random.default_rng(seed)
    rows = M.coverage_rows(fr, held, H, p.max_omega, pairs, rng)
    n = len(rows)
    gen = torch.Generator().manual_seed(seed)
    Z0 = M._encode_rows(m, fr, rows)
    A = torch.from_numpy(fr.action[rows[:, None] + np.arange(H)[None]])
    lat = M._imagine_rows(m, Z0.repeat_interleave(samples, 0), A.repeat_interleave(samples, 0), gen)
    model_st = M._read_frames_state(m, lat[:, -1:], sim)[:, 0].view(n, samples, 3)

    T = args.true_samples
    init = np.repeat(fr.state[rows].astype(np.float64), T, 0)
    acts = np.repeat(A[..., 0].numpy().astype(np.float64), T, 0)
    end = rollout(init, acts, sample_flips(rng, acts.shape, p.flip_prob), p)[:, -1]  # (n T, 3)
    true_st = torch.from_numpy(end).float().view(n, T, 3)
    frames = M.render_states(end, sim, m.spec.image_size)
    rendered_st = M.read_frames(frames, sim).view(n, T, 3)
    ae_st = _read_through_ae(m, frames, sim).view(n, T, 3)

    # the window error's floor: `window_position_error`'s windows (every H-step window of the
    # held-out episodes, the first 2,000), the true dynamics from the recorded state under one
    # fresh flip draw, rendered, through the autoencoder, read: what a perfect dynamics model scores
    starts = M.tiled_window_starts(fr, held, H)
    wa = fr.action[starts[:, None] + np.arange(H)[None], 0].astype(np.float64)
    wend = rollout(fr.state[starts].astype(np.float64), wa, sample_flips(rng, wa.shape, p.flip_prob), p)[:, -1]
    w_ae = _read_through_ae(m, M.render_states(wend, sim, m.spec.image_size), sim)[:, :2].numpy()
    rec = fr.state[starts + H, :2]
    floor = {"windows": int(len(starts)),
             "flips_only_error": float(np.linalg.norm(wend[:, :2] - rec, axis=-1).mean()),
             "flips_through_ae_error": float(np.linalg.norm(w_ae - rec, axis=-1).mean()),
             "ae_error_on_those_ends": float(np.linalg.norm(w_ae - wend[:, :2], axis=-1).mean())}

    src = {"true": true_st, "true_rendered": rendered_st, "true_through_ae": ae_st, "model": model_st}
    sp = {k: _spreads(v) for k, v in src.items()}
    out: dict = {"run_dir": str(R), "pairs": n, "samples_model": samples, "samples_true": T, "seed": seed}
    for k, v in sp.items():
        out[f"heading_std_{k}"] = math.sqrt(float(v["heading_var"].mean()))
        out[f"position_std_{k}"] = float(v["pos_std"].mean())
    for ref in ("true", "true_rendered", "true_through_ae"):
        # None where the reference spread is ~0 (one-frame windows: a flip turns the heading only)
        out[f"coverage_ratio_vs_{ref}"] = M.spread_ratio(out["heading_std_model"], out[f"heading_std_{ref}"])
        out[f"position_spread_ratio_vs_{ref}"] = M.spread_ratio(out["position_std_model"], out[f"position_std_{ref}"])
    # the instrument's error on the true end states (what the spread it adds comes from)
    out["ae_heading_error_median"] = float(M._wrap(ae_st[..., 2] - true_st[..., 2]).abs().median())
    out["ae_position_error_mean"] = float((ae_st[..., :2] - true_st[..., :2]).norm(dim=-1).mean())
    out["window_error_floor"] = floor
    out["per_pair"] = [{"row": int(r), **{f"heading_std_{k}": float(v["heading_var"][i].sqrt()) for k, v in sp.items()},
                        **{f"position_std_{k}": float(v["pos_std"][i]) for k, v in sp.items()}}
                       for i, r in enumerate(rows)]
    print(f"{n} coverage pairs (held-out wm_train windows, every action turning), {samples} model noises, "
          f"{T} true flip draws each")
    print(f"{'source':<18}{'heading std (rad)':>20}{'position std (m)':>20}")
    for k in src:
        print(f"{k:<18}{out[f'heading_std_{k}']:>20.4f}{out[f'position_std_{k}']:>20.4f}")
    for ref in ("true", "true_rendered", "true_through_ae"):
        print(f"model / {ref:<16} heading {_fmt(out[f'coverage_ratio_vs_{ref}'])}  "
              f"position {_fmt(out[f'position_spread_ratio_vs_{ref}'])}")
    print(f"autoencoder on the true end states: heading error median {out['ae_heading_error_median']:.3f} rad, "
          f"position error mean {out['ae_position_error_mean']:.4f} m")
    print(f"window_position_error's floor on its {floor['windows']} windows: the true dynamics under fresh flips "
          f"{floor['flips_only_error']:.4f} m, the same ends through the autoencoder {floor['flips_through_ae_error']:.4f} m "
          f"(the autoencoder's own error on them {floor['ae_error_on_those_ends']:.4f} m)")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
