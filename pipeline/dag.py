"""The stage DAG: which stages exist, what each needs, and running them with reuse.

``pipeline run stage=X`` runs X after whatever upstream output is missing or stale. A
stage is reused when its manifest is complete, the config it depends on hashes the
same and its inputs (upstream run ids, external dataset fingerprints) are unchanged;
``force=true`` reruns the selected stage.
"""

from __future__ import annotations

import logging
import platform
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pipeline.data import is_simulated_dataset
from pipeline.errors import UserError
from pipeline.registry import Registry
from pipeline.rundir import MANIFEST, RunDir, atomic_write_json, config_hash, list_outputs, tree_fingerprint

log = logging.getLogger("pipeline")


@dataclass(frozen=True)
class StageSpec:
    """One stage of the DAG.

    Args:
        name: the ``stage=`` value.
        summary: one line on what it does (``pipeline stages``).
        module: ``stages.<module>`` implementing ``run(cfg, ctx) -> dict``; None: not built yet.
        upstream: stages whose outputs it reads, as a function of the config.
        config_keys: config sections (dotted paths allowed) that change its output (hashed).
        external: folders outside the run directory it reads (fingerprinted).
        issue: where an unbuilt stage is planned.
        always: rerun on every request (cheap stages that read whatever the run holds: report).
        distributed: whether it runs on every process of a multi-process run and splits its
            work (a bool, or a function of the config); otherwise rank 0 runs it while the other
            ranks wait.
        parts: its outputs' independent parts, each with the config keys that alone decide it
            (``simulate``: ``wm_train``, ``demos``, ``detection_eval``, drawn from independent
            random streams). The manifest records a fingerprint of each (``parts``).
        reads: the parts of an upstream stage it reads (``{"simulate": ("wm_train",)}``), as a
            function of the config; an upstream not named, or one whose manifest has no parts
            (written before parts existed), is an input as a whole (its run id). So the world
            model, which reads ``wm_train``, is reused when only the demos change.
    """

    name: str
    summary: str
    module: str | None
    upstream: Callable[[Any], list[str]]
    config_keys: tuple[str, ...] = ()
    external: Callable[[Any], dict[str, str]] = lambda cfg: {}
    issue: str = ""
    always: bool = False
    distributed: bool | Callable[[Any], bool] = False
    parts: dict[str, tuple[str, ...]] = field(default_factory=dict)
    reads: Callable[[Any], dict[str, tuple[str, ...]]] = lambda cfg: {}

    @property
    def built(self) -> bool:
        return self.module is not None


def _dataset_external(cfg) -> dict[str, str]:
    return {} if cfg.dataset.root is None else {"dataset": cfg.dataset.root}


def _label_external(cfg) -> dict[str, str]:
    """A reviewer's ``label.overrides`` file: editing it relabels (its content is fingerprinted)."""
    return {} if cfg.label.overrides is None else {"overrides": cfg.label.overrides}


def _critic_upstream(cfg) -> list[str]:
    """A pretrained critic needs nothing upstream; a trained one the simulator's frames, and the
    world model's reconstructions too when it learns from them and the world model makes them
    (:data:`pipeline.critics.CRITICS`, :data:`pipeline.world_models.WORLD_MODELS`)."""
    from pipeline.critics import CRITICS
    from pipeline.world_models import WORLD_MODELS

    critic = CRITICS.get(cfg.critic.name)
    if critic.setting("pretrained", cfg, False):
        return []
    uses_wm = (critic.setting("learns_from_reconstructions", cfg, False)
               and WORLD_MODELS.get(cfg.world_model.name).setting("reconstructs", cfg, False))
    return ["simulate", "train_world_model"] if uses_wm else ["simulate"]


def _wm_upstream(cfg) -> list[str]:
    """What the world model's training reads: the embedded model the simulator's wm_train,
    Ctrl-World the ingested dataset (its pose percentiles)."""
    from pipeline.world_models import WORLD_MODELS

    return list(WORLD_MODELS.get(cfg.world_model.name).setting("upstream", cfg, ()))


def _wm_reads(cfg) -> dict[str, tuple[str, ...]]:
    """The parts of upstream output the world model's training reads (registry meta ``reads``;
    none named: all of it)."""
    from pipeline.world_models import WORLD_MODELS

    return dict(WORLD_MODELS.get(cfg.world_model.name).setting("reads", cfg, {}))


def _critic_reads(cfg) -> dict[str, tuple[str, ...]]:
    """The same for the critic's training."""
    from pipeline.critics import CRITICS

    return dict(CRITICS.get(cfg.critic.name).setting("reads", cfg, {}))


