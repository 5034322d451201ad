"""Diagnostic: does the imagined car leave the arena the way the simulated one does?

    python bench/edge_exit.py --run-dir R [--samples 16] [--steps 15] [--json OUT.json]

From first frames rendered with the car heading straight at each of the four edges (0.8 m to
one side of the centre line, ``--distances`` from the edge), ``--samples`` imaginations of
``--steps`` straight-ahead actions (a zero turn rate: the flips do nothing, the true path is
exact), each frame read back by the simulator's fitted renderer (the metrics' instrument). Per
edge and start distance: the imagined car's position along its heading against the truth
(mean over the frames with a car; negative: behind), and two shares:

- ``vanish_inside``: imagined frames with no car while the true car is still at least
  ``INSIDE`` m inside the arena (drawn whole);
- ``stays_after_exit``: imagined frames with a car read inside the arena while the true car is
  at least ``GONE`` m beyond the edge (out of the picture).

The same two shares for the true frames through the autoencoder (``ae_*``: the instrument and
the autoencoder alone). A world model trained on trajectories cut at the edge
(``simulate.wm_train_exit_frames=0``) never sees a car leave the picture.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch
from common import run_dir_parser, run_sim, write_json

INSIDE = 0.15  # m inside the edge: the car's body (0.12 m) and nose are drawn whole
GONE = 0.3  # m beyond the edge: neither body nor nose (0.23 m ahead) is in the picture
EDGES = {"+x": (0.0, (1, 0)), "-x": (np.pi, (-1, 0)), "+y": (np.pi / 2, (0, 1)), "-y": (-np.pi / 2, (0, -1))}


@torch.no_grad()
def main() -> None:
    ap = run_dir_parser(pairs=0, samples=16, description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--distances", type=float, nargs="+", default=[0.8, 0.6, 0.5, 0.4, 0.3, 0.2])
    ap.add_argument("--lateral", type=float, default=0.8, help="m from the centre line along the edge")
    args = ap.parse_args()
    from pathlib import Path

    from pipeline.sim.render import render
    from pipeline.steering.episodes import frames_u8
    from pipeline.world_models import load_world_model
    from pipeline.world_models.metrics import car_absent, read_frames

    torch.manual_seed(args.seed)
    R = Path(args.run_dir)
    model = load_world_model(R / "train_world_model")
    sim = run_sim(R)
    p = sim.params()
    size, S, L = model.spec.image_size, args.samples, args.steps
    gen = torch.Generator().manual_seed(args.seed)
    step = p.dt * p.speed
    t0 = time.perf_counter()

    def read(video: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:  # (N, T, 3, s, s) -> xy (N, T, 2), absent
        N, T = video.shape[:2]
        st = read_frames(video.reshape(N * T, *video.shape[2:]), sim)[:, :2]
        return st.view(N, T, 2).numpy(), car_absent(st, sim).view(N, T).numpy()

    rows, totals = [], {}
    for edge, (heading, (ux, uy)) in EDGES.items():
        u = np.array([ux, uy], float)
        side = np.array([uy, ux], float) * args.lateral  # along the edge
        count = {k: [0, 0] for k in ("vanish_inside", "stays_after_exit", "ae_vanish_inside", "ae_stays_after_exit")}
        for d0 in args.distances:
            start = u * (p.bound - d0) + side
            t = np.arange(L + 1)
            truth = start[None] + (step * t)[:, None] * u[None]  # (L + 1, 2)
            states = np.concatenate([truth, np.full((L + 1, 1), heading)], axis=1)
            video = frames_u8(render(states, p, size, goal=True)).view(L + 1, 3, size, size)
            first = model.encode_frames(video[:1])[:, None].repeat(S, 1, 1, 1, 1)
            noise = torch.randn(S, -(-L // model.window), *model.noise_shape(), generator=gen)
            lat = model.imagine(first, torch.zeros(S, L, int(model.spec.action_dim)), noise)
            xy, absent = read(model.decode(lat).reshape(S, L, 3, size, size))
            ae_xy, ae_absent = read(model.decode(model.encode_frames(video[1:])[None]).reshape(1, L, 3, size, size))
            depth = p.bound - truth[1:] @ u  # (L,) m inside the edge (negative: beyond it)
            inside, gone = depth >= INSIDE - 1e-9, depth <= -GONE + 1e-9  # (steps of 0.05 m land on both)
            read_in = (np.abs(xy) <= p.bound).all(-1) & ~absent
            ae_in = (np.abs(ae_xy) <= p.bound).all(-1) & ~ae_absent
            for key, hit, mask, n in (("vanish_inside", absent, inside, S), ("stays_after_exit", read_in, gone, S),
                                      ("ae_vanish_inside", ae_absent, inside, 1),
                                      ("ae_stays_after_exit", ae_in, gone, 1)):
                count[key][0] += int(hit[:, mask].sum())
                count[key][1] += int(mask.sum()) * n
            along = np.where(absent, np.nan, (xy - truth[None, 1:]) @ u)  # (S, L)
            with warnings.catch_warnings():  # (a frame with no car in any imagination: None)
                warnings.simplefilter("ignore", RuntimeWarning)
                lag = [None if np.isnan(v) else round(float(v), 4) for v in np.nanmean(along, axis=0)]
            rows.append({"edge": edge, "start_distance": d0, "true_depth": depth.round(3).tolist(),
                         "along_heading_error": lag, "absent_share": absent.mean(0).round(3).tolist(),
                         "read_inside_share": read_in.mean(0).round(3).tolist(),
                         "ae_absent": ae_absent[0].tolist()})
        totals[edge] = {k: (c / n if n else None) for k, (c, n) in count.items()}
        totals[edge].update({f"{k}_frames": n for k, (c, n) in count.items()})
    print(f"{S} imaginations of {L} straight steps from {len(args.distances)} distances to each edge "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"{'edge':<6}{'vanish inside':>15}{'stays after exit':>18}{'ae vanish':>11}{'ae stays':>10}")
    for edge, v in totals.items():
        f = (lambda x: "   n/a" if x is None else f"{x:6.3f}")
        print(f"{edge:<6}{f(v['vanish_inside']):>15}{f(v['stays_after_exit']):>18}{f(v['ae_vanish_inside']):>11}"
              f"{f(v['ae_stays_after_exit']):>10}")
    write_json(args.json, {"run_dir": str(R), "samples": S, "steps": L, "lateral": args.lateral,
                           "distances": args.distances, "inside": INSIDE, "gone": GONE, "seed": args.seed,
                           "by_edge": totals, "rows": rows, "seconds": time.perf_counter() - t0})


if __name__ == "__main__":
    main()
