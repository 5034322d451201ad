"""Diagnostic: where the embedded world model's error and spread come from.

    python bench/wm_sampling_diagnostic.py --run-dir R

On held-out ``wm_train`` windows of a trained run (default profile), reads the end-of-window
position with the latent state head (no pixels involved) and prints, in one run:

- error and spread (std over 4 noises) for 1, 2, 5, 10, 20, 50 Euler steps (1 = the one-step
  clean estimate at sigma_max, i.e. the denoiser's conditional mean), through the raw sampler
  and, for a model with the spread correction, the corrected one (the same noises);
- ``coverage_ratio`` (the stage's metric) of the raw sampler with 5, 10, 20 and 50 Euler steps,
  and of the corrected one with 5;
- the denoiser's MSE on the window's true target at sigma 80, 10, 2, 0.5, 0.1 (the target's
  variance beside it), and the copy-the-last-frame error.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", help="a world-model checkpoint file to diagnose instead of the run's")
    args = ap.parse_args()
    from pipeline.data.frames import load_frames
    from pipeline.world_models import load_world_model
    from pipeline.world_models.train_tiny import split_episodes

    R = Path(args.run_dir)
    if args.checkpoint:
        from pipeline.world_models.tiny import TinyLatentDiffusion

        m = TinyLatentDiffusion.from_checkpoint(torch.load(args.checkpoint, map_location="cpu", weights_only=False))
    else:
        m = load_world_model(R / "train_world_model")
    holdout = 0.05
    fr = load_frames(R / "simulate" / "wm_train", size=m.spec.image_size)
    _, held = split_episodes(fr.num_episodes, holdout, args.seed)
    H = m.window
    starts = np.array([int(fr.starts[e]) + q for e in held for q in range(0, int(fr.lengths[e]) - H - 1, H)])

    def u8(rows):
        return torch.from_numpy(fr.images[rows]).permute(0, 3, 1, 2).float() / 255

    A = torch.from_numpy(fr.action[starts[:, None] + np.arange(H)[None]]).float()
    truth = torch.from_numpy(fr.state[starts + H]).float()
    copy = (torch.from_numpy(fr.state[starts, :2]) - truth[:, :2]).norm(dim=-1).mean()
    print(f"{len(starts)} held-out windows of {H} steps; copy-the-last-frame error {copy:.3f} m")
    from pipeline.sim.dubins import DubinsParams, rollout, sample_flips

    p = DubinsParams()
    rng = np.random.default_rng(args.seed)
    ends = np.stack([rollout(fr.state[starts].astype(np.float64), fr.action[starts[:, None] + np.arange(H)[None], 0],
                             sample_flips(rng, (len(starts), H), p.flip_prob), p)[:, -1, :2] for _ in range(16)])
    print(f"simulator: spread of the end-of-window position over 16 flip draws {np.linalg.norm(ends.std(0), axis=-1).mean():.3f} m "
          f"(the same statistic as the model's spread below)")
    gen = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        Z0 = m.encode_frames(u8(starts))[:, None]
        ctx = m.context(Z0, A)
        smax = m.sigmas()[0].item()
        corrected = m.spread_correction
        for steps in (1, 2, 5, 10, 20, 50):
            for on in sorted({False, corrected}):
                m.spread_correction = on
                outs = []
                g = torch.Generator().manual_seed(args.seed + steps)  # the same noises raw and corrected
                for _ in range(4):
                    n = torch.randn(len(starts), *m.noise_shape(), generator=g)
                    if steps == 1:
                        x = m.denoise(m.initial_x(n), torch.full((len(starts),), smax), ctx)
                    else:
                        x = m.sample_x0(n, ctx, steps)
                    outs.append(m.read_latent_state(m.to_latents(x, ctx)[:, -1:])[:, 0])
                P = torch.stack(outs)
                err = (P[..., :2] - truth[None, :, :2]).norm(dim=-1).mean()
                spread = P[..., :2].std(0).norm(dim=-1).mean()
                dth = torch.atan2((P[..., 2] - P[..., 2].mean(0)).sin(), (P[..., 2] - P[..., 2].mean(0)).cos())
                label = f"corrected (gain {m.spread_gain(steps):.2f})" if on else "raw"
                print(f"Euler steps {steps:>2} {label:>22}: end-of-window error {err:.3f} m, spread over noises "
                      f"{spread:.3f} m, heading spread {dth.std(0).mean():.3f} rad")
        m.spread_correction = corrected

        class _Sim:  # the simulator's parameters, as the metrics take them
            def params(self):
                return p

        from pipeline.world_models import metrics as M

        line, own_steps = [], m.spec.sampling_steps
        for steps, on in [(5, True), (5, False), (10, False), (20, False), (50, False)]:
            if on and not corrected:
                continue
            m.spread_correction, m.spec.sampling_steps = on, steps
            cov = M.coverage(m, fr, held, _Sim(), args.seed)
            line.append(f"{steps} steps{' corrected' if on else ''} {cov['coverage_ratio']:.2f}")
        m.spread_correction, m.spec.sampling_steps = corrected, own_steps
        print("coverage_ratio (heading spread from imagined frames / the flips', the metric of "
              "train_world_model) by Euler steps: " + ", ".join(line))
        fut = (starts[:, None] + np.arange(1, H + 1)[None]).reshape(-1)
        x0 = m.to_x(m.encode_frames(u8(fut)).view(len(starts), H, *m.latent_frame_shape), ctx)
        for sg in (80.0, 10.0, 2.0, 0.5, 0.1):
            D = m.denoise(x0 + sg * torch.randn(x0.shape, generator=gen), torch.full((len(starts),), sg), ctx)
            print(f"sigma {sg:>5}: denoiser MSE {((D - x0) ** 2).mean():.3f} (target variance {x0.var():.3f})")


if __name__ == "__main__":
    main()
