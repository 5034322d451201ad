"""Experiments: a hydra sweep of jobs over one shared base run (``experiment=NAME``).

``experiment=policy_improvement``: the base run directory R trains the world model and
the critic and steers every demo (the stages every row shares). The sweep
``experiment.method=<rows> x policy.seed=<seeds>`` is expanded by hydra's basic sweeper
(the same expansion as ``--multirun``); each job composes the config from the command
line's overrides followed by its row's own (``experiment.methods.<row>``) and runs

- ``label`` (and ``steer`` when the row steers differently, e.g. Best-of-N) in
  ``R/experiments/<name>/<row>/``, shared by the row's seeds;
- ``finetune`` and ``evaluate`` in ``R/experiments/<name>/<row>/seed<S>/``;

reusing every finished stage of R whose config and inputs match (see
:class:`pipeline.dag.Runner`). Every job is a wandb run of group ``<name>`` tagged with its
row and weighting. The sweep ends with ``stage=report``. A killed sweep resumes where it
stopped: finished jobs are reused, the interrupted stage resumes from its checkpoint.

``experiment=detection``: ``stage=detect`` on R, then ``stage=report``.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.errors import UserError
from pipeline.registry import Registry

EXPERIMENTS_DIR = "experiments"
SWEPT = ("experiment.method", "policy.seed")  # the keys a policy_improvement sweep expands


def experiment_dir(run_dir: Path, experiment: str) -> Path:
    """``<run_dir>/experiments/<experiment>``: the rows' folders and ``jobs.json``."""
    return Path(run_dir) / EXPERIMENTS_DIR / experiment


def job_dir(run_dir: Path, experiment: str, method: str, seed: int | None = None) -> Path:
    d = experiment_dir(run_dir, experiment) / method
    return d if seed is None else d / f"seed{seed}"


def sweep(methods: list[str], seeds: list[int]) -> list[list[str]]:
    """The jobs' sweep overrides, expanded by hydra's basic sweeper (rows outer, seeds inner)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(
        [f"experiment.method={','.join(methods)}", f"policy.seed={','.join(str(s) for s in seeds)}"])
    return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


def override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def job_overrides(user: list[str], job: list[str], row: list[str], name: str, method: str, seed: int,
                  groups: set[str], tag: str | None = None) -> list[str]:
    """The command line's overrides, then the sweep's, then the row's (a row's choice of a
    config group replaces the command line's choice of that group); ``tag``: the demo design
    (``experiment=demo_design``), in the wandb name and tags."""
    row_groups = {override_key(o) for o in row if override_key(o) in groups}
    keep = [o for o in user if not (override_key(o) in row_groups or override_key(o) in ("stage", "force"))]
    out = keep + job + list(row)
    keys = {override_key(o) for o in out}
    if "log.group" not in keys:
        out.append(f"log.group={name}")
    if "log.name" not in keys:
        out.append(f"log.name={tag + '/' if tag else ''}{method}/seed{seed}")
    if "log.tags" not in keys:
        out.append(f"log.tags=[{method},{name}{',' + tag if tag else ''}]")
    return out


def run_job(cfg, overrides: list[str], run_dir, method: str, seed: int, force_label: bool = False,
            echo=print, shared: tuple = (), tag: str | None = None) -> dict:
    """One job of ``experiment=policy_improvement``: row ``method`` with ``policy.seed=seed``:
    ``label`` in the row's folder (shared by its seeds: held under the row's lock, so jobs of
    one row may run at once, on a cluster), then ``finetune`` and ``evaluate`` in the job's
    own. Its status (``done`` or ``failed`` with the reason)."""
    from pipeline.compose import compose, groups as _groups
    from pipeline.dag import Runner
    from pipeline.rundir import RunDir

    exp = cfg.experiment
    if method not in exp.methods:
        raise UserError(f"unknown experiment.method '{method}': choose from {sorted(exp.methods)}")
    job = [f"experiment.method={method}", f"policy.seed={seed}"]
    user = [o for o in overrides if override_key(o) not in SWEPT]
    mdir, sdir = RunDir(job_dir(run_dir.path, exp.name, method)), RunDir(job_dir(run_dir.path, exp.name, method, seed))
    try:
        jcfg = compose(job_overrides(user, job, exp.methods[method], exp.name, method, seed, set(_groups()), tag))
        with mdir.lock(wait=True):
            Runner(jcfg, mdir, shared=(run_dir, *shared), echo=echo).run("label", force=force_label)
        with sdir.lock():
            job_runner = Runner(jcfg, sdir, shared=(mdir, run_dir, *shared), echo=echo)
            job_runner.run("finetune", force=cfg.force)
            job_runner.run("evaluate", force=cfg.force)
    except UserError as e:  # a row the data cannot support (e.g. filtering when every demo is risky)
        print(f"[{exp.name}] job {method}/seed{seed} failed, the sweep goes on: {e}")
        return {"row": method, "seed": seed, "status": "failed", "error": str(e)}
    return {"row": method, "seed": seed, "status": "done"}


def _job_status(jobs_file: Path) -> dict:
    """``jobs.json``: every job's status so far (earlier sweeps of other rows stay listed)."""
    try:
        return json.loads(jobs_file.read_text())
    except (OSError, ValueError):
        return {}


