"""Every benchmark, one JSON line each: ``{"name", "ratio", "target", "ok", ...details}``.

    python bench/run.py [--quick] [--only NAME[,NAME]] [--device cpu|cuda] [--out results.jsonl]

All ratios are measured within one run (the two sides alternated, medians), since these
machines are noisy; ``--quick`` is a reduced version (under 5 minutes on a 2-core CPU).
docs/performance.md records the numbers and what they mean.

- ``steer_vs_best_of_n``: time per StressDream iteration (approximate gradient) over time per
  Best-of-N sample, against the paper's complexity table (Appendix, "Time Complexity"):
  target ``(T_gen + 2 T_critic) / (T_gen + T_critic) x 1.05`` with ``T_gen`` (one
  generation) and ``T_critic`` (decode + critic on the generated video) measured here too.
  The headline is ``steering.windows=joint`` (one generation and one critic pass per
  iteration, the table's shape); the paper's sequential windows are reported beside it.
- ``exact_vs_approx``: time and peak memory of one iteration with the exact gradient over
  the approximate one as the denoising steps grow (5, 10, 25, 50); fitted growth exponents.
- ``regulariser_scaling``: value + gradient time of C_pla from D = 1k to 1M with 1,000
  permutations; fitted exponent of time against D (target <= 1.1: close to linear).
- ``steer_batching``: throughput of 8 episodes steered together over one at a time
  (target > 1.5).
- ``label_scaleout``: ``stage=label`` episodes per minute with 2 processes
  (``accelerate launch``) over 1 (target >= 1.6).
- ``weighting_overhead``: weighted / uniform fine-tune step time (target <= 1.03).
- ``loader_vs_step``: the time the fine-tuning loop waits for a batch read through lerobot
  (``policy.loader=lerobot``, the default ``policy.num_workers``) over the rest of its step
  (target < 0.5); the in-memory loader and the in-process reading beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # noqa: E402
    embedded_models,
    episode_batch,
    fit_exponent,
    interleaved,
    peak_memory_mb,
    sub_batch,
)

REPO = Path(__file__).resolve().parents[1]


def _settings(**kw):
    from pipeline.steering.steerer import SteerSettings

    return SteerSettings(**kw)  # the paper's Dubins preset unless overridden


# --- steer_vs_best_of_n ----------------------------------------------------------------------
def steer_vs_best_of_n(args) -> dict:
    from pipeline.steering.steerer import Steerer, initial_noise

    dev = torch.device(args.device)
    model, critic = embedded_models(dev, args.run_dir)
    B, T = 8, (25 if args.quick else 50)
    lo, hi = 2, (5 if args.quick else 8)
    batch = episode_batch(model, B, T, dev)
    H = model.window
    K = math.ceil(T / H)

    def steerer(method, n, windows="sequential"):
        return Steerer(model, critic, _settings(method=method, iterations=n, gradient="approx", windows=windows))

    runs = {f"{name}_{n}": (lambda s=steerer(meth, n, win): s(batch))
            for name, meth, win in (("bon", "best_of_n", "sequential"), ("joint", "stressdream", "joint"),
                                    ("seq", "stressdream", "sequential"))
            for n in (lo, hi)}
    # the table's components, on the same episodes
    s0 = steerer("best_of_n", 1)
    eps = torch.stack([initial_noise(sd, K, s0.noise_shape) for sd in batch.seeds]).to(dev)
    with torch.no_grad():
        lat, _ = s0.imagine(batch.first_latents, batch.actions, eps)

    def gen():
        with torch.no_grad():
            s0.imagine(batch.first_latents, batch.actions, eps)

    def crit():
        with torch.no_grad():
            s0._score(lat, batch.lengths)

    def crit_windows():  # the sequential method's critic: one pass per window on its own frames
        with torch.no_grad():
            for k in range(K):
                s0._score(lat[:, k * H:(k + 1) * H], batch.lengths, offset=k * H)

    def crit_backward():  # forward + backward of decode + critic (what the approximate gradient costs)
        x = lat.clone().requires_grad_(True)
        torch.autograd.grad(s0._score(x, batch.lengths).sum(), x)

    t = interleaved({**runs, "gen": gen, "crit": crit, "crit_windows": crit_windows, "crit_fb": crit_backward},
                    args.repeats, dev)
    per = {name: (t[f"{name}_{hi}"] - t[f"{name}_{lo}"]) / (hi - lo) for name in ("bon", "joint", "seq")}
    g, c, cw, cfb = t["gen"], t["crit"], t["crit_windows"], t["crit_fb"]
    target = (g + 2 * c) / (g + c) * 1.05  # the table: a backward pass costs one forward pass
    target_bwd = (g + cfb) / (g + c) * 1.05  # the same with the backward pass as measured
    target_seq = (g + 2 * cw) / (g + c) * 1.05  # K window passes per iteration instead of one
    ratio, ratio_seq = per["joint"] / per["bon"], per["seq"] / per["bon"]
    return {"name": "steer_vs_best_of_n", "ratio": round(ratio, 3), "target": round(target, 3),
            "ok": ratio <= target, "windows": "joint", "gradient": "approx",
            "target_measured_backward": round(target_bwd, 3), "ok_measured_backward": ratio <= target_bwd,
            "backward_over_forward": round((cfb - c) / c, 3),
            "ratio_sequential": round(ratio_seq, 3), "target_sequential": round(target_seq, 3),
            "ok_sequential": ratio_seq <= target_seq,
            "ms_per_iteration": {k: round(v * 1000, 2) for k, v in per.items()},
            "gen_ms": round(g * 1000, 2), "critic_ms": round(c * 1000, 2), "critic_fwd_bwd_ms": round(cfb * 1000, 2),
            "critic_windows_ms": round(cw * 1000, 2), "episodes": B, "frames": T, "windows_per_episode": K,
            "noise_dim": int(s0.D)}


# --- exact_vs_approx -------------------------------------------------------------------------
def exact_vs_approx(args) -> dict:
    from pipeline.steering.steerer import Steerer

    dev = torch.device(args.device)
    model, critic = embedded_models(dev, args.run_dir)
    B, T = 4, (10 if args.quick else 25)
    batch = episode_batch(model, B, T, dev)
    steps_list = (5, 10, 25) if args.quick else (5, 10, 25, 50)
    hi = 3 if args.quick else 5
    rows = []
    for steps in steps_list:
        st = {(grad, n): Steerer(model, critic, _settings(method="stressdream", iterations=n, gradient=grad,
                                                           sampling_steps=steps))
              for grad in ("approx", "exact") for n in (1, hi)}
        t = interleaved({f"{g}_{n}": (lambda s=s: s(batch)) for (g, n), s in st.items()}, args.repeats, dev)
        mem = {g: peak_memory_mb(lambda s=st[(g, 1)]: s(batch), dev) for g in ("approx", "exact")}
        it = {g: (t[f"{g}_{hi}"] - t[f"{g}_1"]) / (hi - 1) for g in ("approx", "exact")}
        rows.append({"steps": steps, "approx_ms": round(it["approx"] * 1000, 2), "exact_ms": round(it["exact"] * 1000, 2),
                     "time_ratio": round(it["exact"] / it["approx"], 3),
                     "approx_peak_mb": round(mem["approx"], 1), "exact_peak_mb": round(mem["exact"], 1)})
    xs = [r["steps"] for r in rows]
    time_exp = {g: round(fit_exponent(xs, [r[f"{g}_ms"] for r in rows]), 3) for g in ("approx", "exact")}
    last = rows[-1]
    # the issue asks for the growth, not a bound: no target
    return {"name": "exact_vs_approx", "ratio": last["time_ratio"], "target": None, "ok": None,
            "quantity": f"exact / approximate time per iteration at {last['steps']} steps", "at_steps": last["steps"],
            "memory_ratio": round(last["exact_peak_mb"] / max(last["approx_peak_mb"], 1e-3), 2),
            "time_exponent": time_exp, "rows": rows, "episodes": B, "frames": T,
            "memory": "peak CUDA allocation" if dev.type == "cuda" else "peak resident size above the start (VmHWM)"}


# --- regulariser_scaling ---------------------------------------------------------------------
def regulariser_scaling(args) -> dict:
    from pipeline.steering.regularizers import Plausibility

    dev = torch.device(args.device)
    # (T, C, h, w) noises of D ~ 1k .. 1M entries (spatial slices for the spectral term)
    shapes = [(1, 4, 16, 16), (4, 4, 25, 25), (4, 4, 80, 80), (16, 4, 125, 125)]
    if args.quick:
        shapes = shapes[:3]
    rows = []
    for shape in shapes:
        t0 = time.perf_counter()
        pla = Plausibility(shape, 1.0, 0.5, 5.0, iso_block=16, iso_permutations=1000, spec_bins=4)
        setup = time.perf_counter() - t0
        eps = torch.randn(1, *shape, device=dev)

        def value_and_grad():
            e = eps.clone().requires_grad_(True)
            torch.autograd.grad(pla(e).sum(), e)

        t = interleaved({"vg": value_and_grad}, max(2, args.repeats), dev)["vg"]
        rows.append({"D": int(pla.D), "ms": round(t * 1000, 2), "ns_per_entry_perm": round(t / pla.D / 1000 * 1e9, 3),
                     "setup_s": round(setup, 2), "family": pla.iso.family})
    exp = fit_exponent([r["D"] for r in rows], [r["ms"] for r in rows])
    return {"name": "regulariser_scaling", "ratio": round(exp, 3), "target": 1.1, "ok": exp <= 1.1,
            "quantity": "fitted exponent of value+grad time in D", "permutations": 1000, "k": 16, "rows": rows}


# --- steer_batching --------------------------------------------------------------------------
def steer_batching(args) -> dict:
    from pipeline.steering.steerer import Steerer

    dev = torch.device(args.device)
    model, critic = embedded_models(dev, args.run_dir)
    B, T = 8, (20 if args.quick else 50)
    n = 3 if args.quick else 10
    batch = episode_batch(model, B, T, dev)
    st = Steerer(model, critic, _settings(method="stressdream", iterations=n))  # the default preset (exact)

    t = interleaved({"together": lambda: st(batch),
                     "one_at_a_time": lambda: [st(sub_batch(batch, i)) for i in range(B)]},
                    max(1, args.repeats - 1), dev)
    ratio = t["one_at_a_time"] / t["together"]
    return {"name": "steer_batching", "ratio": round(ratio, 3), "target": 1.5, "ok": ratio > 1.5, "episodes": B,
            "frames": T, "iterations": n, "together_s": round(t["together"], 3),
            "one_at_a_time_s": round(t["one_at_a_time"], 3), "gradient": "exact", "threads": torch.get_num_threads()}


# --- label_scaleout --------------------------------------------------------------------------
def _pipeline(args_list: list[str], processes: int, env: dict) -> float:
    import subprocess

    if processes == 1:
        cmd = [sys.executable, "-m", "pipeline", "run", *args_list]
    else:
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(processes),
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "pipeline", "run",
               *args_list]
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return time.perf_counter() - t


def label_scaleout(args) -> dict:
    import shutil
    import tempfile

    n, per_chunk = (12, 3) if args.quick else (48, 4)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", "PYTHONPATH": str(REPO)}
    if args.device == "cpu":
        env["CUDA_VISIBLE_DEVICES"] = ""
    root = Path(tempfile.mkdtemp(prefix="bench_label_"))
    try:
        common = [f"run_dir={root}", "profile=smoke", f"simulate.demos_robust={n // 2}",
                  f"simulate.demos_risky={n - n // 2}", f"steering.batch_size={per_chunk}", "steering.videos=0",
                  "steering.iterations=10",  # the preset's (profile=smoke steers 4): the table's setting
                  f"device={args.device}"]
        setup = _pipeline(["stage=train_critic", *common], 1, env)
        _pipeline(["stage=train_world_model", *common], 1, env)
        import pandas as pd

        runs: dict[str, dict[str, list[float]]] = {}
        # 1 process (torch's default threads: every core), 2 processes (accelerate: one thread each),
        # and 1 process on one thread (what each of the two gets); rounds alternate the order
        configs = [("1", 1, {}), ("2", 2, {}), ("1_one_thread", 1, {"OMP_NUM_THREADS": "1"})]
        for r in range(1 if args.quick else 2):
            for key, p, extra in (configs if r % 2 == 0 else list(reversed(configs))):
                for d in ("steer", "label"):
                    shutil.rmtree(root / d, ignore_errors=True)
                w = _pipeline(["stage=label", *common], p, {**env, **extra})
                st = json.loads((root / "steer" / "summary.json").read_text())["wall_time_s"]
                assert json.loads((root / "label" / "summary.json").read_text())["episodes"] == n
                ep = pd.read_parquet(root / "steer" / "episodes.parquet")
                busy = ep.groupby("chunk")["wall_time_s"].sum().groupby(lambda c: c % p).sum().max()
                for q, v in (("wall", w), ("stage", st), ("busy", float(busy))):
                    runs.setdefault(key, {}).setdefault(q, []).append(v)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    mean = {k: {q: sum(v) / len(v) for q, v in d.items()} for k, d in runs.items()}
    stage = {k: m["stage"] for k, m in mean.items()}
    wall = {k: m["wall"] for k, m in mean.items()}
    ratio = stage["1"] / stage["2"]
    return {"name": "label_scaleout", "ratio": round(ratio, 3), "target": 1.6, "ok": ratio >= 1.6, "episodes": n,
            "episodes_per_chunk": per_chunk,
            "episodes_per_min": {k: round(60 * n / v, 1) for k, v in stage.items()},
            "command_wall_s": {k: round(v, 1) for k, v in wall.items()},
            "ratio_command_wall": round(wall["1"] / wall["2"], 3),
            "ratio_over_one_thread_process": round(stage["1_one_thread"] / stage["2"], 3),
            "ratio_compute_only": round(mean["1"]["busy"] / mean["2"]["busy"], 3),
            "busy_s": {k: round(m["busy"], 1) for k, m in mean.items()},
            "stage_s": {k: [round(v, 1) for v in d["stage"]] for k, d in runs.items()},
            "threads_speedup_one_process": round(stage["1_one_thread"] / stage["1"], 3),
            "setup_s": round(setup, 1), "cpus": os.cpu_count(),
            "quantity": "steer stage wall time 1 process / 2 processes (mean of the rounds)"}


# --- weighting_overhead ----------------------------------------------------------------------
def weighting_overhead(args) -> dict:
    from finetune_step import measure

    return measure(blocks=4 if args.quick else 12, steps=20 if args.quick else 50)


# --- loader_vs_step --------------------------------------------------------------------------
def loader_vs_step(args) -> dict:
    from loader import measure

    return measure(quick=args.quick, device=args.device)


BENCHMARKS = {f.__name__: f for f in (steer_vs_best_of_n, exact_vs_approx, regulariser_scaling, steer_batching,
                                      label_scaleout, weighting_overhead, loader_vs_step)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes (under 5 minutes on a 2-core CPU)")
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {', '.join(BENCHMARKS)}")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=None, help="timed rounds per measurement (default 3)")
    ap.add_argument("--run-dir", default=None, help="use the trained embedded models of this run directory")
    ap.add_argument("--out", default=None, help="also append the JSON lines to this file")
    args = ap.parse_args()
    args.repeats = args.repeats or 3
    names = list(BENCHMARKS) if not args.only else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; choose from {list(BENCHMARKS)}")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("WANDB_MODE", "offline")
    t_all = time.perf_counter()
    for name in names:
        t = time.perf_counter()
        torch.manual_seed(0)
        res = BENCHMARKS[name](args)
        res["seconds"] = round(time.perf_counter() - t, 1)
        res["quick"] = bool(args.quick)
        res["device"] = args.device
        line = json.dumps(res)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    print(f"# {len(names)} benchmark(s) in {time.perf_counter() - t_all:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
