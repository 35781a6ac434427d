"""The Diffusion Policy stage: the conv U-Net baseline on the same windows, encoder and engine as FRMD."""

from __future__ import annotations

from torch import nn

from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionPolicyLoss, DiffusionUnet, dp_size_for
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.presets import DPConfig
from torchrl_frmd.stages.base import Stage, TrainingSetup

__all__ = ["build", "STAGE"]


def build(dataset, cfg: DPConfig) -> TrainingSetup:
    """The builder of ``frmd train-dp`` (:mod:`torchrl_frmd.stages.base` builder protocol).

    Returns a :class:`~torchrl_frmd.stages.base.TrainingSetup`: (``DiffusionPolicyLoss``, the ``DiffusionUnet``
    (optimised and EMA'd), no target updater, ``{}``, a policy factory building a :class:`DiffusionPolicy`
    with the config's ``eval_sampler`` and ``eval_num_steps``, and the loss factory of the held-out loss).
    """
    info = DatasetInfo.of(dataset)
    info.check(cfg)
    down_dims = dp_size_for(cfg)
    levels = len(down_dims)
    if cfg.horizon % (2 ** (levels - 1)):
        raise ValueError(f"Diffusion Policy's U-Net halves the chunk {levels - 1} times: horizon={cfg.horizon} must "
                         f"be divisible by {2 ** (levels - 1)}")
    model = DiffusionUnet(info.obs_dim if info.use_state else None, info.action_dim, horizon=cfg.horizon,
                          obs_frames=cfg.frame_stack, image_shape=info.image_shape if info.use_pixels else None,
                          down_dims=down_dims, kernel_size=cfg.kernel_size, n_groups=cfg.n_groups,
                          **(cfg.image_network_kwargs() if info.use_pixels else {}))
    T = cfg.num_train_timesteps
    norm, dt, steps, sampler = dataset.normalizer, info.dt, min(cfg.eval_num_steps, T), cfg.eval_sampler

    def policy_factory(m: nn.Module) -> DiffusionPolicy:
        return DiffusionPolicy(m, norm, dt, num_steps=steps, sampler=sampler, num_train_timesteps=T)

    def loss_factory(m: nn.Module) -> DiffusionPolicyLoss:
        return DiffusionPolicyLoss(m, num_train_timesteps=T, mask_padding=cfg.mask_padding)

    return TrainingSetup(loss_factory(model), model, None, {}, policy_factory, loss_factory)


STAGE = Stage(
    name="dp", kind="dp", config=DPConfig, build=build, policy=DiffusionPolicy,
    method="dp", evaluations={"dp": {"label": "Diffusion Policy"}},
    description="train the Diffusion Policy baseline (Chi et al. 2023: DDPM over chunks, 1-D conv U-Net)")