def _simulate_parts() -> dict[str, tuple[str, ...]]:
    from pipeline.config import DEMO_SETTINGS

    sim = ("sim", "seed")
    return {
        "wm_train": (*sim, "simulate.wm_train_episodes", "simulate.wm_train_horizon", "simulate.wm_train_task_starts",
                     "simulate.wm_train_saturated", "simulate.wm_train_exit_frames"),
        "demos": (*sim, *(f"simulate.{k}" for k in DEMO_SETTINGS), "simulate.mc_samples"),
        "detection_eval": (*sim, "simulate.detection_pairs", "simulate.detection_horizon", "simulate.mc_samples"),
    }


SIMULATE_PARTS = _simulate_parts()


def _wm_distributed(cfg) -> bool:
    """Whether the world model's ``fit`` runs on every process (Ctrl-World fine-tuning)."""
    from pipeline.world_models import WORLD_MODELS

    return bool(WORLD_MODELS.get(cfg.world_model.name).setting("distributed", cfg, False))


def _always(*names: str) -> Callable[[Any], list[str]]:
    return lambda cfg: list(names)


STAGES = Registry("stage", "stage", hint="`pipeline stages` lists them")
"""The stages, each registered once under its ``stage=`` name with its :class:`StageSpec` (``meta["spec"]``);
its target is the stage's ``run(cfg, ctx)``."""


def register_stage(spec: StageSpec) -> None:
    """Register a stage: ``stage=<spec.name>`` then runs ``stages.<spec.module>:run`` (no target
    while the stage is not built: :meth:`Runner.run` refuses it)."""
    STAGES.register(spec.name, f"stages.{spec.module}:run" if spec.built else None, spec=spec)


for _spec in [
    StageSpec("simulate", "write the naughty-Dubins LeRobot datasets: wm_train, demos, detection_eval",
              "simulate", _always(), ("sim", "simulate", "seed"), parts=SIMULATE_PARTS),
    StageSpec("ingest", "validate a LeRobot v3.0 dataset against its data card; write the episode manifest",
              "ingest", lambda cfg: ["simulate"] if is_simulated_dataset(cfg) else [],
              ("dataset", "world_model.window"), _dataset_external, reads=lambda cfg: {"simulate": ("demos",)}),
    StageSpec("train_world_model", "train (or fine-tune) the action-conditioned video world model",
              "train_world_model", _wm_upstream, ("sim", "world_model", "seed"), distributed=_wm_distributed,
              reads=_wm_reads),
    StageSpec("train_critic", "train the failure critic (embedded safety-margin head) or prepare a pretrained one",
              "train_critic", _critic_upstream, ("sim", "critic", "seed"), reads=_critic_reads),
    StageSpec("steer", "steer each demo's imagination toward failure by optimising the initial noise",
              "steer", _always("ingest", "train_world_model", "train_critic"),
              ("world_model", "critic", "steering", "seed"), distributed=True),
    StageSpec("label", "label demos robust (1.0) / risky (0.1) from steered imaginations; write weights",
              "label", _always("ingest", "steer"), ("dataset", "weighting"), _label_external),
    StageSpec("finetune", "fine-tune the flow-matching policy with the weights in loss and sampling",
              "finetune", _always("ingest", "label"), ("policy", "weighting", "seed"), distributed=True),
    StageSpec("evaluate", "closed-loop rollouts of the fine-tuned policy in the true dynamics",
              "evaluate", _always("finetune"), ("sim", "evaluate", "dataset")),
    StageSpec("report", "report.md, report.html and summary.json of the run or experiment",
              "report", lambda cfg: [] if cfg.experiment.name else ["evaluate"], ("experiment", "evaluate"),
              always=True),
    StageSpec("detect", "the paper's failure-detection experiment (TPR/TNR on detection_eval)",
              "detect", _always("simulate", "train_world_model", "train_critic"),
              ("world_model", "critic", "steering", "detect", "seed"), distributed=True,
              reads=lambda cfg: {"simulate": ("wm_train", "detection_eval")}),
]:
    register_stage(_spec)

# DAG order for `pipeline run` with no stage (detect is an experiment of its own).
PIPELINE_ORDER = ["simulate", "ingest", "train_world_model", "train_critic", "steer", "label", "finetune",
                  "evaluate", "report"]


def get_stage(name: str) -> StageSpec:
    """The registered stage ``name``; an unknown name stops with one line and a did-you-mean."""
    return STAGES.get(name).meta["spec"]


