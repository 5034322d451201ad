"""``pipeline-lerobot-train``: LeRobot's own ``lerobot-train`` with the labels' weights in loss and sampling.

Same arguments, same outputs (``checkpoints/<step>/{pretrained_model,training_state}``,
``train_config.json``, wandb), the same ``lerobot.scripts.lerobot_train.train()`` body; two
additions, both under ``--sample_weighting.*``:

- ``--sample_weighting.type=static --sample_weighting.weights_path=R/label/weights.parquet``
  [``--sample_weighting.fallback_weight=1.0``]: loss weights with the semantics of LeRobot's
  open PR #4222 (a parquet with ``index``, the dataset's global frame index, and ``weight``
  columns; frames the file does not name get ``fallback_weight``; each batch's weights are
  normalised to sum to the batch size, then lerobot's ``update_policy`` takes
  ``sum(w_i l_i) / sum(w_i)``). Served by :class:`StaticWeighter`, a
  :class:`pipeline.weighting.EpisodeWeighter`.
- ``--sample_weighting.loss=false`` keeps the loss lerobot's plain mean (the file then only
  drives the sampler).
- ``--sample_weighting.sampling=true`` (the default with ``type=static``): frames are drawn
  with replacement in proportion to the same weights, from one stream seeded by ``--seed``
  (:class:`pipeline.weighting.sampler.WeightedFrameSampler`). Every process regenerates the
  same stream and accelerate's batch sharding gives each its own batches of it (step ``s`` is
  stream positions ``[s B N, (s + 1) B N)``, rank ``r`` takes batch ``s N + r``); a
  ``--resume=true`` run continues at position ``step B N``.

Extension points. lerobot 0.6.1 has neither a registry for sample-weighting types
(``SampleWeightingConfig`` is one plain dataclass, ``make_sample_weighter`` a function with
``rabc`` / ``uniform`` hard-coded) nor one for the sampler (``train()`` builds
``EpisodeAwareSampler`` inline). So this is a small adapter: a config subclass that adds the
fields (:class:`StaticSampleWeightingConfig`, inside :class:`PipelineTrainConfig`), and, for the
duration of ``train()``, ``make_sample_weighter`` (``lerobot.utils.sample_weighting``) and
``EpisodeAwareSampler`` / ``compute_sampler_state`` (``lerobot.scripts.lerobot_train``) replaced
by versions that handle ``type=static`` and delegate everything else. Those names are
lerobot internals, so the adapter is pinned to the lerobot versions it is tested with
(:data:`TESTED_LEROBOT`) and refuses others with one line. Without ``type=static`` it is
exactly ``lerobot-train``.
"""

import contextlib
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TESTED_LEROBOT = ("0.6.1",)


def check_lerobot_version(version: str | None = None) -> None:
    """``SystemExit`` with one line unless the installed lerobot is one this adapter is tested with."""
    if version is None:
        import importlib.metadata

        version = importlib.metadata.version("lerobot")
    if version not in TESTED_LEROBOT:
        raise SystemExit(f"pipeline-lerobot-train: tested with lerobot {', '.join(TESTED_LEROBOT)} only, found "
                         f"lerobot {version}; install lerobot=={TESTED_LEROBOT[-1]} or use plain lerobot-train")


check_lerobot_version()

import torch
from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig
from lerobot.utils.sample_weighting import SampleWeightingConfig

from pipeline.weighting import EpisodeWeighter, check_weights
from pipeline.weighting.sampler import WeightedFrameSampler


class WeightingError(ValueError):
    """A weights file or ``--sample_weighting.*`` setting that cannot be used (one line)."""


@dataclass
class StaticSampleWeightingConfig(SampleWeightingConfig):
    """lerobot's ``SampleWeightingConfig`` plus the fields of ``type=static``."""

    # parquet with `index` (global frame index) and `weight` columns (e.g. <run_dir>/label/weights.parquet)
    weights_path: str | None = None
    # weight of the frames the file does not name
    fallback_weight: float = 1.0
    # type=static: also draw frames in proportion to their weight (false: lerobot's shuffled epochs)
    sampling: bool = True
    # type=static: weight the loss (false: the file only drives the sampler; the loss is lerobot's mean)
    loss: bool = True


