"""Benchmark: value + gradient of the plausibility regulariser at real-scale noise sizes.

    python bench/regularizers.py [--repeats 3] [--device cpu|cuda] [--run-dir R]

Times C_pla (norm + isotropy + spectral, one noise) value and gradient at Ctrl-World size
(noise (5, 4, 72, 40), D = 57,600, k 240, 1,000 permutations) and Vista size (noise
(25, 4, 72, 128), D = 921,600, k 192, 1,000 permutations), with the paper's weights, and
prints each as a ratio to one decode + critic pass of the embedded models (one
imagination of 100 frames decoded and scored, forward and backward, batch 1). With
``--run-dir`` the trained embedded models of that run are used, else freshly built ones
of the default sizes (the cost does not depend on the weights). All timings in one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def timed(fn, repeats: int, device) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    dev = torch.device(args.device)

    from pipeline.critics.safety_margin import MarginSpec, SafetyMarginCritic
    from pipeline.steering.regularizers import Plausibility
    from pipeline.world_models.tiny import TinyLatentDiffusion, TinySpec

    if args.run_dir:
        from pipeline.critics import load_critic
        from pipeline.world_models import load_world_model

        model = load_world_model(f"{args.run_dir}/train_world_model").to(dev)
        critic = load_critic(f"{args.run_dir}/train_critic").to(dev)
    else:
        model = TinyLatentDiffusion(TinySpec(mean_head=False, spread_correction=False)).to(dev).eval()
        critic = SafetyMarginCritic(MarginSpec()).to(dev).eval()
    lat = torch.randn(1, args.frames, *model.latent_frame_shape, device=dev)

    def decode_critic():
        x = lat.clone().requires_grad_(True)
        s = critic.score(model.decode(x)).sum()
        torch.autograd.grad(s, x)

    base = timed(decode_critic, args.repeats, dev)
    print(f"embedded decode + critic, forward + backward, {args.frames} frames: {base * 1000:.1f} ms")
    sizes = {
        "ctrl_world": ((5, 4, 72, 40), dict(lambda_norm=0.2, lambda_iso=0.1, lambda_spec=100.0, iso_block=240)),
        "vista": ((25, 4, 72, 128), dict(lambda_norm=0.5, lambda_iso=10.0, lambda_spec=100.0, iso_block=192)),
    }
    for name, (shape, kw) in sizes.items():
        t0 = time.perf_counter()
        pla = Plausibility(shape, iso_permutations=1000, spec_bins=8, **kw)
        pla.iso.__init__(pla.D, kw["iso_block"], 1000, device=dev)  # permutations on the device
        build = time.perf_counter() - t0
        eps = torch.randn(1, *shape, device=dev)

        def value_and_grad():
            e = eps.clone().requires_grad_(True)
            torch.autograd.grad(pla(e).sum(), e)

        t = timed(value_and_grad, args.repeats, dev)
        D = pla.D
        print(f"{name:<10} D={D:>7,}  k={kw['iso_block']}  1000 permutations ({pla.iso.family}):  "
              f"value+grad {t * 1000:9.1f} ms  = {t / base:7.2f} x decode+critic   (setup {build:.1f} s)")


if __name__ == "__main__":
    main()
