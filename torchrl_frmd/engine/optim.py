"""The optimiser side of the engine: AdamW parameter groups, the warm-up + cosine schedule, the weight EMA.

Pure torch, no TensorDict: each piece is a function over modules and optimisers, used by
:class:`torchrl_frmd.engine.Engine` and testable on its own.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["warmup_cosine_schedule", "make_ema", "optimizer_groups", "update_ema"]


def optimizer_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: ``model.optim_groups(weight_decay)`` when the model defines it (MPD's decay / no-decay
    split), else one group of every trainable parameter.

    Examples:
        >>> groups = optimizer_groups(torch.nn.Linear(2, 1), 0.1)
        >>> len(groups), len(groups[0]["params"]), groups[0]["weight_decay"]
        (1, 2, 0.1)
    """
    if hasattr(model, "optim_groups"):
        return list(model.optim_groups(weight_decay))
    return [{"params": [p for p in model.parameters() if p.requires_grad], "weight_decay": weight_decay}]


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
    ``ema <- d_k ema + (1 - d_k) theta``. Buffers are copied from the model, never averaged
    (:func:`update_ema`).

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


@torch.no_grad()
def update_ema(ema: torch.optim.swa_utils.AveragedModel | None, model: nn.Module) -> None:
    """One EMA update of the weights after an optimiser step; the buffers are copied, not averaged."""
    if ema is None:
        return
    ema.update_parameters(model)
    for b_ema, b in zip(ema.module.buffers(), model.buffers()):
        b_ema.copy_(b)