def run_experiment(cfg, overrides: list[str], run_dir, dist) -> list[Path]:
    """Run ``cfg.experiment``; returns the jobs' run directories."""
    from pipeline.dag import Runner

    exp = cfg.experiment
    if dist.enabled:
        raise UserError(f"experiment={exp.name} runs its jobs one after another in one process; run it without "
                        "`accelerate launch` (fine-tuning runs on the main process)")
    base = Runner(cfg, run_dir)
    if cfg.stage == "report":  # the experiment's report alone, from the files its jobs wrote
        base.run("report")
        return []
    if cfg.stage is not None:
        raise UserError(f"experiment={exp.name} runs its own stages; drop stage={cfg.stage} (or drop experiment= "
                        "to run one stage)")
    return EXPERIMENTS.get(exp.name).load()(cfg, overrides, run_dir, base)


def _check_jobs(exp) -> None:
    if not exp.methods:
        raise UserError(f"experiment.methods is empty: give at least one row, e.g. experiment={exp.name}")
    if not exp.seeds:
        raise UserError("experiment.seeds is empty: give at least one, e.g. 'experiment.seeds=[0,1,2]'")


def _echo(msg: str) -> None:  # the shared stages' "reused" lines would drown the jobs' own
    if "reused" not in msg:
        print(msg)


def run_detection(cfg, overrides: list[str], run_dir, base) -> list[Path]:
    """``experiment=detection``: ``stage=detect`` on the run directory, then its report."""
    base.run("detect", force=cfg.force)
    base.run("report")
    return []


def run_policy_improvement(cfg, overrides: list[str], run_dir, base) -> list[Path]:
    """``experiment=policy_improvement``: every (row, seed) job over the base run's steering."""
    from pipeline.rundir import atomic_write_json

    exp = cfg.experiment
    _check_jobs(exp)
    base.run("steer")

    rows = list(exp.rows) if exp.rows is not None else list(exp.methods)
    if not rows:
        raise UserError("experiment.rows is empty: give at least one row, e.g. 'experiment.rows=[nominal,robust]'")
    jobs = sweep(rows, list(exp.seeds))
    jobs_file = experiment_dir(run_dir.path, exp.name) / "jobs.json"
    status = _job_status(jobs_file)
    dirs = []
    for i, job in enumerate(jobs):
        method, seed = job[0].split("=", 1)[1], int(job[1].split("=", 1)[1])
        print(f"[{exp.name}] job {i + 1}/{len(jobs)}: {method}, policy.seed={seed} ({' '.join(exp.methods[method])})")
        status[f"{method}/seed{seed}"] = run_job(cfg, overrides, run_dir, method, seed,
                                                 force_label=cfg.force and seed == exp.seeds[0], echo=_echo)
        if status[f"{method}/seed{seed}"]["status"] == "done":
            dirs.append(job_dir(run_dir.path, exp.name, method, seed))
    atomic_write_json(jobs_file, status)
    base.run("report")
    failed = [k for k, v in status.items() if v["status"] == "failed" and v["row"] in rows]
    if failed:
        print(f"[{exp.name}] {len(failed)} of {len(status)} jobs failed ({', '.join(failed)}); the report lists why")
    return dirs


