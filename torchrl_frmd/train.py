"""One training engine for every stage (MPD teacher, FRMD student, Diffusion Policy), plus the CLIs.

The engine is a plain offline loop, the shape of TorchRL's offline examples (``rb.sample()`` -> loss ->
backward -> ``optimizer.step()`` -> ``updater.step()``), with what a long run needs around it:

* AdamW over ``model.optim_groups(weight_decay)`` when the model defines it (MPD's decay/no-decay split),
  else over all parameters; linear warm-up then cosine decay (:func:`warmup_cosine_schedule`, a
  ``LambdaLR`` stepped every optimizer step); optional global grad-norm clipping.
* An EMA copy of the model (``torch.optim.swa_utils.AveragedModel``) with MPD's warm-up
  ``decay_k = min(decay, 1 - (1 + k)^-power)``: evaluation and export use these weights.
* ``target_updater.step()`` (TorchRL ``SoftUpdate``) after **every** optimizer step, never inside the loss.
* Periodic evaluation through a callback ``evaluate(model, step) -> {"success_rate": ..., ...}`` on the EMA
  model; ``best.pt`` tracks the best rollout success (ties go to the later step), because a loss such as
  the CD loss does not track policy quality (``docs/calibration.md`` §Trap 2). The callback runs under a
  forked RNG, so evaluating never changes the training randomness.
* TorchRL loggers (``CSVLogger`` by default; ``train/*`` and ``eval/*`` scalars), a tqdm bar.
* Atomic checkpoints (:mod:`torchrl_frmd.checkpoint`) every ``ckpt_every`` steps holding everything needed
  for an **exact resume**: the following losses are bit-identical to an uninterrupted run.
* Ctrl-C is an expected event (:mod:`torchrl_frmd.interrupt`): the run stops at the next step boundary (an
  evaluation in progress is abandoned, a checkpoint write is finished), writes ``last.pt`` unless it holds that
  step already, and raises :class:`TrainingInterrupted`; ``frmd train-*`` then prints the ``--resume`` command
  and exits 130. Orphaned temporaries of a killed run (``.<name>.<writer>.tmp``) are removed at the next start.
* Failure modes: a NaN/inf loss or gradient stops the run with :class:`NonFiniteLossError` (the step, and a
  dump of the offending batch in ``RUN_DIR/nonfinite_step_N.pt``), leaving the last good checkpoint untouched;
  ``resume=True`` without a checkpoint, with a corrupt one, with another ``kind``, world size or an
  incompatible config raises :class:`ResumeError` / :class:`~torchrl_frmd.checkpoint.CheckpointError`;
  starting fresh in a directory that has checkpoints raises too (never a silent overwrite).

Distributed data parallel (``torchrun --nproc_per_node=P -m torchrl_frmd.cli train-teacher ...``):
:func:`init_distributed` initialises ``torch.distributed`` when ``WORLD_SIZE > 1`` (NCCL on CUDA, gloo on CPU);
each rank samples its own shard of the demos (``DemoDataset(rank=, world_size=)``) with ``batch_size``
windows, gradients are averaged across ranks with one coalesced ``all_reduce`` per step (what DDP does;
TorchRL losses call their networks functionally through ``to_module``, which DDP's forward hooks do not
see, so the engine reduces the gradients itself), parameters and buffers start from rank 0's copy, and
only rank 0 logs, evaluates and writes checkpoints (which hold every rank's RNG state).

Builder protocol
----------------
``frmd distill`` and ``frmd train-dp`` call a builder provided by the student / baseline code::

    torchrl_frmd.actor.build_distillation(teacher_ckpt: dict, dataset, cfg: DistillConfig) -> TrainingSetup
    torchrl_frmd.baselines.diffusion_policy.build_training(dataset, cfg: DPConfig) -> TrainingSetup

(the teacher's, :func:`build_teacher_training`, lives here). ``teacher_ckpt`` is the payload of
:func:`torchrl_frmd.checkpoint.load_checkpoint` (``kind="teacher"``); ``dataset`` is a
``torchrl_frmd.data.dataset.DemoDataset`` (``.sample()``, ``.normalizer``, ``.metadata``) already sharded for
this rank. A builder returns a :class:`TrainingSetup` (or the same 5-tuple):

================  ===========================================================================================
loss_module       a TorchRL ``LossModule``; ``loss_module(batch)`` returns a TensorDict whose ``loss_*``
                  entries are summed and optimised; other scalar entries are logged as diagnostics
model             the ``nn.Module`` whose parameters are optimised, EMA'd and exported (shares its
                  ``Parameter`` objects with the loss, as ``convert_to_functional`` does); ``model.config``
                  (a dict, if present) is stored as ``model_config``; ``model.optim_groups(wd)`` if present
                  gives the AdamW groups
target_updater    ``SoftUpdate(loss_module, eps=mu)`` or ``None``; built once, before the engine
checkpoint_extra  dict of plain data stored under ``extra`` (e.g. the teacher path); may be ``None``
policy_factory    ``policy_factory(model) -> TensorDictModule`` building the env policy (raw obs in,
                  env-scale ``"action_chunk"`` out) around an (EMA) model, for evaluation; may be ``None``
================  ===========================================================================================

Builders must raise a clear ``ValueError`` when the dataset does not fit (dims, frame stack, horizon).

Examples:
    A toy regression trained through the engine (the EMA and a target network included):

    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from torchrl.objectives import LossModule, SoftUpdate
    >>> from torchrl_frmd.presets import TrainConfig
    >>> class Toy(LossModule):
    ...     actor_network: torch.nn.Module
    ...     actor_network_params: object
    ...     target_actor_network_params: object
    ...     def __init__(self, net):
    ...         super().__init__()
    ...         self.convert_to_functional(net, "actor_network", create_target_params=True)
    ...     def forward(self, tensordict):
    ...         with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
    ...             pred = self.actor_network(tensordict["x"])
    ...         return TensorDict(loss_mse=((pred - tensordict["y"]) ** 2).mean())
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> net = torch.nn.Linear(3, 1)
    >>> loss = Toy(net)
    >>> updater = SoftUpdate(loss, eps=0.9)
    >>> w = torch.tensor([[1.0, -2.0, 0.5]])
    >>> def sample():
    ...     x = torch.randn(64, 3)
    ...     return TensorDict(x=x, y=x @ w.T, batch_size=[64])
    >>> cfg = TrainConfig(steps=200, lr=3e-2, warmup_steps=10, ema_decay=0.9, eval_every=0, eval_episodes=0,
    ...                   ckpt_every=100, progress=False, logger="none")
    >>> engine = Engine(loss, sample, cfg, model=net, run_dir=tempfile.mkdtemp(), kind="toy",
    ...                 target_updater=updater)
    >>> result = engine.run()
    >>> result.step, result.losses[-1] < 1e-2 * result.losses[0]
    (200, True)
    >>> sorted(p.name for p in (engine.run_dir / "checkpoints").iterdir())
    ['last.pt', 'step_0000100.pt', 'step_0000200.pt']
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import pathlib
import random
import shlex
import sys
import time
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_frmd.checkpoint import (CHECKPOINT_DIR, CheckpointError, atomic_torch_save, load_checkpoint,
                                     save_checkpoint)
from torchrl_frmd.files import remove_orphans, writer_of, writer_tag
from torchrl_frmd.interrupt import sigint_guard
from torchrl_frmd.presets import (DistillConfig, DPConfig, TeacherConfig, TrainConfig, add_config_args,
                                  config_from_args, get_preset, resume_mismatches, PRESETS)

__all__ = ["Engine", "TrainResult", "TrainingSetup", "NonFiniteLossError", "ResumeError", "TrainingInterrupted",
           "DistContext",
           "init_distributed", "warmup_cosine_schedule", "make_ema", "rollout_evaluator",
           "build_teacher_training", "cli_train_teacher", "cli_distill", "cli_train_dp"]


# ---------------------------------------------------------------------------------------------------
# Errors and small records
# ---------------------------------------------------------------------------------------------------
class NonFiniteLossError(RuntimeError):
    """The loss (or gradient norm) became NaN/inf at ``step``; ``batch_path`` holds the offending batch.

    ``checkpoint`` is the newest checkpoint on disk (kept untouched), ``None`` when the run had written none yet,
    or ``""`` when unknown (then the message says nothing about it).
    """

    def __init__(self, step: int, what: str, batch_path: str | None, checkpoint: str | None = ""):
        self.step, self.what, self.batch_path, self.checkpoint = step, what, batch_path, checkpoint
        where = f"; batch dumped to {batch_path}" if batch_path else ""
        kept = ("" if checkpoint == "" else f" The last good checkpoint is kept: {checkpoint}." if checkpoint else
                " No checkpoint had been written yet: there is nothing to resume from.")
        super().__init__(f"non-finite {what} at step {step}{where}.{kept}")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped :meth:`Engine.run` at a step boundary.

    Attributes:
        step: optimizer steps completed.
        checkpoint: ``RUN_DIR/checkpoints/last.pt`` when it exists, else ``None``.
        checkpoint_step: the step ``checkpoint`` holds (``step`` unless the run was cut short mid-step by a second
            Ctrl-C, when the step's half-applied update is not saved), or ``None``.
    """

    def __init__(self, step: int, checkpoint: pathlib.Path | None, checkpoint_step: int | None):
        self.step, self.checkpoint, self.checkpoint_step = step, checkpoint, checkpoint_step
        if checkpoint is None:
            where = "no checkpoint had been written yet"
        else:
            where = f"{checkpoint} holds step {checkpoint_step}"
        super().__init__(f"interrupted at step {step}; {where}")

    def __str__(self) -> str:
        return str(self.args[0])