def _plain(obj: Any) -> Any:
    """A config section as a dict, without the options added at their default (see
    :func:`pipeline.fields.added_option`)."""
    if is_dataclass(obj):
        out = asdict(obj)
        _drop_added_at_default(obj, out)
        return out
    return obj


def _drop_added_at_default(obj: Any, out: dict) -> None:
    from dataclasses import fields

    from pipeline.fields import NEW_OPTION

    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.metadata.get(NEW_OPTION) and value == f.default:
            del out[f.name]
        elif is_dataclass(value) and isinstance(out.get(f.name), dict):
            _drop_added_at_default(value, out[f.name])


def stage_config(spec: StageSpec, cfg) -> dict[str, Any]:
    """The part of the config a stage depends on; keys may be dotted (``world_model.window``)."""
    return config_subset(spec.config_keys, cfg)


def part_fingerprints(spec: StageSpec, cfg) -> dict[str, str]:
    """A fingerprint of each of the stage's output parts: the hash of the config keys that decide it."""
    return {part: config_hash({"stage": spec.name, "part": part, "config": config_subset(keys, cfg)})
            for part, keys in spec.parts.items()}


def config_subset(keys: tuple[str, ...], cfg) -> dict[str, Any]:
    out = {}
    for key in keys:
        value = cfg
        for part in key.split("."):
            value = getattr(value, part)
        out[key] = _plain(value)
    return out


