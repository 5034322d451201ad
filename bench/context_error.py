"""Diagnostic: how far an imagined frame's latent is from the recorded one, window by window.

    python bench/context_error.py --run-dir R [--windows 7] [--samples 4] [--seed 0] [--json OUT.json]

On the held-out ``wm_train`` episodes of a trained run (the split the world model's metrics
use), imagines each episode from its recorded first frame with its recorded actions, for
``--samples`` independent noises (scale 1, what detection samples) and once more at noise 0
(the deterministic path), and prints, for window k = 1 .. ``--windows``, the RMS per latent
value of (the imagined last frame of window k minus the encoded recorded frame there), in the
model's normalised latent units. It includes the flips' own spread (the recording is one draw
of them). It sets the scale of ``world_model.train.context_noise``: the noise that training
adds to the history frames should be of the size of the imagination's own error.

``--json`` writes ``{"windows": [{"window", "episodes", "rms_noise1", "rms_noise0"}], ...}``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from common import write_json


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--windows", type=int, default=7)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from pipeline.data.frames import load_frames
    from pipeline.world_models import load_world_model
    from pipeline.world_models import metrics as M
    from pipeline.world_models.train_tiny import split_episodes

    torch.manual_seed(args.seed)
    R = Path(args.run_dir)
    m = load_world_model(R / "train_world_model").eval()
    wm = json.loads((R / "train_world_model" / "manifest.json").read_text())["config"]["world_model"]
    fr = load_frames(R / "simulate" / "wm_train", size=m.spec.image_size)
    _, held = split_episodes(fr.num_episodes, wm["train"]["holdout_fraction"], args.seed)
    H, S, W = m.window, args.samples, args.windows
    errs = {scale: {k: [] for k in range(1, W + 1)} for scale in (1.0, 0.0)}
    for e in held:
        a, L = int(fr.starts[e]), int(fr.lengths[e])
        K = min(W, (L - 1) // H)
        if K < 1:
            continue
        img = M._u8(fr.images[a:a + L])
        lat = m.encode_frames(img)
        acts = torch.from_numpy(fr.action[a:a + K * H])[None].float()
        for scale in (1.0, 0.0):
            n = S if scale > 0 else 1
            noise = torch.randn(n, K, *m.noise_shape()) * scale
            out = m.imagine(lat[:1][None].expand(n, 1, *lat.shape[1:]).clone(), acts.expand(n, -1, -1), noise)
            for k in range(1, K + 1):
                errs[scale][k].append(float((out[:, k * H - 1] - lat[k * H]).pow(2).mean().sqrt()))
    rows = [{"window": k, "episodes": len(errs[1.0][k]), "rms_noise1": float(np.mean(errs[1.0][k])),
             "rms_noise0": float(np.mean(errs[0.0][k]))} for k in range(1, W + 1) if errs[1.0][k]]
    print("held-out wm_train episodes from their recorded first frame; RMS per latent value of imagined minus "
          "recorded at the end of each window (normalised latent units)")
    for r in rows:
        print(f"  window {r['window']}: {r['episodes']} episodes, noise 1 {r['rms_noise1']:.3f}, "
              f"noise 0 {r['rms_noise0']:.3f}")
    write_json(args.json, {"run_dir": str(R), "samples": S, "seed": args.seed, "window": H, "windows": rows})


if __name__ == "__main__":
    main()