@dataclass
class PipelineTrainConfig(TrainPipelineConfig):
    sample_weighting: StaticSampleWeightingConfig | None = None


# --- loss weights ------------------------------------------------------------------------------
def read_static_weights(path: str | Path):
    """The ``index`` / ``weight`` table of a weights parquet, checked (``ValueError``, one line)."""
    import pandas as pd

    try:
        df = pd.read_parquet(path)
    except (OSError, ValueError) as e:
        raise WeightingError(f"cannot read sample_weighting.weights_path={path}: {str(e).splitlines()[0]}") from None
    for col in ("index", "weight"):
        if col not in df.columns:
            raise WeightingError(f"{path} has no '{col}' column (expected index, weight)")
    try:
        check_weights(df["weight"], str(path))
    except ValueError as e:
        raise WeightingError(str(e)) from None
    if df["index"].duplicated().any():
        raise WeightingError(f"{path}: frame index {int(df['index'][df['index'].duplicated()].iloc[0])} appears twice")
    return df


class StaticWeighter(EpisodeWeighter):
    """``type=static`` (LeRobot PR #4222 semantics): the file's weight for each ``batch["index"]``,
    ``fallback_weight`` for frames it does not name, normalised to sum to the batch size (a batch
    of weight 0 only gets weights 0, so its loss is 0)."""

    def __init__(self, weights, fallback_weight: float = 1.0, device: torch.device | str = "cpu"):
        if "episode_index" not in weights.columns:  # PR #4222's files need only index and weight
            weights = weights.assign(episode_index=-1)
        super().__init__(weights, device)
        f = float(fallback_weight)
        if not math.isfinite(f) or f < 0:
            raise WeightingError(f"sample_weighting.fallback_weight must be a finite number >= 0, got {fallback_weight}")
        self.fallback = f
        self._stats["fallback_weight"] = f

    @classmethod
    def from_file(cls, path, fallback_weight: float = 1.0, device="cpu") -> "StaticWeighter":
        return cls(read_static_weights(path), fallback_weight, device)

    def raw_weights(self, index) -> torch.Tensor:
        """The unnormalised weight of each global frame index."""
        i = torch.as_tensor(index, device=self.device).long().reshape(-1) - self.offset
        inside = (i >= 0) & (i < len(self.table))
        w = torch.full(i.shape, self.fallback, dtype=torch.float32, device=self.device)
        w[inside] = self.table[i[inside]]
        return torch.nan_to_num(w, nan=self.fallback)

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        if "index" not in batch:
            raise KeyError("sample_weighting.type=static needs batch['index'] (the dataset's global frame index)")
        w = self.raw_weights(batch["index"])
        total = w.sum()
        norm = w * (len(w) / total) if total > 0 else w
        return norm, {"mean_weight": float(w.mean()), "type": "static"}


def make_static_weighter(config: StaticSampleWeightingConfig, device) -> StaticWeighter:
    if not config.weights_path:
        raise WeightingError("sample_weighting.type=static needs --sample_weighting.weights_path=<weights.parquet>")
    return StaticWeighter.from_file(config.weights_path, config.fallback_weight, device)