class ResumeError(ValueError):
    """Resuming is impossible: no checkpoint, or one written by an incompatible run."""


class TrainingSetup(NamedTuple):
    """What a stage builder returns (see the module docstring's builder protocol)."""

    loss_module: nn.Module
    model: nn.Module
    target_updater: Any = None
    checkpoint_extra: dict | None = None
    policy_factory: Callable[[nn.Module], nn.Module] | None = None


@dataclasses.dataclass
class TrainResult:
    """Outcome of :meth:`Engine.run`.

    Attributes:
        step: optimizer steps completed (``cfg.steps`` unless interrupted).
        losses: the summed ``loss_*`` of every step run by *this* call (rank-local in DDP).
        best_success_rate, best_step: best evaluation so far (``None`` when never evaluated).
        last_eval: the metrics of the last evaluation.
        run_dir, last_checkpoint, best_checkpoint: paths (checkpoints ``None`` when not written).
        seconds: wall time of this call.
    """

    step: int
    losses: list
    best_success_rate: float | None
    best_step: int | None
    last_eval: dict | None
    run_dir: pathlib.Path
    last_checkpoint: pathlib.Path | None
    best_checkpoint: pathlib.Path | None
    seconds: float


# ---------------------------------------------------------------------------------------------------
# Schedule, EMA, RNG
# ---------------------------------------------------------------------------------------------------
def warmup_cosine_schedule(optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int,
                           kind: str = "cosine") -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up to the base lr over ``warmup_steps``, then cosine decay to 0 at ``total_steps``.

    The factor for the k-th optimizer step (k = 0, 1, ...) is ``(k+1)/warmup`` during warm-up (the first
    step already moves), then ``0.5 (1 + cos(pi (k - warmup) / (total - warmup)))``; ``kind="constant"``
    keeps 1 after the warm-up.

    Examples:
        >>> p = torch.nn.Parameter(torch.zeros(1))
        >>> opt = torch.optim.SGD([p], lr=1.0)
        >>> s = warmup_cosine_schedule(opt, 2, 6)
        >>> lrs = []
        >>> for _ in range(6):
        ...     lrs.append(round(opt.param_groups[0]["lr"], 3)); opt.step(); s.step()
        >>> lrs
        [0.5, 1.0, 1.0, 0.854, 0.5, 0.146]
    """
    if kind not in ("cosine", "constant"):
        raise ValueError(f"unknown lr schedule {kind!r}")
    decay_steps = max(1, total_steps - warmup_steps)

    def factor(k: int) -> float:
        if k < warmup_steps:
            return (k + 1) / warmup_steps
        if kind == "constant":
            return 1.0
        progress = min(1.0, (k - warmup_steps) / decay_steps)
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def make_ema(model: nn.Module, decay: float, power: float = 0.0) -> torch.optim.swa_utils.AveragedModel | None:
    """An ``AveragedModel`` EMA of ``model`` (``None`` when ``decay == 0``).

    The first update copies the weights; the k-th later one uses ``d_k = decay`` or, with ``power > 0``,
    MPD's warm-up ``d_k = min(decay, 1 - (1 + k)^-power)`` (diffusers' ``EMAModel`` with ``inv_gamma = 1``):
    ``ema <- d_k ema + (1 - d_k) theta``. Buffers are copied from the model, never averaged.

    Examples:
        >>> lin = torch.nn.Linear(1, 1, bias=False)
        >>> ema = make_ema(lin, 0.5)
        >>> with torch.no_grad():
        ...     _ = lin.weight.fill_(0.0); ema.update_parameters(lin)   # first update: copy
        ...     _ = lin.weight.fill_(1.0); ema.update_parameters(lin)   # 0.5 * 0 + 0.5 * 1
        >>> float(ema.module.weight)
        0.5
    """
    if decay <= 0:
        return None

    if power > 0:
        def multi_avg_fn(ema_params, params, num_averaged):
            k = int(num_averaged)
            d = min(decay, 1.0 - (1.0 + k) ** (-power))
            torch._foreach_lerp_(ema_params, params, 1.0 - d)
    else:
        multi_avg_fn = torch.optim.swa_utils.get_ema_multi_avg_fn(decay)
    ema = torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=multi_avg_fn, use_buffers=False)
    ema.requires_grad_(False)
    return ema


def _sampler_generator(data: Any) -> torch.Generator | None:
    """The dataset's own sampling generator, when it has one (its state goes into checkpoints)."""
    owner = getattr(data, "__self__", data)  # a bound ``dataset.sample`` -> the dataset
    # the object itself, or its TorchRL sampler (DemoDataset's ShardSampler keeps a ``generator``)
    for obj in (owner, getattr(owner, "_sampler", None)):
        for name in ("generator", "_generator", "rng"):
            g = getattr(obj, name, None)
            if isinstance(g, torch.Generator):
                return g
    return None


