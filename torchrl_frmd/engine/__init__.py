"""The training engine, in parts: one offline loop for every stage, knowing none of them.

=====================  =====================================================================================
module                 what it holds
=====================  =====================================================================================
``engine.loop``        :class:`Engine`: the optimiser step, periodic evaluation, the EMA, logging
``engine.optim``       AdamW groups, the warm-up + cosine schedule, the weight EMA
``engine.state``       the checkpoint payload, writing / rotating ``step_N.pt``, ``last.pt``, ``best.pt``, exact
                       resume (RNG streams through ``torchrl.checkpoint.GlobalRNGState``)
``engine.history``     ``eval_history.jsonl`` and the logger buffer (scalars committed with checkpoints)
``engine.distributed`` torchrun set-up, rank-0 broadcast, the coalesced gradient all-reduce
=====================  =====================================================================================

The engine trains a ``(loss_module, model, target_updater)`` triple on a sampler; what a method *is* (its
network, loss, policy and config) lives in :mod:`torchrl_frmd.stages`, which builds that triple and calls
the engine (:func:`torchrl_frmd.stages.run_stage`).
"""

from torchrl_frmd.engine.distributed import DistContext, init_distributed
from torchrl_frmd.engine.loop import Engine, NonFiniteLossError, TrainingInterrupted, TrainResult
from torchrl_frmd.engine.optim import make_ema, warmup_cosine_schedule
from torchrl_frmd.engine.state import ResumeError

__all__ = ["Engine", "TrainResult", "NonFiniteLossError", "TrainingInterrupted", "ResumeError", "DistContext",
           "init_distributed", "warmup_cosine_schedule", "make_ema"]