@dataclass
class StageContext:
    """What a stage's ``run(cfg, ctx)`` gets.

    Args:
        out: the folder to write outputs into (a temporary folder until the stage ends).
        run_dir: the run directory.
        inputs: finished upstream stage folders by stage name.
    """

    name: str
    out: Path
    run_dir: RunDir
    inputs: dict[str, Path] = field(default_factory=dict)
    work: Path | None = None
    dist: Any = None
    locate: Callable[[str], Path | None] | None = None

    def stage_dir(self, name: str) -> Path | None:
        """The folder of finished stage ``name`` (this run directory's or a shared one's), or None."""
        if self.locate is not None:
            return self.locate(name)
        d = self.run_dir.stage_dir(name)
        return d if d.exists() else None

    @property
    def resume_dir(self) -> Path:
        """A folder that survives a crash or kill of this stage (checkpoints); removed on success."""
        assert self.work is not None
        self.work.mkdir(parents=True, exist_ok=True)
        return self.work


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("pipeline-stressdream", "lerobot", "torch", "numpy", "hydra-core", "omegaconf", "gymnasium"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


class Runner:
    """Runs stages of one run directory, each at most once per invocation.

    ``shared``: other run directories (read only) whose finished stages are reused when
    their config hash and inputs match this run's: an experiment's jobs share the base
    run's world model, critic and steering this way. What is not found is computed here.
    """

    def __init__(self, cfg, run_dir: RunDir, echo: Callable[[str], None] = print, dist=None,
                 shared: tuple[RunDir, ...] = ()):
        from pipeline.distributed import Dist

        self.cfg = cfg
        self.run_dir = run_dir
        self.shared = tuple(shared)
        self.dist = dist or Dist()
        self.echo = echo if self.dist.is_main else (lambda msg: None)
        self._done: dict[str, dict[str, Any]] = {}
        self._where: dict[str, RunDir] = {}

    def locate(self, name: str) -> Path | None:
        """Folder of a stage finished in this invocation, else of a complete one here or in ``shared``."""
        if name in self._where:
            return self._where[name].stage_dir(name)
        for rd in (self.run_dir, *self.shared):
            if rd.manifest(name) is not None:
                return rd.stage_dir(name)
        return None

    def _inputs(self, spec: StageSpec) -> tuple[dict[str, Any], dict[str, Path]]:
        fingerprints: dict[str, Any] = {}
        folders: dict[str, Path] = {}
        reads = spec.reads(self.cfg)
        for up in spec.upstream(self.cfg):
            m = self._done[up]
            wanted, have = reads.get(up), m.get("parts") or {}
            if wanted and all(p in have for p in wanted):  # only these parts of it: their fingerprints
                fingerprints[f"stage:{up}"] = {"parts": {p: have[p] for p in wanted}}
            else:
                fingerprints[f"stage:{up}"] = m["run_id"]
            folders[up] = self._where[up].stage_dir(up)
        for key, path in spec.external(self.cfg).items():
            p = Path(path).expanduser()
            fingerprints[f"external:{key}"] = {"path": str(p.resolve()), "fingerprint": tree_fingerprint(p) if p.exists() else None}
        return fingerprints, folders

    def status(self, name: str) -> str:
        spec = get_stage(name)
        if not spec.built:
            return f"not built yet ({spec.issue})"
        m = self.run_dir.manifest(name)
        if m is None:
            return "missing"
        if m.get("config_hash") != config_hash(stage_config(spec, self.cfg)):
            return "done (other config than given)"
        return "done"

    def run(self, name: str, force: bool = False) -> dict[str, Any]:
        if name in self._done:
            return self._done[name]
        spec = get_stage(name)
        if not spec.built:
            raise UserError(
                f"stage '{name}' is not built yet ({spec.issue}); built stages: "
                + ", ".join(s for s in STAGES.names() if get_stage(s).built)
            )
        for up in spec.upstream(self.cfg):
            self.run(up)
        inputs, folders = self._inputs(spec)
        cfg_part = stage_config(spec, self.cfg)
        chash = config_hash(cfg_part)
        old = self.run_dir.manifest(name) if self.dist.is_main else None
        reuse = (not force and not spec.always and old is not None and old.get("config_hash") == chash
                 and old.get("inputs") == inputs)
        if self.dist.broadcast(reuse):
            self.echo(f"[{name}] reused: inputs and config unchanged ({self.run_dir.stage_dir(name)})")
            self._done[name] = old if self.dist.is_main else self.run_dir.manifest(name)
            self._where[name] = self.run_dir
            return self._done[name]
        if not force and not spec.always:
            for rd in self.shared:
                m = rd.manifest(name)
                if m is not None and m.get("config_hash") == chash and m.get("inputs") == inputs:
                    self.echo(f"[{name}] reused from {rd.stage_dir(name)}")
                    self._done[name], self._where[name] = m, rd
                    return m

        stage_run = STAGES.get(name).load()  # the stage's run(cfg, ctx)
        flag = spec.distributed  # a bool, or a function of the config
        distributed = bool(flag(self.cfg) if callable(flag) else flag) and self.dist.enabled
        if not self.dist.is_main and not distributed:  # rank 0 runs it; wait for its manifest
            self.dist.barrier()
            self._done[name] = self.run_dir.manifest(name)
            self._where[name] = self.run_dir
            return self._done[name]
        # checkpoints of an interrupted attempt with the same config and inputs are resumed
        work_root = self.run_dir.path / f".{name}.resume"
        work = work_root / config_hash({"config": chash, "inputs": inputs})[:16]
        if self.dist.is_main:
            tmp = self.run_dir.new_tmp(name)
            if work_root.exists():
                for other in work_root.iterdir():
                    if other != work:
                        shutil.rmtree(other, ignore_errors=True)
        else:
            tmp = work / f"rank{self.dist.rank}-scratch"
            tmp.mkdir(parents=True, exist_ok=True)
        if distributed:
            self.dist.barrier()  # the resume folder is settled before any rank writes into it
        ctx = StageContext(name=name, out=tmp, run_dir=self.run_dir, inputs=folders, work=work, dist=self.dist,
                           locate=self.locate)
        if not self.dist.is_main:
            try:
                stage_run(self.cfg, ctx)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
            self.dist.barrier()  # rank 0 has committed
            self._done[name] = self.run_dir.manifest(name)
            self._where[name] = self.run_dir
            return self._done[name]
        self.echo(f"[{name}] running: {spec.summary}")
        started = datetime.now(timezone.utc)
        t0 = time.perf_counter()
        try:
            result = stage_run(self.cfg, ctx) or {}
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        manifest = {
            "stage": name,
            "status": "complete",
            "run_id": uuid.uuid4().hex,
            "config": cfg_part,
            "config_hash": chash,
            "inputs": inputs,
            **({"parts": part_fingerprints(spec, self.cfg)} if spec.parts else {}),
            "outputs": list_outputs(tmp),
            "result": result,
            "versions": _versions(),
            "started_at": started.isoformat(),
            "wall_time_s": round(time.perf_counter() - t0, 3),
        }
        try:  # a full disk here leaves no half stage: the resume folder keeps the checkpoints
            atomic_write_json(tmp / MANIFEST, manifest)
            final = self.run_dir.commit(name, tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        shutil.rmtree(work_root, ignore_errors=True)
        self.echo(f"[{name}] done in {manifest['wall_time_s']:.1f}s -> {final}")
        self._done[name] = manifest
        self._where[name] = self.run_dir
        self.dist.barrier()  # the other ranks read the manifest
        return manifest