def _rng_state(data: Any) -> dict:
    gen = _sampler_generator(data)
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
        "sampler": gen.get_state() if gen is not None else None,
    }


def _set_rng_state(state: dict, data: Any) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    gen = _sampler_generator(data)
    if (gen is None) != (state.get("sampler") is None):
        raise ResumeError("the dataset's sampling generator does not match the checkpoint's (one has a "
                          "generator state and the other does not)")
    if gen is not None:
        gen.set_state(state["sampler"])


@contextlib.contextmanager
def _isolated_rng(device: torch.device):
    """Run a block (evaluation) without consuming the training RNG streams."""
    np_state, py_state = np.random.get_state(), random.getstate()
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        try:
            yield
        finally:
            np.random.set_state(np_state)
            random.setstate(py_state)


# ---------------------------------------------------------------------------------------------------
# Distributed
# ---------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class DistContext:
    """Process-group facts of this process (``world_size == 1`` when not distributed)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistContext:
    """Initialise ``torch.distributed`` from torchrun's env (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``).

    Does nothing when ``WORLD_SIZE`` is unset or 1. The backend is NCCL when the run uses CUDA, else gloo.
    Already-initialised process groups are reused.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = _resolve_device(device, local_rank).type == "cuda"
    if use_cuda:
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), local_rank, dist.get_backend())


def _current_dist() -> DistContext:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                           dist.get_backend())
    return DistContext()


def _resolve_device(device: str, local_rank: int = 0) -> torch.device:
    if device == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and torch.cuda.is_available():
        return torch.device(f"cuda:{local_rank}")
    return torch.device(device)


