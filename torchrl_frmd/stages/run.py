"""One entry point for every method: :func:`run_stage` (dataset -> builder -> evaluator -> engine -> run).

The CLI (``frmd train-teacher``, ``frmd distill``, ``frmd train-dp``, ``frmd train STAGE``), the benchmark
suite and the examples all train through it, so the sequence is written once::

    stage = registry.get_stage(name)                      # once, at the entry point; then the object
    torch.manual_seed(cfg.seed)                            # identical model init on every rank
    horizon, frame_stack = stage.data_windows(cfg, **inputs)  # the stage says which windows it trains on
    dataset = DemoDataset(data, horizon, frame_stack, ...) # this rank's shard; dataset.info
    setup = stage.build(dataset, cfg, **inputs)            # loss, model, target updater, policy factory
    evaluate = rollout_evaluator(setup.policy_factory, ...) # validation-seed rollouts for best.pt
    evaluate = heldout_evaluator(evaluate, setup.loss_factory, ...)  # + the held-out loss (cfg.heldout_data)
    Engine(setup..., kind=stage.kind).run(resume)
"""

from __future__ import annotations

import os
import pathlib
import warnings

import torch

from torchrl_frmd.checkpoint import CHECKPOINT_DIR, resolve_checkpoint
from torchrl_frmd.data.augment import RandomShift
from torchrl_frmd.data.dataset import DemoDataset
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.engine import Engine, TrainResult
from torchrl_frmd.engine.distributed import current_dist
from torchrl_frmd.engine.state import check_continuation, check_run_dir
from torchrl_frmd.evaluation.rollout import rollout_evaluator
from torchrl_frmd.losses import fixed_noise_loss
from torchrl_frmd.presets import TrainConfig, check_finite_config
from torchrl_frmd.registry import get_stage
from torchrl_frmd.tasks import HELDOUT_SEED_BASE
from torchrl_frmd.stages.base import Stage, TrainingSetup

__all__ = ["run_stage", "finish_stage", "build_engine", "BatchTooLargeError", "checkpoint_metadata",
           "build_stage", "heldout_evaluator"]


def checkpoint_metadata(dataset) -> dict:
    """The ``metadata`` a checkpoint stores for a dataset: its ``metadata`` with the dims resolved (from the
    normaliser when the metadata lacks them) and without the normaliser (stored once, as ``normalizer``)."""
    md = dict(getattr(dataset, "metadata", {}) or {})
    info = DatasetInfo.of(dataset)
    md["obs_dim"] = md.get("obs_dim") or info.obs_dim
    md["action_dim"] = md.get("action_dim") or info.action_dim
    md["obs_mode"] = info.obs_mode  # what the windows (and so the model) read, e.g. no pixels when left out
    md.pop("normalizer", None)
    return md


def heldout_evaluator(evaluate, loss_factory, dataset: DemoDataset, cfg: TrainConfig):
    """``evaluate`` (the rollouts) plus the held-out loss: the stage's training loss (``loss_factory``) of the
    evaluated (EMA) model on fixed windows of ``cfg.heldout_data`` and on as many fixed training windows, at the
    same noise draws (:func:`~torchrl_frmd.losses.fixed_noise_loss`), logged as ``heldout_loss`` and
    ``train_loss``. The demos must be another sample of the same task: the held-out dataset is checked here,
    before any training, against the training one (the same task, dims, observations and controller; other
    demo seeds; not the same data).

    Raises:
        ValueError: the stage has no loss to report (``loss_factory`` is ``None``), evaluation is off, or the
            held-out demos do not fit (the message names what differs). DatasetError: not a dataset.
    """
    where = f"--heldout-data {cfg.heldout_data}"
    if loss_factory is None:
        raise ValueError(f"{where}: this stage has no training loss to measure on held-out demos (the teacher and "
                         "Diffusion Policy stages have one)")
    if evaluate is None:
        raise ValueError(f"{where}: the held-out loss is logged at the evaluations, which are off "
                         "(--eval-episodes 0); set --eval-episodes")
    held = DemoDataset(cfg.heldout_data, horizon=dataset.horizon, frame_stack=dataset.frame_stack,
                       normalizer=dataset.normalizer, use_pixels=dataset.use_pixels)
    differ = [f"{k}: {v} (training) vs {getattr(held.info, k)}" for k, v in vars(dataset.info).items()
              if getattr(held.info, k) != v]
    if differ:
        raise ValueError(f"{where} is not a sample of the training demos' task: " + "; ".join(differ))
    checksum = (dataset.metadata.get("checksum") or {}).get("data")
    if checksum is not None and checksum == (held.metadata.get("checksum") or {}).get("data"):
        raise ValueError(f"{where} holds the training demos themselves; collect others, e.g. frmd collect "
                         f"--task {dataset.info.task} --seed-base {HELDOUT_SEED_BASE}")
    seeds = [set(d.raw["episode_seed"].unique().tolist()) - {-1} if "episode_seed" in d.raw.keys() else set()
             for d in (dataset, held)]  # -1: an imported episode of unknown seed
    shared = sorted(seeds[0] & seeds[1])
    if shared:
        raise ValueError(f"{where} shares {len(shared)} demo seeds with the training demos (e.g. {shared[:3]}): "
                         "its loss would not be held out; collect it with another --seed-base")
    sets = {"train_loss": dataset.fixed_windows(cfg.heldout_windows, seed=cfg.seed),
            "heldout_loss": held.fixed_windows(cfg.heldout_windows, seed=cfg.seed)}

    def evaluate_with_heldout(model, step: int) -> dict:
        metrics = dict(evaluate(model, step))
        loss = loss_factory(model)
        for name, windows in sets.items():
            metrics[name] = fixed_noise_loss(loss, windows, seed=cfg.seed)
        return metrics

    return evaluate_with_heldout


