"""The autoencoder link alone, over training seeds: does the VAE phase converge for every seed?

    python bench/ae_seeds.py --run-dir R [--seeds 0 1 2 3] [--vae-steps 3000 6000] [--set KEY=VALUE ...]
        [--json OUT.json]

For each training seed (``world_model.train.seed``) and each ``vae_steps``, trains only the world
model's first phase (the VAE and its state head, ``TinyTrainer._train_vae``, as the stage does: the
same spec, initial weights and batches) on ``R/simulate/wm_train``, and measures it as the stage's
metrics do (``ae_*`` of :func:`pipeline.world_models.metrics.autoencoder_errors`: held-out
frames through encode-decode, read by the fitted renderer, on the run seed's held-out episodes),
beside the phase's last logged losses. At the stage's ``vae_steps`` a seed's figures equal that
seed's ``train_world_model/metrics.json``. The config is ``profile=default`` with ``--set``
overrides (hydra syntax, e.g. ``world_model.train.lr=2e-3``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from common import write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True, type=Path)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    ap.add_argument("--vae-steps", nargs="+", type=int, default=None,
                    help="VAE phase lengths to train (default: the config's)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="hydra overrides of profile=default")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import torch

    from pipeline.compose import compose
    from pipeline.data.frames import load_frames
    from pipeline.world_models import metrics as M
    from pipeline.world_models.tiny import TinyLatentDiffusion
    from pipeline.world_models.train_tiny import TinyTrainer, training_data

    wm_train = args.run_dir / "simulate" / "wm_train"
    if not wm_train.is_dir():
        raise SystemExit(f"{wm_train} not found: run stage=simulate in {args.run_dir} first")
    cfg = compose(["log.wandb=disabled", *args.set])
    wm = cfg.world_model
    if wm.name != "tiny_latent_diffusion":
        raise SystemExit(f"world_model={wm.name}: this bench trains the embedded world model's autoencoder")
    frames = load_frames(wm_train, size=wm.image_size)
    _, held_eps, data, spec = training_data(cfg, frames)  # (as the stage has them)
    metric_frames = M.inside_frames(frames, cfg.sim.bound)
    rows = []
    for steps in args.vae_steps or [wm.train.vae_steps]:
        for seed in args.seeds:
            t0 = time.perf_counter()
            s = replace(wm.train, vae_steps=steps, seed=None if seed == cfg.seed else seed)
            torch.manual_seed(seed)
            model = TinyLatentDiffusion(spec)
            log: dict = {}
            with tempfile.TemporaryDirectory() as tmp:  # (the phase's checkpoints)
                tr = TinyTrainer(model, data, s, seed, Path(tmp), progress=False, on_log=lambda m, step, log=log: log.update(m))
                tr._train_vae()
            model.eval()
            got = M.autoencoder_errors(model, metric_frames, held_eps, cfg.sim, cfg.seed)
            row = {"seed": seed, "vae_steps": steps, **got, **{k: float(v) for k, v in log.items()},
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(f"vae_steps {steps:6d} seed {seed:3d}: ae_position_error {got['ae_position_error']:.4f} m "
                  f"(p99 {got['ae_position_error_p99']:.4f}), heading mean {got['ae_heading_error_mean']:.3f} rad, "
                  f"last recon_mse {log.get('vae/recon_mse', float('nan')):.5f} state_mse "
                  f"{log.get('vae/state_mse', float('nan')):.4f} ({row['seconds']:.0f} s)", flush=True)
    write_json(args.json, {"run_dir": str(args.run_dir), "set": args.set, "seed": cfg.seed, "rows": rows})


if __name__ == "__main__":
    main()