# ---------------------------------------------------------------------------------------------------
# Engine
# ---------------------------------------------------------------------------------------------------
class Engine:
    """The training loop shared by every stage (module docstring: what it does and its guarantees).

    Args:
        loss_module: TorchRL ``LossModule``; ``loss_module(batch)`` -> TensorDict with ``loss_*`` entries.
        sample_batch: the demo source: an object with ``.sample()`` (a ``DemoDataset``) or a zero-argument
            callable returning a TensorDict batch. Its ``generator`` (``torch.Generator``), when present,
            is checkpointed for exact resume; without one, sampling must use torch's global RNG.
        cfg: a :class:`~torchrl_frmd.presets.TrainConfig` (or stage subclass).

    Keyword Args:
        model: the optimised module (shares its parameters with ``loss_module``).
        run_dir: output directory (``checkpoints/``, ``logs/``, ``config.json``).
        kind: checkpoint kind (``"teacher"``, ``"student"``, ``"dp"``...), checked on resume and load.
        target_updater: TorchRL ``SoftUpdate``/``HardUpdate``, stepped after every optimizer step.
        evaluate: ``evaluate(model, step) -> dict`` with ``"success_rate"``, run on the EMA model (eval mode,
            no grad, isolated RNG) every ``cfg.eval_every`` steps and at the end, on rank 0 only.
        normalizer: module whose ``state_dict`` is saved as ``normalizer``.
        metadata: dataset metadata saved as ``metadata``.
        checkpoint_extra: plain data saved under ``extra``.
        logger: a TorchRL logger; default: built from ``cfg.logger`` under ``run_dir`` (rank 0 only).
        callbacks: ``fn(engine, step, loss_td)`` called after every step (e.g. to stop or inspect).
    """

    def __init__(self, loss_module: nn.Module, sample_batch: Any, cfg: TrainConfig, *, model: nn.Module,
                 run_dir: str | os.PathLike, kind: str, target_updater: Any = None,
                 evaluate: Callable[[nn.Module, int], Mapping[str, float]] | None = None,
                 normalizer: nn.Module | None = None, metadata: Mapping | None = None,
                 checkpoint_extra: Mapping | None = None, logger: Any = None,
                 callbacks: Sequence[Callable] = ()):
        if not isinstance(cfg, TrainConfig):
            raise TypeError(f"cfg must be a TrainConfig (or stage subclass), got {type(cfg).__name__}")
        check_finite_config(cfg)
        self.cfg, self.kind = cfg, kind
        self.dist = _current_dist()
        self.device = _resolve_device(cfg.device, self.dist.local_rank)
        self.run_dir = pathlib.Path(run_dir)
        self.ckpt_dir = self.run_dir / CHECKPOINT_DIR
        self.data = sample_batch
        self._sample = sample_batch.sample if hasattr(sample_batch, "sample") else sample_batch
        if not callable(self._sample):
            raise TypeError("sample_batch must have .sample() or be callable")
        self.evaluate_fn, self.callbacks = evaluate, list(callbacks)
        self.normalizer, self.metadata = normalizer, dict(metadata or {})
        self.checkpoint_extra = dict(checkpoint_extra or {})
        self.target_updater = target_updater

        model.to(self.device)
        loss_module.to(self.device)
        self.model, self.loss_module = model, loss_module

        # optimizer: the model's own groups (MPD decay/no-decay split) or everything trainable
        if hasattr(model, "optim_groups"):
            groups = list(model.optim_groups(cfg.weight_decay))
        else:
            groups = [{"params": [p for p in model.parameters() if p.requires_grad],
                       "weight_decay": cfg.weight_decay}]
        self.params = [p for g in groups for p in g["params"]]
        opt_ids = {id(p) for p in self.params}
        if len(opt_ids) != len(self.params):
            raise ValueError("model.optim_groups returned a parameter twice")
        missing = [n for n, p in loss_module.named_parameters() if p.requires_grad and id(p) not in opt_ids]
        if missing:
            raise ValueError(f"the loss has trainable parameters the optimizer would not update: {missing[:5]}"
                             " (the loss must share the model's Parameter objects, e.g. convert_to_functional)")
        if not self.params:
            raise ValueError("the model has no trainable parameters")
        self.optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.adam_eps,
                                           weight_decay=cfg.weight_decay)
        self.scheduler = warmup_cosine_schedule(self.optimizer, cfg.warmup_steps, cfg.steps, cfg.lr_schedule)

        if self.dist.enabled:  # every rank starts from rank 0's weights (targets and buffers included)
            self._broadcast_state()
        self.ema = make_ema(model, cfg.ema_decay, cfg.ema_power)
        self.step = 0
        self.last_grad_norm: float | None = None
        self.best: dict | None = None
        self.last_eval: dict | None = None
        self._logger = logger
        self._logger_given = logger is not None
        self._guard = None  # the SIGINT guard while run() runs
        self._in_step = False  # True while a step's updates are half applied
        self._saved_step: int | None = None  # the step last.pt holds, when this engine wrote or resumed it
        self._dist_stop = False  # DDP: some rank saw Ctrl-C (reduced with the gradients)

    # -- public helpers ------------------------------------------------------------------------------
    @property
    def eval_model(self) -> nn.Module:
        """The weights to evaluate/export: the EMA copy when enabled, else the model itself."""
        return self.ema.module if self.ema is not None else self.model

    def state_payload(self) -> dict:
        """The checkpoint payload of the current state (see :mod:`torchrl_frmd.checkpoint`)."""
        cfg_dict = dataclasses.asdict(self.cfg)
        return {
            "kind": self.kind,
            "step": self.step,
            "config": cfg_dict,
            "config_class": type(self.cfg).__name__,
            "model_config": dict(getattr(self.model, "config", {}) or {}),
            "model": self.model.state_dict(),
            "ema": self.eval_model.state_dict(),
            "ema_n_averaged": int(self.ema.n_averaged) if self.ema is not None else 0,
            "normalizer": self.normalizer.state_dict() if self.normalizer is not None else None,
            "metadata": self.metadata,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "loss": self.loss_module.state_dict(),
            "target_updater": self.target_updater.state_dict() if self.target_updater is not None else None,
            "rng": self._gather_rng(),
            "best": self.best,
            "world_size": self.dist.world_size,
            "extra": self.checkpoint_extra,
        }

    # -- the loop ------------------------------------------------------------------------------------
    def run(self, resume: bool = False) -> TrainResult:
        """Train until ``cfg.steps`` (continuing from ``RUN_DIR/checkpoints/last.pt`` when ``resume``)."""
        cfg, t0 = self.cfg, time.time()
        if cfg.num_threads > 0:
            torch.set_num_threads(cfg.num_threads)
        if resume:
            self._resume()
            self._saved_step = self.step
        else:
            if (self.ckpt_dir / "last.pt").exists():
                raise ResumeError(f"{self.ckpt_dir} already holds checkpoints: pass resume=True (--resume) to "
                                  "continue that run, or choose another run directory")
            seed = cfg.seed + self.dist.rank  # different loss noise / dropout per rank
            torch.manual_seed(seed), np.random.seed(seed % 2**32), random.seed(seed)
        self.model.train()
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._remove_orphans()
            _atomic_write_text(self.run_dir / "config.json", json.dumps(
                {"kind": self.kind, "config_class": type(cfg).__name__, **dataclasses.asdict(cfg)}, indent=2))
        logger = self._make_logger(resumed_from=self.step if resume else None)
        bar = self._make_bar()
        losses: list[float] = []
        window: list[float] = []
        last_ckpt = best_ckpt = None
        with sigint_guard() as guard:
            self._guard = guard
            try:
                if cfg.eval_at_start and self.step == 0 and self._eval_enabled() and not self._stop_requested():
                    self._do_eval(logger, bar)
                    best_ckpt = self._write_checkpoint(periodic=False, best=True) or best_ckpt
                while self.step < cfg.steps:
                    if self._stop_requested():  # Ctrl-C before this step (e.g. during start-up or an evaluation)
                        self._interrupt()
                    self._in_step = True
                    loss_td, loss_value, grad_norm = self._train_step()
                    self.step += 1
                    self._in_step = False
                    losses.append(loss_value)
                    window.append(loss_value)
                    for cb in self.callbacks:
                        cb(self, self.step, loss_td)
                    final = self.step == cfg.steps
                    if self.dist.is_main and (self.step % cfg.log_every == 0 or final):
                        self._log_train(logger, bar, window, loss_td, grad_norm)
                        window = []
                    improved = False
                    if self._eval_enabled() and ((cfg.eval_every and self.step % cfg.eval_every == 0) or final) \
                            and not self._stop_requested():
                        improved = self._do_eval(logger, bar)
                    periodic = (cfg.ckpt_every and self.step % cfg.ckpt_every == 0) or final
                    if periodic or improved:
                        written = self._write_checkpoint(periodic=bool(periodic), best=improved)
                        if periodic and written:
                            last_ckpt = self.ckpt_dir / "last.pt"
                        if improved and written:
                            best_ckpt = self.ckpt_dir / "best.pt"
                    if bar is not None:
                        bar.update(1)
                    if not final and self._stop_requested():  # the step boundary
                        self._interrupt()
            except (TrainingInterrupted, NonFiniteLossError, ResumeError):
                raise
            except BaseException:
                if not self._stop_requested(local=True):
                    raise
                self._interrupt()  # Ctrl-C surfaced as an exception (an evaluation cut short, a second press)
            finally:
                self._guard = None
                if bar is not None:
                    bar.close()
        if last_ckpt is None and (self.ckpt_dir / "last.pt").exists():
            last_ckpt = self.ckpt_dir / "last.pt"
        if best_ckpt is None and (self.ckpt_dir / "best.pt").exists():
            best_ckpt = self.ckpt_dir / "best.pt"
        return TrainResult(self.step, losses, self.best and self.best["success_rate"],
                           self.best and self.best["step"], self.last_eval, self.run_dir, last_ckpt, best_ckpt,
                           time.time() - t0)

    # -- Ctrl-C ----------------------------------------------------------------------------------------
    def _stop_requested(self, local: bool = False) -> bool:
        """Whether to stop at this boundary: this process saw Ctrl-C, or (DDP) some rank did as of the last
        gradient reduction -- every rank decides alike, so the collective checkpoint write stays in step."""
        guard = self._guard
        if not self.dist.enabled or local:
            return guard is not None and guard.requested
        return self._dist_stop

    def _interrupt(self):
        """Write ``last.pt`` for the current step (unless it holds it, nothing was trained yet, or the step is
        half applied), then raise :class:`TrainingInterrupted`."""
        if not self._in_step and self._saved_step != self.step and self.step > 0:
            self._write_checkpoint(periodic=True, best=False)
        last = self.ckpt_dir / "last.pt"
        raise TrainingInterrupted(self.step, last if last.exists() else None,
                                  self._saved_step if last.exists() else None) from None

    def _critical(self):
        return self._guard.critical() if self._guard is not None else contextlib.nullcontext()

    def _remove_orphans(self):
        """Remove the temporaries of killed writers in this run directory (and say so)."""
        dirs = [self.run_dir, self.ckpt_dir] + sorted(p for p in (self.run_dir / "logs").rglob("*") if p.is_dir())
        for d in dirs:
            for p in remove_orphans(d):
                print(f"removed {p}: a temporary of an interrupted write whose process (pid {writer_of(p.name)[1]}) "
                      "is gone", file=sys.stderr)

    # -- one step ------------------------------------------------------------------------------------
    def _train_step(self):
        cfg = self.cfg
        batch = self._sample()
        if not isinstance(batch, TensorDictBase):
            raise TypeError(f"the sampler must return a TensorDict, got {type(batch).__name__}")
        batch = batch.to(self.device)
        loss_td = self.loss_module(batch)
        loss_keys = [k for k in loss_td.keys() if isinstance(k, str) and k.startswith("loss_")]
        if not loss_keys:
            raise KeyError(f"the loss module returned no 'loss_*' entry (keys: {list(loss_td.keys())})")
        loss = sum(loss_td.get(k) for k in loss_keys)
        if loss.ndim:
            raise ValueError(f"loss entries must be scalars (reduced), got shape {tuple(loss.shape)}")
        step = self.step + 1
        if not self.dist.enabled and not torch.isfinite(loss):
            self._nonfinite(step, "loss", batch, loss_td)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loss_value = loss.detach()
        if self.dist.enabled:
            loss_value = self._allreduce_grads(loss_value)  # also reduces the Ctrl-C flag (self._dist_stop)
            if not torch.isfinite(loss_value):
                self._nonfinite(step, "loss (on some rank)", batch, loss_td)
        grad_norm = None
        if cfg.grad_clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
            if not torch.isfinite(grad_norm):
                self._nonfinite(step, "gradient norm", batch, loss_td)
        self.optimizer.step()
        self.scheduler.step()
        if self.target_updater is not None:
            self.target_updater.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
            for b_ema, b in zip(self.ema.module.buffers(), self.model.buffers()):
                b_ema.copy_(b)
        self.last_grad_norm = None if grad_norm is None else float(grad_norm)
        # in DDP the recorded loss is the mean over ranks (the loss of the combined batch)
        return loss_td, float(loss_value), self.last_grad_norm

    def _nonfinite(self, step: int, what: str, batch: TensorDictBase, loss_td: TensorDictBase):
        path = None
        if self.dist.is_main:
            path = self.run_dir / f"nonfinite_step_{step:07d}.pt"
            dump = {"step": step, "what": what, "batch": batch.detach().cpu().to_dict(),
                    "loss": {k: v.detach().cpu() for k, v in loss_td.items() if isinstance(v, torch.Tensor)}}
            atomic_torch_save(dump, path)
        last = self.ckpt_dir / "last.pt"
        raise NonFiniteLossError(step, what, None if path is None else str(path),
                                 str(last) if last.exists() else None)

    # -- evaluation ----------------------------------------------------------------------------------
    def _eval_enabled(self) -> bool:
        return self.evaluate_fn is not None and self.cfg.eval_episodes > 0

    def _do_eval(self, logger, bar) -> bool:
        """Evaluate on rank 0; returns whether ``best`` improved (broadcast to every rank)."""
        improved = False
        if self.dist.is_main:
            model = self.eval_model
            was_training = model.training
            model.eval()
            # a Ctrl-C abandons the evaluation at once (its result is disposable); in DDP the other ranks wait
            # in the broadcast below, so there it is only recorded
            cut_short = self._guard.interruptible() if self._guard is not None and not self.dist.enabled \
                else contextlib.nullcontext()
            try:
                with cut_short, _isolated_rng(self.device), torch.no_grad():
                    metrics = dict(self.evaluate_fn(model, self.step))
            finally:
                model.train(was_training)
            if "success_rate" not in metrics:
                raise KeyError(f"the evaluate callback must return 'success_rate', got {sorted(metrics)}")
            metrics = {k: float(v) for k, v in metrics.items()}
            self.last_eval = {"step": self.step, **metrics}
            sr = metrics["success_rate"]
            if self.best is None or sr >= self.best["success_rate"]:
                self.best = {"step": self.step, "success_rate": sr}
                improved = True
            if logger is not None:
                for k, v in metrics.items():
                    logger.log_scalar(f"eval/{k}", v, step=self.step)
            if bar is not None:
                bar.set_postfix(self._postfix(), refresh=False)
        if self.dist.enabled:
            import torch.distributed as dist

            flag = [improved, self.best]
            dist.broadcast_object_list(flag, src=0)
            improved, self.best = flag
        return improved

    # -- checkpoints ---------------------------------------------------------------------------------
    def _gather_rng(self) -> list:
        state = _rng_state(self.data)
        if not self.dist.enabled:
            return [state]
        import torch.distributed as dist

        out = [None] * self.dist.world_size
        dist.all_gather_object(out, state)
        return out

    def _write_checkpoint(self, periodic: bool, best: bool):
        with self._critical():  # a Ctrl-C during the write is honoured after it
            payload = self.state_payload()  # collective in DDP (RNG gather): every rank calls it
            if periodic:
                self._saved_step = self.step
            if not self.dist.is_main:
                return None
            written = None
            if periodic:
                step_path = save_checkpoint(self.ckpt_dir / f"step_{self.step:07d}.pt", payload)
                _link_or_copy(step_path, self.ckpt_dir / "last.pt")
                self._prune()
                written = self.ckpt_dir / "last.pt"
            if best:
                if periodic:
                    _link_or_copy(self.ckpt_dir / f"step_{self.step:07d}.pt", self.ckpt_dir / "best.pt")
                else:
                    save_checkpoint(self.ckpt_dir / "best.pt", payload)
                written = self.ckpt_dir / "best.pt"
            return written

    def _prune(self):
        keep = self.cfg.keep_checkpoints
        if keep <= 0:
            return
        steps = sorted(self.ckpt_dir.glob("step_*.pt"))
        for p in steps[:-keep]:
            p.unlink(missing_ok=True)  # last.pt / best.pt are hard links or copies: unaffected

    def _resume(self):
        path = self.ckpt_dir / "last.pt"
        if not path.exists():
            raise ResumeError(f"cannot resume: {path} does not exist (nothing to continue; drop --resume to "
                              "start a fresh run)")
        ckpt = load_checkpoint(path, expected_kind=self.kind, map_location="cpu")
        if ckpt.get("config_class") not in (None, type(self.cfg).__name__):
            raise ResumeError(f"cannot resume: {path} was written with a {ckpt['config_class']}, this run uses "
                              f"a {type(self.cfg).__name__}")
        diff = resume_mismatches(ckpt["config"], self.cfg)
        if diff:
            lines = ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in ((k, *v) for k, v in diff.items()))
            raise ResumeError(f"cannot resume from {path}: the config differs in fields that change training "
                              f"({lines}); use the original values or start a new run directory")
        if ckpt.get("world_size", 1) != self.dist.world_size:
            raise ResumeError(f"cannot resume: {path} was written by {ckpt.get('world_size', 1)} process(es), "
                              f"this run has {self.dist.world_size} (the data shards and RNG streams differ)")
        try:
            self.model.load_state_dict(ckpt["model"])
            self.loss_module.load_state_dict(ckpt["loss"])
            if self.ema is not None:
                self.ema.module.load_state_dict(ckpt["ema"])
                self.ema.n_averaged.fill_(int(ckpt["ema_n_averaged"]))
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            if self.target_updater is not None:
                if ckpt.get("target_updater") is None:
                    raise ResumeError("the checkpoint has no target updater state but this run uses one")
                self.target_updater.load_state_dict(ckpt["target_updater"])
        except (RuntimeError, KeyError, ValueError) as e:
            if isinstance(e, ResumeError):
                raise
            raise ResumeError(f"cannot resume from {path}: its state does not fit this model/loss ({e})") from e
        _set_rng_state(ckpt["rng"][self.dist.rank], self.data)
        self.step, self.best = int(ckpt["step"]), ckpt.get("best")
        if self.step > self.cfg.steps:
            raise ResumeError(f"cannot resume: the checkpoint is at step {self.step} > steps={self.cfg.steps}")

    # -- distributed helpers -------------------------------------------------------------------------
    def _broadcast_state(self):
        import torch.distributed as dist

        with torch.no_grad():
            for t in list(self.loss_module.parameters()) + list(self.loss_module.buffers()) + \
                    list(self.model.parameters()) + list(self.model.buffers()):
                dist.broadcast(t.data, src=0)

    def _allreduce_grads(self, loss_value: torch.Tensor) -> torch.Tensor:
        """Average gradients (and the loss) across ranks in one coalesced all_reduce."""
        import torch.distributed as dist

        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        stop = torch.tensor([1.0 if self._stop_requested(local=True) else 0.0], dtype=grads[0].dtype,
                            device=grads[0].device)  # rides along: no extra collective per step
        flat = torch.cat([g.reshape(-1) for g in grads] + [loss_value.reshape(1).to(grads[0].dtype), stop])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        self._dist_stop = bool(flat[-1] > 0)
        flat = flat[:-1] / self.dist.world_size
        offset = 0
        for p, g in zip(self.params, grads):
            n = g.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n
        return flat[-1]

    # -- logging -------------------------------------------------------------------------------------
    def _make_logger(self, resumed_from: int | None):
        if not self.dist.is_main or self.cfg.logger == "none":
            return None
        if self._logger_given:
            return self._logger
        log_root = self.run_dir / "logs"
        if resumed_from is not None:
            _truncate_csv_logs(log_root, resumed_from)
        if self.cfg.logger == "csv":
            from torchrl.record.loggers.csv import CSVLogger

            self._logger = CSVLogger(exp_name="logs", log_dir=str(self.run_dir))
        else:
            from torchrl.record.loggers import get_logger

            try:
                self._logger = get_logger(self.cfg.logger, logger_name=str(self.run_dir), experiment_name="logs")
            except ImportError as e:
                raise ImportError(f"logger={self.cfg.logger!r} needs its package installed ({e}); "
                                  "use --logger csv") from e
        if resumed_from is None:
            self._logger.log_hparams({k: str(v) for k, v in dataclasses.asdict(self.cfg).items()})
        return self._logger

    def _make_bar(self):
        if not (self.cfg.progress and self.dist.is_main):
            return None
        from tqdm.auto import tqdm

        return tqdm(total=self.cfg.steps, initial=self.step, desc=self.kind, dynamic_ncols=True, file=sys.stderr)

    def _postfix(self) -> dict:
        out = {}
        if getattr(self, "_last_loss", None) is not None:
            out["loss"] = f"{self._last_loss:.4g}"
        if self.last_eval is not None:
            out["sr"] = f"{self.last_eval['success_rate']:.2f}"
        return out

    def _log_train(self, logger, bar, window, loss_td, grad_norm):
        self._last_loss = sum(window) / len(window)
        if logger is not None:
            scalars = {"train/loss": self._last_loss, "train/lr": self.optimizer.param_groups[0]["lr"]}
            if grad_norm is not None:
                scalars["train/grad_norm"] = grad_norm
            for k, v in loss_td.items():
                if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() == 1:
                    scalars[f"train/{k}"] = float(v.detach())
            for k, v in scalars.items():
                logger.log_scalar(k, v, step=self.step)
        if bar is not None:
            bar.set_postfix(self._postfix(), refresh=False)