def _resolve(stage: Stage | str) -> Stage:
    return stage if isinstance(stage, Stage) else get_stage(stage)


def _resolve_config(stage: Stage, cfg: TrainConfig | str | None) -> TrainConfig:
    """The stage's config: ``cfg`` itself, or the preset it names (default ``"cpu-small"``)."""
    return stage.preset(cfg or "cpu-small") if cfg is None or isinstance(cfg, str) else cfg


def _check_inputs(stage: Stage, cfg: TrainConfig, inputs: dict) -> None:
    if not isinstance(cfg, stage.config):
        raise TypeError(f"stage {stage.name!r} trains from a {stage.config.__name__}, got a {type(cfg).__name__}")
    missing = [i for i in stage.inputs if inputs.get(i) is None]
    unknown = sorted(set(inputs) - set(stage.inputs))
    if missing or unknown:
        raise ValueError(f"stage {stage.name!r} needs the inputs {list(stage.inputs)} (checkpoint paths); missing "
                         f"{missing}, unknown {unknown}")


def build_stage(stage: Stage | str, dataset, cfg: TrainConfig, **inputs) -> TrainingSetup:
    """``stage.build(dataset, cfg, **inputs)`` (a :class:`Stage` or a registered name), checking the config
    class and the named inputs."""
    stage = _resolve(stage)
    _check_inputs(stage, cfg, inputs)
    return TrainingSetup(*stage.build(dataset, cfg, **inputs))


class BatchTooLargeError(ValueError):
    """``batch_size`` exceeds the training windows of this rank's shard (each batch would repeat windows)."""


def build_engine(stage: Stage | str, data: str | os.PathLike, out: str | os.PathLike,
                 cfg: TrainConfig | str | None = None, *, allow_large_batch: bool = True, allow_partial: bool = False,
                 **inputs) -> Engine:
    """Everything of :func:`run_stage` before the loop: seed, dataset, builder, evaluator, ``Engine`` (not run).

    ``allow_partial``: train on an interrupted or short collection (refused by default,
    :func:`~torchrl_frmd.data.checks.check_complete`).

    Raises:
        FileExistsError: ``out`` is neither new nor a run this project wrote, or is (inside) the dataset
            (:func:`~torchrl_frmd.engine.state.check_run_dir`), checked before anything is loaded.
        DatasetError: evaluation is on (``cfg.eval_episodes > 0``) but the dataset's task cannot be rolled out
            (none, unknown, or not fitting the data: :meth:`~torchrl_frmd.data.dataset.DemoDataset.task_spec`).
        BatchTooLargeError: ``allow_large_batch=False`` and ``cfg.batch_size`` exceeds this rank's windows.
    """
    stage = _resolve(stage)
    cfg = _resolve_config(stage, cfg)
    check_finite_config(cfg)
    _check_inputs(stage, cfg, inputs)
    check_run_dir(out, data)  # before any work: a new directory or a run this project wrote, never the dataset
    ctx = current_dist()
    if cfg.num_threads > 0:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        if cfg.num_threads > cores:  # legal, but the threads contend for the cores and each step gets slower
            warnings.warn(f"num_threads {cfg.num_threads} exceeds the {cores} cores this process may use: the "
                          "threads share them and a step gets slower, not faster", stacklevel=2)
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)  # identical model init on every rank (and for every caller)
    horizon, frame_stack = stage.data_windows(cfg, **inputs)
    dataset = DemoDataset(data, batch_size=cfg.batch_size, horizon=horizon, frame_stack=frame_stack, rank=ctx.rank,
                          world_size=ctx.world_size, seed=cfg.seed, allow_partial=allow_partial)
    if cfg.crop_pad:  # training-time image augmentation (the evaluation env never sees it)
        dataset.info.check(cfg)  # names crop_pad when the dataset has no images
        dataset.image_transform = RandomShift(cfg.crop_pad)
    windows = (len(dataset) - ctx.rank + ctx.world_size - 1) // ctx.world_size  # this rank's shard
    if cfg.batch_size > windows and not allow_large_batch:
        shard = " in this process's shard" if ctx.enabled else ""
        raise BatchTooLargeError(
            f"--batch-size {cfg.batch_size} is larger than the {windows} training windows{shard} of {data}: each "
            f"batch would repeat every window about {cfg.batch_size / max(windows, 1):.0f} times, for memory and "
            f"time but no new data. Use --batch-size {windows} or less, or pass --allow-large-batch")
    setup = TrainingSetup(*stage.build(dataset, cfg, **inputs))
    info = dataset.info
    evaluate = None
    if setup.policy_factory is not None and cfg.eval_episodes > 0:
        # a dataset without a (fitting, registered) task would train without ever choosing a best.pt
        dataset.task_spec(hint="pass --eval-episodes 0 to train without evaluation")
        evaluate = rollout_evaluator(setup.policy_factory, info.task, episodes=cfg.eval_episodes,
                                     frame_stack=frame_stack, max_steps=cfg.eval_max_steps or None,
                                     env_kwargs=info.env_kwargs)
    if cfg.heldout_data:
        evaluate = heldout_evaluator(evaluate, setup.loss_factory, dataset, cfg)
    return Engine(setup.loss_module, dataset, cfg, model=setup.model, run_dir=out, kind=stage.kind,
                  target_updater=setup.target_updater, evaluate=evaluate, normalizer=dataset.normalizer,
                  metadata=checkpoint_metadata(dataset), checkpoint_extra=setup.checkpoint_extra)


