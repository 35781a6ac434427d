"""Evaluation: roll a chunk policy out on fixed seeds and record success, paths and timings.

=================  ===========================================================================================
:mod:`.results`    :class:`EvalResult` (per-episode records, summaries, JSON) and :func:`wilson_interval`
:mod:`.rollout`    :func:`evaluate` (the TorchRL rollout harness) and :func:`rollout_evaluator` (the engine's
                   in-training callback)
:mod:`.load`       :func:`load_policy`: a checkpoint's kind -> its policy class, never the training stages
:mod:`.cli`        ``frmd evaluate``
=================  ===========================================================================================
"""

from torchrl_frmd.evaluation.load import load_policy
from torchrl_frmd.evaluation.results import EVAL_FORMAT_VERSION, EvalResult, wilson_interval
from torchrl_frmd.evaluation.rollout import evaluate, rollout_evaluator

__all__ = ["EvalResult", "EVAL_FORMAT_VERSION", "wilson_interval", "evaluate", "rollout_evaluator", "load_policy"]