def _link_or_copy(src: pathlib.Path, dst: pathlib.Path):
    """Make ``dst`` a hard link of ``src`` atomically (copy when links are unsupported)."""
    tmp = dst.with_name(f".{dst.name}.{writer_tag()}.tmp")
    try:
        os.link(src, tmp)
    except OSError:
        import shutil

        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _truncate_csv_logs(log_root: pathlib.Path, step: int):
    """Drop CSV rows logged after ``step`` (written before a kill, re-logged by the resumed run)."""
    scalars = log_root / "scalars"
    if not scalars.is_dir():
        return
    for f in scalars.rglob("*.csv"):
        rows = [r for r in f.read_text().splitlines() if r and int(float(r.split(",")[0])) <= step]
        _atomic_write_text(f, "".join(r + "\n" for r in rows))


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    """Write ``text`` to ``path`` through ``.<name>.<writer>.tmp`` and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.{writer_tag()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_finite_config(cfg: TrainConfig) -> None:
    """Raise ``ValueError`` for a NaN/inf float field (``--lr inf`` would only fail after the first step)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        values = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ValueError(f"invalid config: {f.name} must be finite, got {value}")


# ---------------------------------------------------------------------------------------------------
# Evaluation callback
# ---------------------------------------------------------------------------------------------------
def rollout_evaluator(policy_factory: Callable[[nn.Module], nn.Module], task: str, *, episodes: int,
                      obs_mode: str = "state", frame_stack: int = 3, image_size: int | None = None,
                      max_steps: int | None = None, seeds: Sequence[int] | None = None,
                      **eval_kwargs) -> Callable[[nn.Module, int], dict]:
    """An ``evaluate(model, step)`` callback: build the policy around ``model`` and roll it out.

    ``torchrl_frmd.eval.evaluate`` is imported lazily (at the first evaluation). Episodes use the task's
    validation seeds (``torchrl_frmd.tasks.validation_seeds``, disjoint from the demo and the final evaluation
    seeds, since these rollouts pick ``best.pt``) unless ``seeds`` is given, so every evaluation of a run sees
    the same episodes. The env is built with the dataset's ``frame_stack`` and
    ``image_size`` so that it produces the windows the model was trained on.
    """

    def evaluate(model: nn.Module, step: int) -> dict:
        import functools
        import inspect

        from torchrl_frmd.envs import make_env
        from torchrl_frmd.eval import evaluate as rollout
        from torchrl_frmd.tasks import validation_seeds

        policy = policy_factory(model)
        env_kw = {"obs": obs_mode, "frame_stack": frame_stack, "max_steps": max_steps, "terminate_on_success": True}
        if image_size:
            env_kw["image_size"] = int(image_size)
        kw = {"obs": obs_mode, "max_steps": max_steps, "progress": False, "record": False,
              "env_factory": functools.partial(make_env, task, **env_kw), **eval_kwargs}
        accepted = inspect.signature(rollout).parameters
        kw = {k: v for k, v in kw.items() if k in accepted}
        ep_seeds = list(seeds) if seeds is not None else list(validation_seeds(episodes))
        res = rollout(policy, task, len(ep_seeds), seeds=ep_seeds, **kw)
        out = {"success_rate": float(res.success_rate)}
        lengths = getattr(res, "lengths", None)
        if lengths:
            out["episode_length"] = float(sum(lengths) / len(lengths))
        return out

    return evaluate


