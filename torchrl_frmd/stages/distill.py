"""The FRMD distillation stage (Algorithm 1 of FRMD): a teacher checkpoint in, the one-step ``FRMDActor`` out."""

from __future__ import annotations

import torch
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_frmd.actor import FRMDActor
from torchrl_frmd.checkpoint import load_checkpoint, weights_fingerprint
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.losses import ConsistencyDistillationLoss
from torchrl_frmd.networks import ConsistencyModel, MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.presets import DistillConfig
from torchrl_frmd.stages.base import Stage, TrainingSetup
from torchrl_frmd.teacher import MPDTeacher

__all__ = ["build", "check_fits_teacher", "teacher_windows", "STAGE"]


def build(dataset, cfg: DistillConfig, *, teacher) -> TrainingSetup:
    """Student, consistency-distillation loss, EMA target and ``FRMDActor`` factory from a teacher checkpoint.

    The stage builder (protocol of :mod:`torchrl_frmd.stages.base`).

    Args:
        dataset: the demo ``DemoDataset`` the teacher was trained on (``.normalizer``, ``.info``).
        cfg: a :class:`torchrl_frmd.presets.DistillConfig`.

    Keyword Args:
        teacher: a ``kind="teacher"`` checkpoint payload (:func:`torchrl_frmd.checkpoint.load_checkpoint`), or a
            path to one / to a teacher run directory.

    Returns:
        ``TrainingSetup(loss_module, model, target_updater, checkpoint_extra, policy_factory)``: the
        :class:`~torchrl_frmd.losses.ConsistencyDistillationLoss`, the student
        :class:`~torchrl_frmd.networks.ConsistencyModel` (initialised from the teacher's weights, EMA'd and
        exported by the engine), the ``SoftUpdate(loss, eps=cfg.target_ema)`` target updater (the engine steps
        it after every optimiser step), ``{"teacher": path, "teacher_step": ...}``, and ``model -> FRMDActor``.

    Raises:
        ValueError: the dataset does not fit the teacher (dims, dt, horizon, frame stack, normalisation).
    """
    teacher_ckpt = _teacher_checkpoint(teacher)
    net, t_norm, t_dt = MPDTeacher.parts_from_checkpoint(teacher_ckpt, use_ema=cfg.teacher_ema)
    info = DatasetInfo.of(dataset)
    info.check(cfg)
    check_fits_teacher(net, t_norm, t_dt, info, dataset.normalizer)
    t_cfg = teacher_ckpt.get("config") or {}
    sigma_min, sigma_max = float(t_cfg.get("sigma_min", 0.05)), float(t_cfg.get("sigma_max", 10.0))

    # Student = a copy of the teacher's weights (FRMD §III-D); only its dropout may differ (the target
    # branch shares its masks, see the loss), so it is rebuilt from the config with that rate.
    student_net = MPDDenoiser.from_config({**net.config, "dropout_attn": float(cfg.student_dropout)})
    student_net.load_state_dict(net.state_dict())
    if cfg.freeze_encoder:  # the teacher's features, fixed: CD's gradients then reach only the denoiser
        student_net.encoder.requires_grad_(False)
    student = ConsistencyModel(student_net, sigma_min=sigma_min, sigma_max=sigma_max, beta=cfg.boundary_beta,
                               gamma=cfg.boundary_gamma).train()
    loss = ConsistencyDistillationLoss(
        student, net, num_scales=cfg.num_scales, schedule=cfg.schedule, skip=cfg.skip, levels=cfg.levels,
        solver=cfg.teacher_solver, teacher_steps=cfg.teacher_steps, metric=cfg.metric, weighting=cfg.weighting,
        use_pixels=bool(net.uses_pixels))
    # μ = 0 (iCT-style "target = student") is tau = 1; SoftUpdate warns for eps < 0.5, so pass tau there.
    if cfg.target_ema >= 0.5:
        updater = SoftUpdate(loss, eps=cfg.target_ema)
    else:
        updater = SoftUpdate(loss, tau=1 - cfg.target_ema)
    normalizer = dataset.normalizer

    def policy_factory(model: nn.Module) -> FRMDActor:
        return FRMDActor(model, normalizer, t_dt, num_steps=cfg.eval_num_steps, use_pixels=bool(net.uses_pixels),
                         use_state=bool(net.uses_state))

    extra = {"teacher": str(teacher_ckpt.get("path", "")), "teacher_step": int(teacher_ckpt.get("step", 0) or 0),
             "teacher_ema": bool(cfg.teacher_ema),
             # what --resume checks (engine.state.resume): the run goes on only from the weights it started from
             "inputs": {"teacher": weights_fingerprint(net.state_dict())}}
    return TrainingSetup(loss, student, updater, extra, policy_factory)


def _teacher_checkpoint(teacher) -> dict:
    ckpt = teacher if isinstance(teacher, dict) else load_checkpoint(teacher, expected_kind="teacher")
    if ckpt.get("kind") != "teacher":
        raise ValueError(f"expected a teacher checkpoint, got kind={ckpt.get('kind')!r}")
    return ckpt


def teacher_windows(cfg: DistillConfig, *, teacher) -> tuple[int, int]:
    """``(horizon, frame_stack)`` of the teacher's network: the student copies it, so it trains on its windows.

    ``teacher`` is a teacher checkpoint payload or a path to one / to its run directory.
    """
    model_config = _teacher_checkpoint(teacher).get("model_config") or {}
    missing = [k for k in ("horizon", "obs_frames") if k not in model_config]
    if missing:
        raise ValueError(f"the teacher checkpoint's model_config lacks {missing}: it does not say its windows")
    return int(model_config["horizon"]), int(model_config["obs_frames"])


def check_fits_teacher(teacher: MPDDenoiser, t_norm: Normalizer, t_dt: float, info: DatasetInfo,
                       normalizer: Normalizer) -> None:
    """Raise ``ValueError`` unless the dataset is the one the teacher was trained on (dims, windows, dt, stats)."""
    checks = [("obs_dim", teacher.obs_dim, info.obs_dim), ("action_dim", teacher.action_dim, info.action_dim),
              ("frame_stack", teacher.obs_frames, info.frame_stack), ("horizon", teacher.horizon, info.horizon)]
    for name, want, got in checks:
        if got is not None and want is not None and int(got) != int(want):
            raise ValueError(f"the dataset's {name}={got} does not match the teacher's {name}={want}")
    if info.dt is not None and abs(info.dt - t_dt) > 1e-9:
        raise ValueError(f"the dataset's dt={info.dt} does not match the teacher's dt={t_dt}")
    for name in ("obs_loc", "obs_scale", "action_min", "action_max"):
        a, b = getattr(normalizer, name), getattr(t_norm, name)
        if a.shape != b.shape or not torch.allclose(a.float(), b.float(), rtol=1e-5, atol=1e-6):
            raise ValueError(f"the dataset's normaliser ({name}) differs from the teacher's: distil on the demo "
                             "dataset the teacher was trained on")


STAGE = Stage(
    name="frmd", kind="frmd", config=DistillConfig, build=build, policy=FRMDActor, inputs=("teacher",),
    method="frmd",
    evaluations={"frmd": {"label": "FRMD (1 step)"}},
    description="distil an MPD teacher into the one-step FRMD consistency student (Algorithm 1)",
    windows=teacher_windows)
