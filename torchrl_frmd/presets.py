"""Typed training configs (one dataclass per stage), named presets, and argparse wiring.

One :class:`TrainConfig` holds what the training engine (:mod:`torchrl_frmd.engine`) needs for every stage
(optimiser, schedule, EMA, evaluation, checkpoints, logging, DDP-free knobs). Each stage adds its model and
method fields:

* :class:`TeacherConfig` -- MPD teacher (ProDMP transformer denoiser, EDM loss, multi-step sampler);
* :class:`DistillConfig` -- FRMD consistency distillation (Algorithm 1 of FRMD);
* :class:`DPConfig` -- the Diffusion Policy baseline.

Every field carries a one-line ``help`` (shown by ``frmd <cmd> --help``), ``__post_init__`` rejects bad values
with a message naming the field, and fields marked ``resume_ok`` may differ when a run is resumed (all
others must match the checkpoint's config: see :func:`resume_mismatches`).

Presets: each config class holds its own, ``Config.PRESETS`` (preset name -> field overrides of the class
defaults), and :meth:`TrainConfig.preset` builds one; a registered stage's presets are its config class's.

=========  ===========================================================================================
name       what it is
=========  ===========================================================================================
micro      seconds on a CPU: tests and CI smoke runs (2-layer 32-wide transformer, 30 steps)
cpu-small  smaller than the paper, for a small CPU: the teacher is a 4-layer 128-wide 4-head full-attention
           encoder read out at the sigma token, without dropout (``backbone="encoder"``; ``docs/teacher.md``
           shows why it replaces MPD's causal decoder at this budget), batch 128, lr 3e-4, 3000 steps, eval every
           1000 steps on 20 validation episodes. The teacher does not see the previous action
           (``relative_goal=False, init_token=False``; the chunk still starts at it): seeing it, the teacher learns
           to copy it (``docs/teacher.md`` §Copying the previous action). Diffusion Policy keeps d_model 128 for
           its U-Net widths (64, 128, 256). Step times: ``docs/benchmarks.md``.
cpu-long   cpu-small at five times the budget: 15 000 optimiser steps for the teacher and Diffusion Policy (one
           cosine schedule over them), evaluation every 2500 steps; distillation as in cpu-small. Chosen from the
           30k-step curves of ``docs/teacher.md`` §Budget, where both teacher curves peak at 15k.
cpu-pixels cpu-small for RGB + proprioception datasets (``--obs proprio+pixels``, 64 px): 2 frames, the small
           :class:`~torchrl_frmd.encoders.ConvEncoder` (16 channels, 32 keypoints, 64 features per camera)
           instead of the paper's ResNet-18, and a 4 px random-shift augmentation of training images. Its
           teacher keeps MPD's convention (it sees the previous action): the pixel study was made with it.
           Step times beside the paper-size encoder: ``docs/benchmarks.md`` §Pixels.
paper      FRMD Sec. IV: 6 layers, 4 heads, 256 wide, attention dropout 0.3, batch 128, AdamW lr 1e-4,
           wd 1e-6, 30k steps, cosine with 500 warm-up steps, EMA 0.999 (teacher), target mu 0.95 (student);
           images through a ResNet-18 with GroupNorm (128 features per camera). Meant for a GPU.
=========  ===========================================================================================

Examples:
    >>> cfg = TeacherConfig.preset("cpu-small", steps=10)
    >>> (cfg.backbone, cfg.n_layers, cfg.d_model, cfg.dropout_attn, cfg.batch_size, cfg.steps)
    ('encoder', 4, 128, 0.0, 128, 10)
    >>> import argparse
    >>> p = argparse.ArgumentParser(); add_config_args(p, TeacherConfig)
    >>> ns = p.parse_args(["--lr", "3e-4", "--no-progress"])
    >>> cfg = config_from_args(TeacherConfig.preset("micro"), ns)
    >>> cfg.lr, cfg.progress, cfg.n_layers
    (0.0003, False, 2)
    >>> try:
    ...     TeacherConfig(lr=-1.0)
    ... except ValueError as e:
    ...     "lr" in str(e)
    True
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
import warnings
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

__all__ = ["TrainConfig", "TeacherConfig", "DistillConfig", "DPConfig", "add_config_args", "config_from_args",
           "resume_mismatches", "config_from_dict", "check_finite_config"]


def _f(default, help: str, *, choices=None, resume_ok: bool = False):
    """A dataclass field with its help text (and optional choices / resume tolerance)."""
    md = {"help": help, "resume_ok": resume_ok}
    if choices is not None:
        md["choices"] = tuple(choices)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=md)
    return field(default=default, metadata=md)


def _check(cond: bool, name: str, msg: str):
    if not cond:
        raise ValueError(f"invalid config: {name} {msg}")


_MICRO = dict(steps=30, batch_size=32, warmup_steps=5, eval_every=0, eval_episodes=2, ckpt_every=10,
              log_every=5, progress=False)
_MICRO_NET = dict(n_layers=2, n_heads=2, d_model=32, dropout_attn=0.0)
_CPU = dict(steps=3000, batch_size=128, lr=3e-4, eval_every=1000, eval_episodes=20, ckpt_every=500,
            log_every=50)
# the teacher: full-attention encoder read out at the sigma token, no dropout (docs/teacher.md: MPD's causal
# decoder with dropout 0.1 learned several times slower at this budget; it stays `--backbone transformer`)
# five times cpu-small's budget (docs/teacher.md §Budget: the teacher's 30k-step curves peak at 15k)
_CPU_LONG = dict(steps=15_000, eval_every=2500)
# distillation on a CPU: a lower lr (the student starts from the teacher); evaluate the teacher-initialised
# student first
_CPU_DISTILL = dict(steps=2000, lr=1e-4, eval_every=500, eval_at_start=True)
_CPU_TEACHER_NET = dict(n_layers=4, n_heads=4, d_model=128, backbone="encoder", dropout_attn=0.0)
# the CPU teacher does not see the previous action (docs/teacher.md §Copying the previous action: on bin-picking the
# relative-goal teacher copies it and fails after the grasp; blind, it learns several times faster, and no easy task
# got worse). cpu-pixels keeps MPD's convention: its study was made with it
_BLIND = dict(relative_goal=False, init_token=False)
# pixels on a CPU (FRMD Sec. III-A observations at a CPU's size): 2 frames, the small conv encoder, 4 px shifts
_CPU_PIXELS = dict(frame_stack=2, image_encoder="conv", image_width=16, image_keypoints=32, image_feature_dim=64,
                   crop_pad=4)
_PAPER = dict(steps=30_000, batch_size=128, lr=1e-4, weight_decay=1e-6, warmup_steps=500, grad_clip=1.0,
              eval_every=2000, eval_episodes=20, ckpt_every=2000)
_PAPER_NET = dict(n_layers=6, n_heads=4, d_model=256, dropout_attn=0.3)


@dataclass
class TrainConfig:
    """Fields of the training engine, shared by every stage (see the module docstring)."""

    # -- optimisation --
    steps: int = _f(30_000, "total optimizer steps (the cosine schedule spans them)")
    batch_size: int = _f(128, "demo windows per optimizer step **per process** (DDP: global = this x world size)")
    lr: float = _f(1e-4, "AdamW peak learning rate")
    weight_decay: float = _f(1e-6, "AdamW weight decay (the model's optim_groups exempt biases/norms)")
    betas: tuple[float, float] = _f((0.95, 0.999), "AdamW betas (MPD: 0.95, 0.999)")
    adam_eps: float = _f(1e-8, "AdamW epsilon")
    lr_schedule: str = _f("cosine", "learning-rate schedule after the linear warm-up",
                          choices=("cosine", "constant"))
    warmup_steps: int = _f(500, "linear learning-rate warm-up steps (from 0 to lr)")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this value; 0 disables clipping")
    # -- EMA of the weights (evaluation and export) --
    ema_decay: float = _f(0.999, "EMA decay of the model weights used for evaluation/export; 0 disables the EMA")
    ema_power: float = _f(0.75, "EMA warm-up: decay_k = min(ema_decay, 1 - (1+k)^-power) (MPD); 0 = fixed decay")
    # -- evaluation --
    eval_every: int = _f(1000, "evaluate in the env every this many steps (0: only at the end)", resume_ok=True)
    eval_episodes: int = _f(20, "episodes per evaluation (held-out seeds); 0 disables evaluation", resume_ok=True)
    eval_at_start: bool = _f(False, "also evaluate before the first step (e.g. a teacher-initialised student)",
                             resume_ok=True)
    eval_max_steps: int = _f(0, "max env steps per eval episode; 0 = the task's default horizon", resume_ok=True)
    heldout_data: str = _f("", "a dataset of the same task with other demo seeds: at every evaluation the training "
                               "loss of the EMA weights on its windows and on as many training windows is logged "
                               "(eval/heldout_loss, eval/train_loss), at fixed noise: over-fitting shows as a "
                               "growing gap. '' disables", resume_ok=True)
    heldout_windows: int = _f(4096, "windows of each set the held-out loss is measured on (a fixed, seeded choice)",
                              resume_ok=True)
    # -- checkpoints and logging --
    ckpt_every: int = _f(1000, "write RUN_DIR/checkpoints/{step_N,last}.pt every this many steps", resume_ok=True)
    keep_checkpoints: int = _f(3, "periodic step_N.pt files kept (last.pt and best.pt are always kept); 0 = all",
                               resume_ok=True)
    log_every: int = _f(50, "log training scalars every this many steps", resume_ok=True)
    logger: str = _f("csv", "TorchRL logger backend (tensorboard/wandb must be installed)",
                     choices=("csv", "tensorboard", "wandb", "none"), resume_ok=True)
    progress: bool = _f(True, "show a tqdm progress bar with the loss and last success rate", resume_ok=True)
    # -- runtime --
    seed: int = _f(0, "seed of model init, data sampling and loss noise (rank r uses seed + r for the latter)")
    device: str = _f("auto", "torch device: auto (cuda:LOCAL_RANK if available, else cpu), cpu, cuda, cuda:1...",
                     resume_ok=True)
    num_threads: int = _f(0, "torch.set_num_threads for this run; 0 keeps torch's default", resume_ok=True)
    # -- image augmentation --
    crop_pad: int = _f(0, "random-shift augmentation of training images: pad each image by this many pixels "
                          "(edge copies) and crop it back at a random offset, one offset per window; 0 disables. "
                          "Training samples only, never evaluation (Diffusion Policy's random crop)")

    #: preset name -> field overrides of this class's defaults (module docstring); each subclass holds its own
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    @classmethod
    def preset(cls, name: str = "cpu-small", **overrides) -> "TrainConfig":
        """The config of preset ``name`` (a key of ``cls.PRESETS``) with ``overrides``, validated."""
        if name not in cls.PRESETS:
            raise ValueError(f"unknown preset {name!r} for {cls.__name__}; choose from {sorted(cls.PRESETS)}")
        return cls(**{**cls.PRESETS[name], **overrides})

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if "choices" in f.metadata:
                _check(v in f.metadata["choices"], f.name, f"must be one of {f.metadata['choices']}, got {v!r}")
        self.betas = tuple(float(b) for b in self.betas)
        _check(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")
        _check(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        _check(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        _check(self.weight_decay >= 0, "weight_decay", f"must be >= 0, got {self.weight_decay}")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), "betas",
               f"must be two values in [0, 1), got {self.betas}")
        _check(self.adam_eps > 0, "adam_eps", "must be > 0")
        _check(self.warmup_steps >= 0, "warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        if self.warmup_steps >= self.steps > 1:  # legal, but rarely meant: say so once, at the config
            warnings.warn(f"warmup_steps {self.warmup_steps} >= steps {self.steps}: the learning rate rises for "
                          f"the whole run and never reaches lr={self.lr} (the cosine decay never starts); give "
                          f"--warmup-steps below --steps", UserWarning, stacklevel=3)
        _check(self.grad_clip >= 0, "grad_clip", f"must be >= 0 (0 disables), got {self.grad_clip}")
        _check(0 <= self.ema_decay < 1, "ema_decay", f"must be in [0, 1), got {self.ema_decay}")
        _check(self.ema_power >= 0, "ema_power", f"must be >= 0, got {self.ema_power}")
        for name in ("eval_every", "eval_episodes", "eval_max_steps", "ckpt_every", "keep_checkpoints",
                     "num_threads", "crop_pad"):
            _check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        _check(self.log_every >= 1, "log_every", f"must be >= 1, got {self.log_every}")
        _check(self.heldout_windows >= 1, "heldout_windows", f"must be >= 1, got {self.heldout_windows}")


@dataclass
class _ImageFields:
    """Image-encoder fields of the networks that read pixels (teacher, Diffusion Policy); unused without pixels."""

    image_encoder: str = _f("resnet18", "image backbone per camera: resnet18 (FRMD Sec. IV, ResNet-18 with GroupNorm) "
                            "or conv (the small ConvEncoder of cpu-pixels)", choices=("resnet18", "conv"))
    image_width: int = _f(64, "channels of the image backbone (the ResNet's first stage; every ConvEncoder layer)")
    image_keypoints: int = _f(32, "spatial-softmax keypoints of the image backbone")
    image_feature_dim: int = _f(128, "image features per camera and frame")

    def _check_image(self):
        for name in ("image_width", "image_keypoints", "image_feature_dim"):
            _check(getattr(self, name) >= 1, name, f"must be >= 1, got {getattr(self, name)}")

    def image_network_kwargs(self) -> dict[str, Any]:
        """The image arguments of ``MPDDenoiser`` / ``DiffusionUnet`` from these fields (``image_feature_dim`` and
        the ``ObservationEncoder`` options in ``encoder_kwargs``)."""
        return {"image_feature_dim": int(self.image_feature_dim),
                "encoder_kwargs": {"image_backbone": self.image_encoder, "base_width": int(self.image_width),
                                   "num_keypoints": int(self.image_keypoints)}}


@dataclass
class _ModelFields:
    """ProDMP transformer denoiser fields shared by the teacher and the student (MPDDenoiser kwargs)."""

    backbone: str = _f("transformer", "denoiser backbone: transformer (MPD's causal decoder, the paper's), encoder "
                       "(full attention, sigma-token read-out; cpu-small), encoder_pool (mean read-out); "
                       "light/mlp are FRMD Table II's ablation", choices=("transformer", "encoder", "encoder_pool",
                                                                          "light", "mlp"))
    n_layers: int = _f(6, "transformer layers")
    n_heads: int = _f(4, "attention heads")
    d_model: int = _f(256, "transformer width")
    dropout_attn: float = _f(0.3, "attention dropout")
    num_basis: int = _f(12, "ProDMP basis functions per DoF (plus the goal); 12 fits a 12-step chunk exactly")
    horizon: int = _f(12, "action-chunk length H (must match the dataset windows)")
    frame_stack: int = _f(3, "observation frames m (must match the dataset windows)")
    relative_goal: bool = _f(True, "the ProDMP goal is an offset from the previous action y0 (MPD's); "
                             "--no-relative-goal: an absolute goal")
    init_token: bool = _f(True, "the denoiser sees the initial conditions (y0, dy0); --no-init-token hides the "
                          "previous action from it (the chunk still starts there), needs --no-relative-goal "
                          "(docs/teacher.md)")

    def _check_model(self):
        _check(self.n_layers >= 1, "n_layers", f"must be >= 1, got {self.n_layers}")
        _check(self.d_model >= 4 and self.d_model % 2 == 0, "d_model",  # the sigma embedding is sin/cos pairs
               f"must be an even width >= 4, got {self.d_model}")
        _check(self.n_heads >= 1 and self.d_model % self.n_heads == 0, "n_heads",
               f"must be >= 1 and divide d_model={self.d_model}, got {self.n_heads}")
        _check(0 <= self.dropout_attn < 1, "dropout_attn", f"must be in [0, 1), got {self.dropout_attn}")
        _check(self.num_basis >= 1, "num_basis", f"must be >= 1, got {self.num_basis}")
        _check(self.horizon >= 1, "horizon", f"must be >= 1, got {self.horizon}")
        _check(self.frame_stack >= 1, "frame_stack", f"must be >= 1, got {self.frame_stack}")
        _check(self.init_token or not self.relative_goal, "init_token",
               "False needs relative_goal False: a relative goal is an offset from y0, which the denoiser must "
               "then see (docs/calibration.md, Trap 5); with --relative-goal give --init-token too (the "
               "cpu-small and cpu-long presets hide it)")


@dataclass
class TeacherConfig(_ImageFields, _ModelFields, TrainConfig):
    """MPD teacher: the engine fields plus the denoiser and its evaluation sampler."""

    sigma_min: float = _f(0.05, "smallest training/sampling noise level (MPD)")
    sigma_max: float = _f(10.0, "largest training/sampling noise level (MPD)")
    eval_sampler: str = _f("ddim", "sampler used by the teacher during evaluation",
                           choices=("euler", "heun", "ddim", "dpmpp_2m"), resume_ok=True)
    eval_num_steps: int = _f(10, "sampler steps during evaluation (paper: ~10)", resume_ok=True)

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "micro": {**_MICRO, **_MICRO_NET, "eval_num_steps": 2},
        "cpu-small": {**_CPU, **_CPU_TEACHER_NET, **_BLIND},
        "cpu-long": {**_CPU, **_CPU_LONG, **_CPU_TEACHER_NET, **_BLIND},
        "cpu-pixels": {**_CPU, **_CPU_TEACHER_NET, **_CPU_PIXELS},
        "paper": {**_PAPER, **_PAPER_NET, "ema_decay": 0.999}}

    def __post_init__(self):
        TrainConfig.__post_init__(self)
        self._check_model()
        self._check_image()
        _check(0 < self.sigma_min < self.sigma_max, "sigma_min",
               f"must satisfy 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}")
        _check(self.eval_num_steps >= 1, "eval_num_steps", f"must be >= 1, got {self.eval_num_steps}")


@dataclass
class DistillConfig(TrainConfig):
    """FRMD consistency distillation (Algorithm 1): the engine fields plus the CD knobs.

    The student's architecture is copied from the teacher checkpoint (it is initialised from its weights),
    so there are no model-size fields here.
    """

    num_scales: int = _f(40, "N: size of the Karras sigma discretisation on [sigma_min, sigma_max]")
    schedule: str = _f("karras", "sigma discretisation of the CD grid (Karras rho=7 or exponential)",
                       choices=("karras", "exponential"))
    skip: int = _f(2, "k: the teacher ODE estimate jumps k intervals")
    levels: str = _f("all", "online levels: all (every level above sigma_min is trained; the k-1 next to it "
                     "target sigma_min) or eq12 (n ~ U[1, N-k] as written, t_2..t_k untrained; docs/frmd.md)",
                     choices=("all", "eq12"))
    teacher_steps: str = _f("one", "teacher estimate: one solver update over the k intervals, or k updates",
                            choices=("one", "k"))
    teacher_solver: str = _f("euler", "teacher ODE solver for the k-step estimate",
                             choices=("euler", "heun", "ddim"))
    metric: str = _f("l2", "consistency distance d", choices=("l2", "pseudo_huber"))
    weighting: str = _f("uniform", "lambda(sigma_n): uniform or iCT's 1/(sigma_{n+k}-sigma_n)",
                        choices=("uniform", "ict"))
    boundary_beta: float = _f(100.0, "beta of the boundary scalings (Eq. 11): confines the start-up inconsistency "
                              "of a teacher-initialised student to the lowest grid interval (docs/frmd.md)")
    boundary_gamma: float = _f(0.5, "gamma of the boundary scalings")
    target_ema: float = _f(0.95, "mu of the EMA target theta- <- mu theta- + (1-mu) theta (TorchRL SoftUpdate eps)")
    teacher_ema: bool = _f(True, "initialise the student from (and distil) the teacher's EMA weights")
    student_dropout: float = _f(0.0, "student attention dropout (the teacher runs in eval mode)")
    freeze_encoder: bool = _f(False, "keep the student's observation encoder (state MLP, image backbone) at the "
                              "teacher's weights: distillation trains the rest of the network on the teacher's "
                              "features (docs/frmd.md)")
    eval_num_steps: int = _f(1, "consistency sampling steps during evaluation (1 = FRMD)", resume_ok=True)

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "micro": {**_MICRO, "num_scales": 10},
        "cpu-small": {**_CPU, **_CPU_DISTILL},
        "cpu-long": {**_CPU, **_CPU_DISTILL},
        "cpu-pixels": {**_CPU, **_CPU_DISTILL, "crop_pad": _CPU_PIXELS["crop_pad"]},
        "paper": {**_PAPER, "target_ema": 0.95, "eval_at_start": True}}

    def __post_init__(self):
        TrainConfig.__post_init__(self)
        _check(self.num_scales >= 2, "num_scales", f"must be >= 2, got {self.num_scales}")
        _check(1 <= self.skip < self.num_scales, "skip", f"must be in [1, num_scales), got {self.skip}")
        _check(self.boundary_beta > 0, "boundary_beta", f"must be > 0, got {self.boundary_beta}")
        _check(self.boundary_gamma > 0, "boundary_gamma", f"must be > 0, got {self.boundary_gamma}")
        _check(0 <= self.target_ema < 1, "target_ema", f"must be in [0, 1), got {self.target_ema}")
        _check(0 <= self.student_dropout < 1, "student_dropout", f"must be in [0, 1), got {self.student_dropout}")
        _check(self.eval_num_steps >= 1, "eval_num_steps", f"must be >= 1, got {self.eval_num_steps}")


@dataclass
class DPConfig(_ImageFields, TrainConfig):
    """Diffusion Policy baseline: the engine fields plus exactly the knobs its builder reads (no transformer
    fields: the baseline is a 1-D conv U-Net, Chi et al. 2023)."""

    # -- data windows --
    horizon: int = _f(12, "action-chunk length H (must match the dataset windows; divisible by 2^(levels-1))")
    frame_stack: int = _f(3, "observation frames m (must match the dataset windows)")
    # -- network --
    d_model: int = _f(256, "U-Net size class when down_dims is empty: >= 256 paper widths (256 512 1024), >= 128 "
                           "cpu-small (64 128 256), else micro (16 32 64)")
    down_dims: tuple[int, ...] = _f((), "U-Net channel widths, one per level (Chi et al.: 256 512 1024); empty: "
                                        "from d_model")
    kernel_size: int = _f(5, "temporal kernel of the U-Net's conv blocks")
    n_groups: int = _f(8, "GroupNorm groups of the U-Net's conv blocks (must divide every width)")
    # -- diffusion --
    num_train_timesteps: int = _f(100, "DDPM training timesteps")
    mask_padding: bool = _f(False, "leave padded chunk steps (action_is_pad) out of the loss (Chi et al. keep them)")
    eval_sampler: str = _f("ddim", "sampler during evaluation: DDIM (eta = 0) or the full DDPM chain",
                           choices=("ddim", "ddpm"), resume_ok=True)
    eval_num_steps: int = _f(10, "DDIM inference steps during evaluation", resume_ok=True)

    # d_model picks the U-Net widths (micro 16-64, cpu-small 64-256, paper 256-1024)
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "micro": {**_MICRO, "d_model": 32, "num_train_timesteps": 10, "eval_num_steps": 2},
        "cpu-small": {**_CPU, "d_model": 128},
        "cpu-long": {**_CPU, **_CPU_LONG, "d_model": 128},
        "cpu-pixels": {**_CPU, "d_model": 128, **_CPU_PIXELS},
        "paper": {**_PAPER, "d_model": 256}}

    def __post_init__(self):
        TrainConfig.__post_init__(self)
        self._check_image()
        _check(self.horizon >= 1, "horizon", f"must be >= 1, got {self.horizon}")
        _check(self.frame_stack >= 1, "frame_stack", f"must be >= 1, got {self.frame_stack}")
        _check(self.d_model >= 1, "d_model", f"must be >= 1, got {self.d_model}")
        self.down_dims = tuple(int(c) for c in self.down_dims)
        _check(all(c > 0 for c in self.down_dims), "down_dims", f"must be positive widths, got {self.down_dims}")
        _check(self.kernel_size >= 1 and self.kernel_size % 2 == 1, "kernel_size",
               f"must be odd and >= 1 (same padding), got {self.kernel_size}")
        _check(self.n_groups >= 1, "n_groups", f"must be >= 1, got {self.n_groups}")
        _check(self.num_train_timesteps >= 2, "num_train_timesteps", "must be >= 2")
        _check(self.eval_num_steps >= 1, "eval_num_steps", f"must be >= 1, got {self.eval_num_steps}")


def check_finite_config(cfg: TrainConfig) -> None:
    """Raise ``ValueError`` for a NaN/inf float field (``--lr inf`` would only fail after the first step)."""
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        values = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ValueError(f"invalid config: {f.name} must be finite, got {value}")


def config_from_dict(cls: type, data: dict) -> TrainConfig:
    """Rebuild a config from ``dataclasses.asdict`` output (unknown keys raise, missing keys use defaults)."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    return cls(**data)