# --- weighted sampling -------------------------------------------------------------------------
class WeightedEpisodeSampler:
    """Drop-in for lerobot's ``EpisodeAwareSampler`` (same constructor arguments) drawing the
    same frames in proportion to ``weight_of(absolute frame indices)``.

    The frames are those ``EpisodeAwareSampler`` would use (``episode_indices_to_use``, drop
    first/last frames), in its unshuffled order; position ``k`` of the one global stream is
    :class:`WeightedFrameSampler` (seed ``seed``) position ``k``. An "epoch" (one ``__iter__``)
    is the next ``len(self)`` positions, a multiple of ``batch_size x num_processes`` so that
    accelerate's sharding never pads or cuts a step; :meth:`state_dict` is the stream position.
    """

    def __init__(self, dataset_from_indices, dataset_to_indices, episode_indices_to_use=None,
                 drop_n_first_frames: int = 0, drop_n_last_frames: int = 0, shuffle: bool = True, seed: int = 0,
                 absolute_to_relative_idx: dict[int, int] | None = None, *, weight_of, batch_size: int,
                 num_processes: int = 1):
        frm = np.asarray(dataset_from_indices, dtype=np.int64)
        to = np.asarray(dataset_to_indices, dtype=np.int64)
        used = np.ones(len(frm), dtype=bool)
        if episode_indices_to_use is not None:
            used[:] = False
            used[np.asarray(episode_indices_to_use, dtype=np.int64)] = True
        starts, stops = frm + int(drop_n_first_frames), to - int(drop_n_last_frames)
        used &= stops > starts
        if not used.any():
            raise ValueError("no frames left to sample (every episode filtered out or too short)")
        self.frames = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in zip(starts[used], stops[used])])
        self.weights = np.asarray(weight_of(self.frames), dtype=np.float64)
        try:
            check_weights(self.weights, "the sampled frames' weights")
        except ValueError as e:
            raise WeightingError(f"{e} (sample_weighting.sampling=true)") from None
        self.seed = int(seed)
        self.stream = WeightedFrameSampler(self.weights, batch_size, seed=self.seed)
        G = int(batch_size) * int(num_processes)
        self._len = math.ceil(len(self.frames) / G) * G
        self.position = 0
        self._to_relative = absolute_to_relative_idx

    def _index(self, positions: torch.Tensor) -> list[int]:
        absolute = self.frames[positions.numpy()]
        if self._to_relative is not None:
            return [self._to_relative[int(a)] for a in absolute]
        return absolute.tolist()

    def __iter__(self):
        start = self.position
        self.position += self._len
        return self._iter(start)

    def _iter(self, start: int):
        step = self.stream.block
        for pos in range(start, start + self._len, step):
            yield from self._index(self.stream.stream(pos, min(step, start + self._len - pos)))

    def __len__(self) -> int:
        return self._len

    def state_dict(self) -> dict:
        return {"position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.position = int(state["position"])


def weighted_sampler_state(step: int, num_frames: int, batch_size: int, num_processes: int) -> dict:
    """The replacement of lerobot's ``compute_sampler_state``: after ``step`` steps the stream is at
    position ``step x batch_size x num_processes`` (the checkpoint's batch size and process count);
    ``epoch`` / ``start_index`` (of ``num_frames`` = ``len(sampler)`` positions) for lerobot's log line."""
    position = int(step) * int(batch_size) * int(num_processes)
    epoch, start = divmod(position, int(num_frames))
    return {"position": position, "epoch": epoch, "start_index": start}


# --- the adapter -------------------------------------------------------------------------------
def _is_static(cfg) -> bool:
    sw = cfg.sample_weighting
    if sw is None:
        return False
    if sw.type != "static":
        if getattr(sw, "weights_path", None):
            raise WeightingError(f"--sample_weighting.weights_path is for --sample_weighting.type=static, not '{sw.type}'")
        return False
    return True


@contextlib.contextmanager
def extensions(cfg: PipelineTrainConfig):
    """lerobot's factories, replaced for the duration of ``train()`` where ``type=static`` needs it."""
    import lerobot.scripts.lerobot_train as lt
    import lerobot.utils.sample_weighting as sw_mod

    if not _is_static(cfg):
        yield
        return
    sw = cfg.sample_weighting
    if cfg.job.is_remote:
        raise WeightingError("sample_weighting.type=static runs locally only (the remote job would run plain lerobot-train)")
    if sw.sampling and cfg.dataset.streaming:
        raise WeightingError("sample_weighting.sampling=true needs a map-style dataset; with --dataset.streaming=true "
                         "pass --sample_weighting.sampling=false (loss weights only)")
    table = StaticWeighter.from_file(sw.weights_path, sw.fallback_weight) if sw.weights_path else None
    original_make, original_sampler, original_state = (sw_mod.make_sample_weighter, lt.EpisodeAwareSampler,
                                                       lt.compute_sampler_state)

    def make_sample_weighter(config, policy, device, dataset_root=None, dataset_repo_id=None):
        if config is not None and config.type == "static":
            return make_static_weighter(config, device) if config.loss else None
        return original_make(config, policy, device, dataset_root=dataset_root, dataset_repo_id=dataset_repo_id)

    def sampler(*args, **kwargs):
        from accelerate import PartialState

        return WeightedEpisodeSampler(*args, **kwargs, weight_of=lambda f: table.raw_weights(f).cpu().numpy(),
                                      batch_size=cfg.batch_size, num_processes=PartialState().num_processes)

    sw_mod.make_sample_weighter = make_sample_weighter
    if sw.sampling:
        if table is None:
            raise WeightingError("sample_weighting.type=static needs --sample_weighting.weights_path=<weights.parquet>")
        lt.EpisodeAwareSampler, lt.compute_sampler_state = sampler, weighted_sampler_state
    try:
        yield
    finally:
        sw_mod.make_sample_weighter = original_make
        lt.EpisodeAwareSampler, lt.compute_sampler_state = original_sampler, original_state


@parser.wrap()
def train(cfg: PipelineTrainConfig, accelerator=None):
    """lerobot's ``train()`` (its undecorated body) on a :class:`PipelineTrainConfig`."""
    import lerobot.scripts.lerobot_train as lt

    try:
        with extensions(cfg):
            return lt.train.__wrapped__(cfg, accelerator)
    except WeightingError as e:
        raise SystemExit(f"pipeline-lerobot-train: {str(e).splitlines()[0]}") from None


# --- stage=finetune policy.trainer=lerobot ------------------------------------------------------
def stage_config(pc, weighting, log, *, dataset_root, repo_id: str, weights_path, output_dir, seed: int,
                 batch_size: int, device: str, job_name: str) -> PipelineTrainConfig:
    """The ``lerobot-train`` config of a ``stage=finetune policy.trainer=lerobot`` run: the
    policy of :func:`pipeline.policies.lerobot_vla.make_config`, the run's dataset, the labels'
    weights as ``type=static`` (``weighting.loss`` / ``weighting.sampling``; neither: no
    weighter, plain lerobot-train), ``batch_size`` per process, a checkpoint every
    ``policy.checkpoint_every`` steps and wandb as ``log.wandb`` says. ``WeightingError`` (one
    line) for settings lerobot-train does not have."""
    from lerobot.configs.default import DatasetConfig, WandBConfig

    from pipeline.policies.lerobot_vla import make_config

    if pc.loss_normalization != "weight_sum":
        raise WeightingError(f"policy.loss_normalization={pc.loss_normalization}: lerobot-train normalises by the "
                             "batch's weight sum; use policy.loss_normalization=weight_sum or policy.trainer=pipeline")
    if int(pc.grad_accumulation) != 1:
        raise WeightingError(f"policy.grad_accumulation={pc.grad_accumulation}: lerobot-train "
                             f"{TESTED_LEROBOT[-1]} has no gradient accumulation; use policy.trainer=pipeline")
    policy = make_config(pc, device)
    policy.push_to_hub = False
    sw = None
    if weighting.loss or weighting.sampling:
        sw = StaticSampleWeightingConfig(type="static", weights_path=str(weights_path), loss=bool(weighting.loss),
                                         sampling=bool(weighting.sampling))
    wandb = WandBConfig(enable=log.wandb != "disabled", project=log.project, entity=log.entity,
                        mode=None if log.wandb == "disabled" else log.wandb, disable_artifact=True)
    return PipelineTrainConfig(
        dataset=DatasetConfig(repo_id=repo_id, root=str(dataset_root)), policy=policy, output_dir=Path(output_dir),
        job_name=job_name, seed=int(seed), batch_size=int(batch_size), steps=int(pc.steps),
        save_freq=int(pc.checkpoint_every), log_freq=max(1, min(200, int(pc.steps) // 10)),
        num_workers=int(pc.num_workers), persistent_workers=int(pc.num_workers) > 0, wandb=wandb,
        sample_weighting=sw)


def _accelerator(precision: str, device: str):
    """lerobot-train's own Accelerator, except that ``end_training`` leaves the process group to
    the pipeline's runner (it joined it, and its stages after this one still use it)."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    class RunnerAccelerator(Accelerator):
        def end_training(self):
            for tracker in self.trackers:
                tracker.finish()

    return RunnerAccelerator(step_scheduler_with_optimizer=False,
                             mixed_precision={"bf16": "bf16", "fp32": "no"}[precision],
                             kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
                             cpu=device == "cpu")


def restore_unit_dims(batch: dict, policy_config) -> dict:
    """``LeRobotDataset`` stores a feature of shape ``(1,)`` as a scalar column, so its batches
    come out as ``(B,)`` (``(B, chunk)`` for an action chunk); pi0 / pi05 / smolvla read the
    last dimension as the feature's. Put it back, in place (the embedded task's action is one
    steering rate)."""
    features = {**policy_config.input_features, **policy_config.output_features}
    for key, feature in features.items():
        value = batch.get(key)
        if torch.is_tensor(value) and tuple(feature.shape) == (1,):
            chunked = key == "action" and getattr(policy_config, "action_delta_indices", None)
            if value.ndim == (2 if chunked else 1):
                batch[key] = value.unsqueeze(-1)
    return batch


def run_stage(cfg: PipelineTrainConfig, pc, resume_from: Path | None, history_file: Path | None = None) -> None:
    """``lerobot-train`` on ``cfg`` in this process (every rank of a distributed run calls it),
    continuing from the checkpoint folder ``resume_from`` when given (what ``--resume=true
    --config_path=<it>/pretrained_model/train_config.json`` does); pi0 / pi05's
    ``policy.sizes`` and ``policy.tokenizer`` apply while it builds. Each step appends its
    ``(step, name, value)`` rows of ``loss`` (the mean over the processes), ``grad_norm`` and
    ``lr`` to ``history_file`` (JSON lines) when given, so a killed run keeps them."""
    import json

    import lerobot.scripts.lerobot_train as lt

    from pipeline.policies.lerobot_vla import model_sizes, tokenizer_path

    original = lt.update_policy

    def update_policy(train_metrics, policy, batch, *args, **kwargs):
        restore_unit_dims(batch, cfg.policy)
        out = original(train_metrics, policy, batch, *args, **kwargs)
        loss = torch.tensor([float(out[0].loss.val)], dtype=torch.float64)
        if torch.distributed.is_initialized():  # every rank steps together: the mean over the processes
            torch.distributed.all_reduce(loss)
            loss /= torch.distributed.get_world_size()
        step = int(train_metrics.steps) + 1
        rows = [(step, "loss", float(loss)), (step, "grad_norm", float(out[0].grad_norm.val)),
                (step, "lr", float(out[0].lr.val))]
        if history_file is not None:
            with open(history_file, "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
        return out

    argv = [sys.argv[0]]
    if resume_from is not None:
        cfg.resume = True
        argv.append(f"--config_path={Path(resume_from) / 'pretrained_model' / 'train_config.json'}")
        cfg.optimizer, cfg.scheduler = cfg.policy.get_optimizer_preset(), cfg.policy.get_scheduler_preset()
    saved, sys.argv = sys.argv, argv  # validate() reads --config_path (and --policy.path) from the command line
    lt.update_policy = update_policy
    try:
        with extensions(cfg), model_sizes(pc.type, pc.sizes), tokenizer_path(pc.type, pc.tokenizer):
            lt.train.__wrapped__(cfg, _accelerator(pc.precision, cfg.policy.device))
    finally:
        sys.argv, lt.update_policy = saved, original


def main(argv: list[str] | None = None):
    """The ``pipeline-lerobot-train`` console script (``argv``: in-process calls, tests)."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    if argv is None:
        return train()
    saved, sys.argv = sys.argv, [sys.argv[0], *argv]
    try:
        return train()
    finally:
        sys.argv = saved


if __name__ == "__main__":
    main()