# ---------------------------------------------------------------------------------------------------
# Teacher builder
# ---------------------------------------------------------------------------------------------------
def _meta(dataset, name, default=None):
    md = getattr(dataset, "metadata", {}) or {}
    return md.get(name, default) if isinstance(md, Mapping) else getattr(md, name, default)


def check_dataset_fits(dataset, cfg) -> None:
    """Raise ``ValueError`` when the dataset's windows do not match the config (before training starts)."""
    fs = _meta(dataset, "frame_stack")
    if fs is not None and hasattr(cfg, "frame_stack") and int(fs) != cfg.frame_stack:
        raise ValueError(f"dataset frame_stack={fs} but config frame_stack={cfg.frame_stack}")
    hz = getattr(dataset, "horizon", None) or _meta(dataset, "horizon")
    if hz is not None and hasattr(cfg, "horizon") and int(hz) != cfg.horizon:
        raise ValueError(f"dataset horizon={hz} but config horizon={cfg.horizon}")


def build_teacher_training(dataset, cfg: TeacherConfig) -> TrainingSetup:
    """Denoiser + ``MPDLoss`` + teacher policy factory for a demo dataset (the teacher stage's builder)."""
    from torchrl_frmd.losses import MPDLoss
    from torchrl_frmd.networks import MPDDenoiser
    from torchrl_frmd.teacher import MPDTeacher

    check_dataset_fits(dataset, cfg)
    norm = getattr(dataset, "normalizer", None)
    obs_dim = _meta(dataset, "obs_dim") or getattr(norm, "obs_dim", None)
    action_dim = _meta(dataset, "action_dim") or getattr(norm, "action_dim", None)
    dt = _meta(dataset, "dt")
    if obs_dim is None or action_dim is None or dt is None:
        raise ValueError("the dataset must give obs_dim, action_dim (metadata or normalizer) and dt (metadata)")
    if norm is not None and (norm.obs_dim, norm.action_dim) != (int(obs_dim), int(action_dim)):
        raise ValueError(f"dataset metadata says obs_dim={obs_dim}, action_dim={action_dim} but its normalizer "
                         f"has {norm.obs_dim}, {norm.action_dim}")
    use_state, use_pixels = _obs_modes(dataset)
    kwargs = dict(horizon=cfg.horizon, obs_frames=cfg.frame_stack, dt=float(dt), backbone=cfg.backbone,
                  n_layers=cfg.n_layers, n_heads=cfg.n_heads, d_model=cfg.d_model, dropout_attn=cfg.dropout_attn,
                  num_basis=cfg.num_basis)
    if use_pixels:
        kwargs["image_shape"] = image_shape(dataset)
    denoiser = MPDDenoiser(int(obs_dim) if use_state else None, int(action_dim), **kwargs)
    loss = MPDLoss(denoiser, sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max)
    normalizer = dataset.normalizer

    def policy_factory(model: nn.Module) -> nn.Module:
        return MPDTeacher(model, normalizer, float(dt), num_steps=cfg.eval_num_steps, sampler=cfg.eval_sampler,
                          sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max)

    return TrainingSetup(loss, denoiser, None, {}, policy_factory)


