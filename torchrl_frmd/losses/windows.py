"""The demo-window keys the losses read (``docs/design.md``), and a loss over a fixed set of windows."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_frmd import keys as K


@dataclass
class WindowKeys:
    """The demo-window keys both losses read (``docs/design.md``); each loss's ``_AcceptedKeys`` extends it."""

    observation: NestedKey = K.OBSERVATION
    pixels: NestedKey = K.PIXELS
    action_chunk: NestedKey = K.ACTION_CHUNK
    action_is_pad: NestedKey = K.ACTION_IS_PAD
    init_pos: NestedKey = K.INIT_POS
    init_vel: NestedKey = K.INIT_VEL


def optimised_loss(loss_td: TensorDictBase) -> torch.Tensor:
    """The scalar a loss module's output stands for: the sum of its ``loss_*`` entries (the other entries are
    diagnostics), as the engine optimises it.

    Raises:
        KeyError: no ``loss_*`` entry. ValueError: an entry is not reduced to a scalar.
    """
    loss_keys = [k for k in loss_td.keys() if isinstance(k, str) and k.startswith("loss_")]
    if not loss_keys:
        raise KeyError(f"the loss module returned no 'loss_*' entry (keys: {list(loss_td.keys())})")
    loss = sum(loss_td.get(k) for k in loss_keys)
    if loss.ndim:
        raise ValueError(f"loss entries must be scalars (reduced), got shape {tuple(loss.shape)}")
    return loss


@torch.no_grad()
def fixed_noise_loss(loss: TensorDictModuleBase, windows: TensorDictBase, *, seed: int = 0,
                     batch_size: int = 512) -> float:
    """The mean over ``windows`` of ``loss``'s optimised value (:func:`optimised_loss`), with
    the global RNG seeded by ``seed`` first: the same noise draws (levels and eps) for the same windows at every
    call, so two models, or one model on two sets of windows of the same size, are scored at equal noise. The
    loss and the networks it holds (TorchRL keeps a functional loss's network outside its registered children)
    run in eval mode (no dropout) and are left in the mode they were in; the caller keeps the RNG state it needs
    (e.g. ``torchrl_frmd.engine.state.isolated_rng``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_frmd.losses import MPDLoss
        >>> from torchrl_frmd.networks import MPDDenoiser
        >>> loss = MPDLoss(MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32, dropout_attn=0.5))
        >>> w = TensorDict({"observation": torch.randn(8, 3, 5), "action_chunk": torch.rand(8, 12, 2),
        ...                 ("mp", "init_pos"): torch.zeros(8, 2), ("mp", "init_vel"): torch.zeros(8, 2)}, [8])
        >>> fixed_noise_loss(loss, w, batch_size=3) == fixed_noise_loss(loss, w, batch_size=3)
        True
        >>> loss.actor_network.training  # the network's mode is restored
        True
    """
    n = windows.shape[0]
    if n == 0:
        raise ValueError("fixed_noise_loss needs at least one window")
    held = [loss, *(m for m in vars(loss).values() if isinstance(m, nn.Module))]
    modes = [m.training for m in held]
    for m in held:
        m.eval()
    try:
        torch.manual_seed(seed)
        total = 0.0
        for i in range(0, n, batch_size):
            part = windows[i:i + batch_size]
            out = loss(part.clone())
            total += float(optimised_loss(out)) * part.shape[0]
    finally:
        for m, mode in zip(held, modes):
            m.train(mode)
    return total / n