def run_stage(stage: Stage | str, data: str | os.PathLike, out: str | os.PathLike,
              cfg: TrainConfig | str | None = None, *, resume: bool = False, allow_large_batch: bool = True,
              **inputs) -> TrainResult:
    """Train ``stage`` on the demo dataset ``data`` into the run directory ``out``.

    Args:
        stage: a :class:`~torchrl_frmd.stages.base.Stage`, or the name of a registered one
            (:func:`torchrl_frmd.registry.stage_names`: ``"teacher"``, ``"frmd"``, ``"dp"``, ...), resolved once.
        data: demo dataset directory (``frmd collect``).
        out: run directory (``checkpoints/``, ``logs/``, ``config.json``, ``eval_history.jsonl``).
        cfg: the stage's config, or the name of one of its presets (default ``"cpu-small"``).

    Keyword Args:
        resume: continue ``out/checkpoints/last.pt`` exactly (the config must match).
        allow_large_batch: accept a ``batch_size`` above the dataset's windows (``False``: :class:`BatchTooLargeError`).
        **inputs: the checkpoints the stage trains from (``Stage.inputs``), e.g. ``teacher=RUN_DIR``.

    Returns:
        The engine's :class:`~torchrl_frmd.engine.TrainResult` (on Ctrl-C it writes ``last.pt`` and raises
        :class:`~torchrl_frmd.engine.TrainingInterrupted`).

    Under ``torchrun`` (an initialised process group) each rank trains on its shard of the demos.
    """
    engine = build_engine(stage, data, out, cfg, allow_large_batch=allow_large_batch, **inputs)
    return engine.run(resume=resume)


def finish_stage(stage: Stage | str, data: str | os.PathLike, out: str | os.PathLike,
                 cfg: TrainConfig | str | None = None, **inputs) -> pathlib.Path:
    """Bring the run ``out`` to ``cfg.steps`` optimiser steps and return its selected checkpoint.

    A new ``out`` trains from scratch; a run whose ``last.pt`` stopped short of ``cfg.steps`` (Ctrl-C, a lost
    job) resumes from it exactly (:func:`run_stage` with ``resume=True``: the config must match); a finished run
    is left as it is, once the same checks have passed (:func:`~torchrl_frmd.engine.state.check_continuation`:
    the same dataset, inputs such as the teacher, and training config, ``steps`` included), so that a finished
    run is never reported for another request. This is how the suite and the examples can be stopped at any
    moment and started again.

    Returns:
        ``out/checkpoints/best.pt`` (chosen on the validation seeds), or ``last.pt`` when no evaluation ran.

    Raises:
        RuntimeError: training returned without writing ``last.pt``.
        ResumeError: ``out`` holds a run (finished or not) of another dataset, inputs or config.
    """
    stage = _resolve(stage)
    cfg = _resolve_config(stage, cfg)
    last = pathlib.Path(out) / CHECKPOINT_DIR / "last.pt"
    resume = last.exists()
    engine = build_engine(stage, data, out, cfg, **inputs)  # what run_stage builds, once
    if resume and int(check_continuation(engine, last)[1]["step"]) >= cfg.steps:
        return resolve_checkpoint(out, "best")  # finished, for this request
    engine.run(resume=resume)
    if not last.exists():
        raise RuntimeError(f"training {stage.name} in {out} finished without writing {last}")
    return resolve_checkpoint(out, "best")
