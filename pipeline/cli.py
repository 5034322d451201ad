"""``pipeline``: the command line.

    pipeline run [stage=NAME] [hydra overrides ...]   run a stage (and missing upstream)
    pipeline stages [run_dir=PATH] [overrides ...]     list stages and their status
    pipeline sweep experiment=policy_improvement run_dir=R [hydra/launcher=slurm] ...
                                                       an experiment's jobs through a hydra launcher
    pipeline --help

Bad input exits 2 with one line that names the problem and the fix.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
from pathlib import Path

from pipeline.compose import compose, groups
from pipeline.errors import UserError
from pipeline.steering.methods import STEERERS

os.environ.setdefault("HYDRA_FULL_ERROR", "0")

EPILOG = """\
examples:
  pipeline run                                       # the whole DAG on the embedded default, ends with the report
  pipeline run experiment=policy_improvement run_dir=R   # Nominal vs Robust (+ Best-of-N, oracle, filtering) x 3 seeds
  pipeline run experiment=weighting_ablation run_dir=R   # risky weight, loss / sampling only, thresholds
  pipeline run experiment=demo_design run_dir=R      # the rows at 6 demo designs, one world model
  pipeline run experiment=detection run_dir=R        # the paper's Dubins detection experiment
  pipeline run stage=simulate profile=smoke run_dir=outputs/smoke
  pipeline run stage=ingest dataset=lerobot dataset.root=/data/my_ds dataset.card=my_card.md
  pipeline stages run_dir=outputs/smoke
  pipeline sweep experiment=policy_improvement run_dir=R hydra/launcher=slurm hydra.launcher.partition=gpu
                                                     # one SLURM job per (row, seed) once R is steered

config groups (choose with GROUP=NAME): {groups}
steering methods (steering.method=NAME, detect.methods): {methods}
profiles: smoke (seconds), default (the embedded default), precise (the default with four times the autoencoder's frames, about 5 min more), fidelity (the default's models, measured as in docs/results.md), paper (the paper's sizes)
"""


def _setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    for noisy in ("lerobot", "datasets", "urllib3", "httpx", "huggingface_hub", "fsspec", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def cmd_run(overrides: list[str]) -> int:
    from contextlib import nullcontext

    from pipeline.dag import PIPELINE_ORDER, Runner, get_stage
    from pipeline.distributed import from_env, request_device
    from pipeline.rundir import RunDir

    cfg = compose(overrides)
    try:
        request_device(cfg.device)
    except ValueError as e:
        raise UserError(str(e)) from None
    dist = from_env()  # several processes under `accelerate launch`: rank 0 owns the run directory
    run_dir = RunDir(cfg.run_dir)
    existed = run_dir.path.exists()
    if dist.is_main:
        run_dir.check_writable()
    try:
        with run_dir.lock() if dist.is_main else nullcontext():
            runner = Runner(cfg, run_dir, dist=dist)
            if cfg.experiment.name is not None:
                from pipeline.experiments import run_experiment

                run_experiment(cfg, overrides, run_dir, dist)
            elif cfg.stage is not None:
                runner.run(cfg.stage, force=cfg.force)
            else:
                built = [s for s in PIPELINE_ORDER if get_stage(s).built]
                for name in built:  # force=true without a stage reruns every stage
                    runner.run(name, force=cfg.force)
                todo = [s for s in PIPELINE_ORDER if not get_stage(s).built]
                if todo and dist.is_main:
                    print("not built yet, skipped: " + ", ".join(f"{s} ({get_stage(s).issue})" for s in todo))
    except BaseException:
        if not existed and dist.is_main:
            _remove_if_only_bookkeeping(run_dir.path)
        raise
    if dist.is_main:
        print(f"run directory: {run_dir.path}")
        report = run_dir.path / "report" / "report.html"
        if (cfg.stage in (None, "report") or cfg.experiment.name) and report.exists():
            print(f"report: {report} (and report.md, summary.json)")
    dist.close()
    return 0


def _remove_if_only_bookkeeping(path: Path) -> None:
    """A run that failed before writing anything leaves no run directory behind."""
    import shutil

    if path.is_dir() and all(p.name == ".lock" or ".tmp-" in p.name for p in path.iterdir()):
        shutil.rmtree(path, ignore_errors=True)


def cmd_stages(overrides: list[str]) -> int:
    from pipeline.dag import STAGES, Runner, get_stage
    from pipeline.rundir import RunDir

    cfg = compose(overrides)
    run_dir = RunDir(cfg.run_dir)
    runner = Runner(cfg, run_dir)
    print(f"stages of run_dir={run_dir.path}")
    width = max(len(s) for s in STAGES)
    total = 0.0
    for name in STAGES:
        spec = get_stage(name)
        ups = ", ".join(spec.upstream(cfg)) or "-"
        wall = (run_dir.manifest(name) or {}).get("wall_time_s") if spec.built else None
        took = "" if wall is None else _duration(float(wall))
        total += float(wall or 0.0)
        print(f"  {name:<{width}}  {runner.status(name):<28} {took:>9}  {spec.summary}  [needs: {ups}]")
    if total:
        print(f"  the finished stages took {_duration(total)} (wall time, from their manifests)")
    return 0


def _duration(seconds: float) -> str:
    """``18m 09s`` from a minute on, ``9.0 s`` below it."""
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(round(seconds), 60)
    return f"{m}m {s:02d}s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="pipeline",
        description="StressDream robust policy improvement: simulate/ingest LeRobot demos, steer a world model's "
        "imagination toward failure, label demos robust/risky, fine-tune a policy with the weights.",
        epilog=EPILOG.format(groups="; ".join(f"{g}: {', '.join(v)}" for g, v in groups().items()),
                             methods=", ".join(STEERERS.names())),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="{run,stages,sweep}")
    p_run = sub.add_parser("run", help="run a stage (stage=NAME) or the whole DAG, with hydra overrides")
    p_run.add_argument("overrides", nargs="*", help="hydra overrides, e.g. stage=simulate profile=smoke run_dir=R")
    p_st = sub.add_parser("stages", help="list every stage, what it does and whether its output exists")
    p_st.add_argument("overrides", nargs="*", help="hydra overrides, e.g. run_dir=R")
    p_sw = sub.add_parser("sweep", help="an experiment's (row, seed) jobs through a hydra launcher, e.g. "
                          "hydra/launcher=slurm (pipeline/sweep.py)")
    p_sw.add_argument("overrides", nargs="*", help="experiment=policy_improvement run_dir=R hydra/launcher=slurm ...")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    _setup_logging()
    try:
        if args.command == "run":
            return cmd_run(args.overrides)
        if args.command == "sweep":
            from pipeline.sweep import cmd_sweep

            return cmd_sweep(args.overrides)
        return cmd_stages(args.overrides)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted; finished stages are kept, the interrupted one reruns next time", file=sys.stderr)
        return 130
    except OSError as e:
        if e.errno not in _DISK_FULL:
            raise
        where = f" writing {e.filename}" if e.filename else ""
        print(f"error: no space left on the device{where}; free some space (or choose another run_dir=PATH) and "
              "rerun: finished stages are kept and the interrupted one resumes from its last checkpoint",
              file=sys.stderr)
        return 2


_DISK_FULL = {errno.ENOSPC, errno.EDQUOT}


def entrypoint() -> None:
    sys.exit(main())