def design_dir(run_dir: Path, design: str) -> Path:
    """``<run_dir>/experiments/demo_design/<design>``: one design's demos, steering and jobs."""
    return experiment_dir(run_dir, "demo_design") / design


def run_demo_design(cfg, overrides: list[str], run_dir, base) -> list[Path]:
    """``experiment=demo_design``: the world model and critic trained once in the base run; per
    design (``experiment.designs``), its demos simulated, ingested and steered in
    ``experiments/demo_design/<design>/``, then every (row, seed) job there, as in
    ``policy_improvement`` (label in the row's folder, finetune and evaluate in the job's)."""
    from pipeline.compose import compose
    from pipeline.dag import Runner
    from pipeline.rundir import RunDir, atomic_write_json

    exp = cfg.experiment
    _check_jobs(exp)
    if not exp.designs:
        raise UserError("experiment.designs is empty: give at least one, e.g. experiment=demo_design")
    sim = run_dir.manifest("simulate")
    if sim is not None and "parts" not in sim:
        raise UserError(f"{run_dir.path}'s simulate stage predates per-dataset fingerprints, so every design would "
                        f"retrain the world model; run `pipeline run stage=simulate run_dir={run_dir.path} force=true` "
                        "once (the world model and critic then retrain once, here)")
    base.run("train_world_model")
    base.run("train_critic")
    rows = list(exp.rows) if exp.rows is not None else list(exp.methods)
    user = [o for o in overrides if override_key(o) not in SWEPT]
    jobs_file = experiment_dir(run_dir.path, exp.name) / "jobs.json"
    status = _job_status(jobs_file)
    dirs = []
    for d in (exp.run_designs if exp.run_designs is not None else list(exp.designs)):
        settings = exp.designs[d]
        ddir = RunDir(design_dir(run_dir.path, d))
        dover = [*user, *settings]
        dcfg = compose(dover)
        print(f"[demo_design] design {d}: {' '.join(settings)}")
        with ddir.lock(wait=True):  # its demos; the world model and critic are the base run's
            Runner(dcfg, ddir, shared=(run_dir,), echo=_echo).run("steer", force=cfg.force)
        for job in sweep(rows, list(exp.seeds)):
            method, seed = job[0].split("=", 1)[1], int(job[1].split("=", 1)[1])
            print(f"[demo_design] {d}: {method}, policy.seed={seed}")
            status[f"{d}/{method}/seed{seed}"] = run_job(dcfg, dover, ddir, method, seed, echo=_echo,
                                                         shared=(run_dir,), tag=d)
            if status[f"{d}/{method}/seed{seed}"]["status"] == "done":
                dirs.append(job_dir(ddir.path, exp.name, method, seed))
        atomic_write_json(jobs_file, status)
    base.run("report")
    return dirs


#: experiment=<name> -> the function that runs it; meta ``jobs``: it runs (row, seed) jobs whose
#: status is in ``experiments/<name>/jobs.json``; ``sweepable``: ``pipeline sweep`` can launch them;
#: ``designs``: its jobs run per design of the demos (``experiment.designs``)
EXPERIMENTS = Registry("experiment", "experiment")
EXPERIMENTS.register("detection", run_detection)
EXPERIMENTS.register("policy_improvement", run_policy_improvement, jobs=True, sweepable=True)
EXPERIMENTS.register("demo_design", run_demo_design, jobs=True, designs=True)
