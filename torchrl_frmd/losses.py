"""TorchRL ``LossModule``s of FRMD: the MPD teacher's denoising loss and consistency distillation.

Both losses read **normalised** dataset windows (``docs/design.md``) and optimise plain ``nn.Module``
denoisers ``D(x, sigma, observation, init_pos, init_vel, pixels=None) -> (traj, params)`` through
TorchRL's functional parameters.
"""

from __future__ import annotations

# ---------------------------------------------------------------------------------------------------
# MPDLoss (teacher: denoising score matching)                     -- section owned by the teacher work
# ---------------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------------
# ConsistencyDistillationLoss (student)                           -- section owned by the student work
# ---------------------------------------------------------------------------------------------------
