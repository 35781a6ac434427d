"""TorchRL ``LossModule``s of FRMD: the MPD teacher's denoising loss and consistency distillation.

Both losses read **normalised** dataset windows (``docs/design.md``) and optimise plain ``nn.Module``
denoisers ``D(x, sigma, observation, init_pos, init_vel, pixels=None) -> (traj, params)`` through
TorchRL's functional parameters.
"""

from torchrl_frmd.losses.consistency import (ConsistencyDistillationLoss, check_same_deployment, consistency_grid,
                                             pseudo_huber_distance)
from torchrl_frmd.losses.mpd import MPDLoss
from torchrl_frmd.losses.windows import WindowKeys, fixed_noise_loss, optimised_loss

__all__ = ["WindowKeys", "fixed_noise_loss", "optimised_loss", "MPDLoss", "ConsistencyDistillationLoss",
           "check_same_deployment", "consistency_grid", "pseudo_huber_distance"]
