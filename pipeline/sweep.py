"""``pipeline sweep``: an experiment's jobs through a hydra launcher (SLURM on a cluster).

    pipeline run stage=steer run_dir=R ...                  # the shared base run, once
    pipeline sweep experiment=policy_improvement run_dir=R hydra/launcher=slurm \\
        hydra.launcher.partition=gpu [experiment.method=robust,nominal] [policy.seed=0,1,2]
    # -> one SLURM job per (row, seed): label (shared by the row), finetune, evaluate; then the report

The sweep is hydra's ``--multirun`` over ``experiment.method`` x ``policy.seed`` (by default
every row of ``experiment.rows`` / ``experiment.methods`` and every ``experiment.seeds``),
launched by the launcher named with ``hydra/launcher=`` (``basic``: one after another here;
``slurm``: ``configs/hydra/launcher/slurm.yaml``, hydra-submitit-launcher). Every job runs
:func:`pipeline.experiments.run_job` on the shared base run ``R`` (the same function that
``pipeline run experiment=policy_improvement`` calls in a loop), so both give the same
files; a job that finds its stages finished reuses them. Jobs of one row share its labels
under the row's lock. When every job has returned, the launching process merges their
statuses into ``R/experiments/<name>/jobs.json`` and writes the report.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from pipeline.errors import UserError
from pipeline.experiments import EXPERIMENTS, SWEPT, override_key

_STATE: dict = {}


def split(overrides: list[str]) -> tuple[list[str], list[str], list[str]]:
    """``(hydra's own, swept keys, the rest)``: ``hydra.*`` / ``hydra/...`` overrides, the
    ``experiment.method`` / ``policy.seed`` ones, and everything else."""
    hydra = [o for o in overrides if override_key(o).startswith(("hydra.", "hydra/"))]
    swept = [o for o in overrides if override_key(o) in SWEPT]
    rest = [o for o in overrides if o not in hydra and o not in swept]
    return hydra, swept, rest


def status_file(job_folder: Path) -> Path:
    return Path(job_folder) / "job.json"


def cmd_sweep(overrides: list[str]) -> int:
    from pipeline.compose import compose
    from pipeline.dag import Runner
    from pipeline.experiments import experiment_dir, job_dir
    from pipeline.rundir import RunDir, atomic_write_json

    hydra_ov, swept, rest = split(overrides)
    for o in hydra_ov:
        if override_key(o) == "hydra/launcher":
            from pipeline.errors import suggest
            from pipeline.resources import configs_dir

            known = sorted({"basic", "submitit_local", "submitit_slurm",
                            *(p.stem for p in (configs_dir() / "hydra" / "launcher").glob("*.yaml"))})
            name = o.split("=", 1)[1] if "=" in o else ""
            if name not in known:
                raise UserError(f"unknown hydra/launcher '{name}': {suggest(name, known)}")
    for o in swept:
        if "=" not in o or not o.split("=", 1)[1]:
            raise UserError(f"'{o}' has no values; write e.g. experiment.method=robust,nominal")
    cfg = compose(rest)
    exp = cfg.experiment
    if not (exp.name in EXPERIMENTS and EXPERIMENTS.get(exp.name).setting("sweepable")):
        raise UserError("pipeline sweep runs the jobs of experiment=policy_improvement; "
                        "add experiment=policy_improvement"
                        + (f" (experiment={exp.name} is one job: use pipeline run)" if exp.name else ""))
    if cfg.stage is not None:
        raise UserError(f"pipeline sweep runs its own stages; drop stage={cfg.stage}")
    run_dir = RunDir(cfg.run_dir)
    if Runner(cfg, run_dir).status("steer") != "done":
        raise UserError(f"the sweep's jobs share the base run's steering, and {run_dir.path} has none for this "
                        f"config; run `pipeline run stage=steer run_dir={run_dir.path} ...` (the same overrides) first")
    keys = {override_key(o) for o in swept}
    rows = list(exp.rows) if exp.rows is not None else list(exp.methods)
    if "experiment.method" not in keys:
        swept.append(f"experiment.method={','.join(rows)}")
    if "policy.seed" not in keys:
        swept.append(f"policy.seed={','.join(str(s) for s in exp.seeds)}")
    for o in swept:
        if override_key(o) == "experiment.method":
            unknown = [m for m in o.split("=", 1)[1].split(",") if m not in exp.methods]
            if unknown:
                raise UserError(f"unknown experiment.method {unknown}: choose from {sorted(exp.methods)}")
    root = experiment_dir(run_dir.path, exp.name)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    argv = ["pipeline-sweep", "-m", *rest, f"run_dir={run_dir.path}", *swept, f"hydra.sweep.dir={root}/.sweeps/{stamp}",
            "hydra.job.chdir=false", "hydra/job_logging=none", "hydra/hydra_logging=none", *hydra_ov]
    _STATE.update(overrides=rest, jobs=[])
    _launch(argv)
    status_path = root / "jobs.json"
    try:
        status = json.loads(status_path.read_text())
    except (OSError, ValueError):
        status = {}
    for row in exp.methods:
        for f in sorted(job_dir(run_dir.path, exp.name, row).glob("seed*/job.json")):
            st = json.loads(f.read_text())
            status[f"{st['row']}/seed{st['seed']}"] = st
    atomic_write_json(status_path, status)
    with run_dir.lock():
        Runner(cfg, run_dir).run("report")
    failed = sorted(k for k, v in status.items() if v["status"] == "failed")
    tail = f"; failed: {', '.join(failed)}" if failed else ""
    print(f"[sweep] {len(status)} job(s) listed in {status_path}{tail}")
    print(f"report: {run_dir.path / 'report' / 'report.html'}")
    return 0


def _launch(argv: list[str]) -> None:
    import hydra

    from pipeline.resources import configs_dir

    @hydra.main(config_path=str(configs_dir()), config_name="config", version_base=None)
    def job(_cfg) -> None:
        _job()

    old = sys.argv
    sys.argv = argv
    try:
        job()
    finally:
        sys.argv = old


def _job() -> None:
    """One hydra job (here, or on a SLURM node): the job's overrides -> run_job."""
    from hydra.core.hydra_config import HydraConfig

    from pipeline.compose import compose
    from pipeline.experiments import job_dir, run_job
    from pipeline.rundir import RunDir, atomic_write_json

    task = list(HydraConfig.get().overrides.task)
    values = {override_key(o): o.split("=", 1)[1] for o in task if override_key(o) in SWEPT}
    method, seed = values["experiment.method"], int(values["policy.seed"])
    user = [o for o in task if override_key(o) not in SWEPT]
    cfg = compose(user)
    run_dir = RunDir(cfg.run_dir)
    print(f"[sweep] job {HydraConfig.get().job.num}: {method}, policy.seed={seed}", flush=True)
    st = run_job(cfg, user, run_dir, method, seed)
    atomic_write_json(status_file(job_dir(run_dir.path, cfg.experiment.name, method, seed)), st)
