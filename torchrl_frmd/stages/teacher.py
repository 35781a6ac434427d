"""The MPD teacher stage: ``MPDDenoiser`` + ``MPDLoss`` on the demo windows, evaluated as ``MPDTeacher``."""

from __future__ import annotations

from torch import nn

from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.losses import MPDLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.presets import TeacherConfig
from torchrl_frmd.stages.base import Stage, TrainingSetup
from torchrl_frmd.teacher import MPDTeacher

__all__ = ["build", "STAGE"]


def build(dataset, cfg: TeacherConfig) -> TrainingSetup:
    """Denoiser + ``MPDLoss`` + teacher policy and loss factories for a demo dataset (the teacher stage's builder)."""
    info = DatasetInfo.of(dataset)
    info.check(cfg)
    denoiser = MPDDenoiser(info.obs_dim if info.use_state else None, info.action_dim, horizon=cfg.horizon,
                           obs_frames=cfg.frame_stack, dt=info.dt, backbone=cfg.backbone, n_layers=cfg.n_layers,
                           n_heads=cfg.n_heads, d_model=cfg.d_model, dropout_attn=cfg.dropout_attn,
                           num_basis=cfg.num_basis, relative_goal=cfg.relative_goal, init_token=cfg.init_token,
                           image_shape=info.image_shape if info.use_pixels else None,
                           **(cfg.image_network_kwargs() if info.use_pixels else {}))
    normalizer = dataset.normalizer

    def loss_factory(model: nn.Module) -> MPDLoss:
        return MPDLoss(model, sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max)

    def policy_factory(model: nn.Module) -> nn.Module:
        return MPDTeacher(model, normalizer, info.dt, num_steps=cfg.eval_num_steps, sampler=cfg.eval_sampler,
                          sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max)

    return TrainingSetup(loss_factory(denoiser), denoiser, None, {}, policy_factory, loss_factory)


STAGE = Stage(
    name="teacher", kind="teacher", config=TeacherConfig, build=build, policy=MPDTeacher,
    method="teacher",
    # the same checkpoint at 1 step too: without that row nobody can tell what distillation added
    evaluations={"teacher": {"label": "MPD teacher"}, "teacher-1": {"label": "teacher, 1 step", "num_steps": 1}},
    description="train the MPD teacher (ProDMP transformer denoiser, EDM loss) on a demo dataset")