def resume_mismatches(saved: dict, current: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """Fields (not marked ``resume_ok``) whose value differs between a checkpoint's config and ``current``.

    Returns ``{name: (saved_value, current_value)}``; empty when resuming is allowed.
    """
    out = {}
    for f in fields(current):
        if f.metadata.get("resume_ok"):
            continue
        cur = getattr(current, f.name)
        # a field added after the checkpoint was written counts as its default
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        old = saved.get(f.name, default)
        if isinstance(cur, tuple) and isinstance(old, (list, tuple)):
            old = tuple(old)
        if old != cur:
            out[f.name] = (old, cur)
    return out


#: the config fields that define how a validation success rate is measured (not when): runs resumed with other
#: values measure their later evaluations another way, so their earlier best is not comparable
EVAL_PROTOCOL = ("eval_episodes", "eval_max_steps", "eval_num_steps", "eval_sampler")


def eval_protocol_changes(saved: dict, current: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """The :data:`EVAL_PROTOCOL` fields of ``current`` whose value differs from a checkpoint's config ``saved``
    (``{name: (saved_value, current_value)}``; a field the checkpoint lacks counts as its default)."""
    out = {}
    for f in fields(current):
        if f.name in EVAL_PROTOCOL:
            old, cur = saved.get(f.name, f.default), getattr(current, f.name)
            if old != cur:
                out[f.name] = (old, cur)
    return out


def _arg_type(tp):
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[int, ...]: one or more values
            return args[0], "+"
        return args[0], len(args)
    return tp, None


def add_config_args(parser: argparse.ArgumentParser, cls: type, *, group: str | None = None) -> None:
    """Expose every field of the config dataclass ``cls`` as ``--field-name`` with its help text.

    Defaults are ``None`` (= "keep the preset's value"); :func:`config_from_args` applies the overrides.
    Booleans get ``--flag/--no-flag``.
    """
    hints = typing.get_type_hints(cls)
    g = parser.add_argument_group(group or f"{cls.__name__} fields (override the preset)")
    for f in fields(cls):
        tp, n = _arg_type(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_ = f"{f.metadata.get('help', '')} [class default: {default}]"
        kw: dict[str, Any] = dict(dest=f.name, default=None, help=help_)
        if tp is bool:
            g.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
            continue
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if n is not None:
            kw["nargs"] = n
        g.add_argument(flag, type=tp, **kw)


def config_from_args(base: TrainConfig, namespace: argparse.Namespace) -> TrainConfig:
    """``base`` with every field given on the command line replaced (validated again)."""
    over = {f.name: getattr(namespace, f.name) for f in fields(base)
            if getattr(namespace, f.name, None) is not None}
    return dataclasses.replace(base, **over)