def _obs_modes(dataset) -> tuple[bool, bool]:
    """``(use_state, use_pixels)`` from the dataset's ``obs_mode`` ("state", "pixels", "state+pixels")."""
    mode = _meta(dataset, "obs_mode") or "state"
    if mode not in ("state", "pixels", "state+pixels"):
        raise ValueError(f"unknown dataset obs_mode {mode!r}")
    return "state" in mode, "pixels" in mode


def image_shape(dataset) -> tuple[int, int, int]:
    """``(3, h, w)`` of the dataset's pixel observations (from its metadata)."""
    shapes = _meta(dataset, "shapes") or {}
    if "pixels" in shapes:
        return tuple(int(s) for s in shapes["pixels"])[-3:]
    size = _meta(dataset, "image_size")
    if size is None:
        raise ValueError("the dataset has pixels but its metadata gives neither shapes['pixels'] nor image_size")
    return (3, int(size), int(size))


# ---------------------------------------------------------------------------------------------------
# CLIs
# ---------------------------------------------------------------------------------------------------
def _parser(stage: str, prog: str, description: str) -> argparse.ArgumentParser:
    cls = {"teacher": TeacherConfig, "distill": DistillConfig, "dp": DPConfig}[stage]
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="demo dataset directory (written by `frmd collect`)")
    p.add_argument("--out", required=True, help="run directory (checkpoints/, logs/, config.json)")
    p.add_argument("--preset", default="cpu-small", choices=sorted(PRESETS[stage]),
                   help="field values to start from (see torchrl_frmd.presets); flags below override them")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN_DIR/checkpoints/last.pt exactly (the config must match)")
    p.add_argument("--allow-large-batch", action="store_true",
                   help="accept a --batch-size larger than the dataset's windows (each batch then repeats windows)")
    if stage == "distill":
        p.add_argument("--teacher", required=True, help="teacher run directory or checkpoint file")
    add_config_args(p, cls)
    return p


