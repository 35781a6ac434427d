"""Baselines trained and evaluated with the same engine, encoders and data windows as FRMD."""

from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionPolicyLoss, DiffusionUnet

__all__ = ["DiffusionPolicy", "DiffusionPolicyLoss", "DiffusionUnet"]