def _run_stage(stage: str, kind: str, argv: Sequence[str], prog: str, description: str,
               build: Callable[[Any, TrainConfig, argparse.Namespace], TrainingSetup]) -> int:
    argv = list(argv)
    args = _parser(stage, prog, description).parse_args(argv)
    try:
        cfg = config_from_args(get_preset(stage, args.preset), args)
        check_finite_config(cfg)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    resume_cmd = " ".join([prog] + [shlex.quote(a) for a in argv] + ([] if args.resume else ["--resume"]))
    ctx = init_distributed(cfg.device)
    with sigint_guard() as guard:
        try:
            if cfg.num_threads > 0:
                torch.set_num_threads(cfg.num_threads)
            torch.manual_seed(cfg.seed)  # identical model init on every rank
            from torchrl_frmd.data.dataset import DemoDataset

            with guard.interruptible():  # nothing to save yet: Ctrl-C stops here at once
                dataset = DemoDataset(args.data, batch_size=cfg.batch_size, horizon=getattr(cfg, "horizon", 12),
                                      frame_stack=getattr(cfg, "frame_stack", 3), rank=ctx.rank,
                                      world_size=ctx.world_size, seed=cfg.seed)
                windows = (len(dataset) - ctx.rank + ctx.world_size - 1) // ctx.world_size  # this rank's shard
                if cfg.batch_size > windows and not args.allow_large_batch:
                    shard = " in this process's shard" if ctx.enabled else ""
                    print(f"{prog}: error: --batch-size {cfg.batch_size} is larger than the {windows} training windows"
                          f"{shard} of {args.data}: each batch would repeat every window about "
                          f"{cfg.batch_size / max(windows, 1):.0f} times, for memory and time but no new data. Use "
                          f"--batch-size {windows} or less, or pass --allow-large-batch", file=sys.stderr)
                    return 2
                setup = TrainingSetup(*build(dataset, cfg, args))
            evaluate = None
            task = _meta(dataset, "task")
            if setup.policy_factory is not None and cfg.eval_episodes > 0 and task:
                evaluate = rollout_evaluator(setup.policy_factory, task, episodes=cfg.eval_episodes,
                                             obs_mode=_meta(dataset, "obs_mode") or "state",
                                             frame_stack=getattr(cfg, "frame_stack", 3),
                                             image_size=_meta(dataset, "image_size"),
                                             max_steps=cfg.eval_max_steps or None)
            engine = Engine(setup.loss_module, dataset, cfg, model=setup.model, run_dir=args.out, kind=kind,
                            target_updater=setup.target_updater, evaluate=evaluate, normalizer=dataset.normalizer,
                            metadata=_plain_metadata(dataset), checkpoint_extra=setup.checkpoint_extra)
            res = engine.run(resume=args.resume)
        except TrainingInterrupted as e:
            if ctx.is_main:
                nxt = (f"continue with:\n  {resume_cmd}" if e.checkpoint is not None else
                       "start again with the same command")
                print(f"{prog}: {e}; {nxt}", file=sys.stderr)
            return 130
        except (ValueError, CheckpointError, NonFiniteLossError, FileNotFoundError, ImportError) as e:
            if not guard.requested:
                print(f"{prog}: error: {e}", file=sys.stderr)
                return 1
            print(f"{prog}: interrupted before training started; nothing was written", file=sys.stderr)
            return 130
        except BaseException as e:
            if not (guard.requested or isinstance(e, KeyboardInterrupt)):
                raise
            print(f"{prog}: interrupted before training started; nothing was written", file=sys.stderr)
            return 130
        finally:
            if ctx.enabled:
                import torch.distributed as dist

                dist.destroy_process_group()
    if ctx.is_main:
        best = "n/a" if res.best_success_rate is None else f"{res.best_success_rate:.2f} at step {res.best_step}"
        print(f"{prog}: {res.step} steps in {res.seconds:.0f} s; final loss {res.losses[-1] if res.losses else 'n/a'}; "
              f"best success rate {best}")
        print(f"  checkpoints: {res.best_checkpoint or res.last_checkpoint}")
        if cfg.logger == "csv":
            print(f"  logs: {pathlib.Path(args.out) / 'logs' / 'scalars'}")
    return 0


def _plain_metadata(dataset) -> dict:
    md = getattr(dataset, "metadata", {}) or {}
    if dataclasses.is_dataclass(md):
        md = dataclasses.asdict(md)
    md = dict(md)
    norm = getattr(dataset, "normalizer", None)
    if norm is not None:  # dims resolved from the normaliser when the metadata lacks them
        md["obs_dim"] = md.get("obs_dim") or norm.obs_dim
        md["action_dim"] = md.get("action_dim") or norm.action_dim
    md.pop("normalizer", None)  # stored once, as the checkpoint's ``normalizer`` state
    return md


def cli_train_teacher(argv: Sequence[str]) -> int:
    """``frmd train-teacher --data DIR --out RUN_DIR [--preset cpu-small|paper|micro] [--steps N] [--resume]``."""
    return _run_stage("teacher", "teacher", argv, "frmd train-teacher",
                      "Train the MPD teacher (ProDMP transformer denoiser, EDM loss) on a demo dataset.",
                      lambda ds, cfg, args: build_teacher_training(ds, cfg))


def cli_distill(argv: Sequence[str]) -> int:
    """``frmd distill --teacher RUN_DIR --data DIR --out RUN_DIR [--preset ...] [--resume]``."""
    def build(ds, cfg, args):
        from torchrl_frmd.actor import build_distillation

        teacher = load_checkpoint(args.teacher, expected_kind="teacher")
        return build_distillation(teacher, ds, cfg)

    return _run_stage("distill", "student", argv, "frmd distill",
                      "Distil an MPD teacher into the one-step FRMD consistency student (Algorithm 1).", build)


def cli_train_dp(argv: Sequence[str]) -> int:
    """``frmd train-dp --data DIR --out RUN_DIR [--preset ...] [--resume]``."""
    def build(ds, cfg, args):
        from torchrl_frmd.baselines.diffusion_policy import build_training

        return build_training(ds, cfg)

    return _run_stage("dp", "dp", argv, "frmd train-dp", "Train the Diffusion Policy baseline.", build)
