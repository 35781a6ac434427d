"""Former home of the engine, the builders and the training CLIs: a facade that keeps their import paths.

The code now lives one concept per module (``docs/design.md``):

==================================================  ======================================================
``Engine``, ``TrainResult``, ``NonFiniteLossError``  :mod:`torchrl_frmd.engine` (``loop``, ``state``, ``optim``,
``ResumeError``, ``make_ema``, ...                   ``history``, ``distributed``)
``TrainingSetup``, ``run_stage``,                    :mod:`torchrl_frmd.stages`
``rollout_evaluator``
``build_teacher_training``                           :mod:`torchrl_frmd.stages.teacher`
``check_dataset_fits``, ``image_shape``              :class:`torchrl_frmd.data.info.DatasetInfo`
``cli_train_teacher``, ``cli_distill``, ...          :mod:`torchrl_frmd.stages.cli`
==================================================  ======================================================

This module sits on the top floor (it imports the engine and the stages; nothing imports it).
"""

from __future__ import annotations

from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.engine import (DistContext, Engine, NonFiniteLossError, ResumeError, TrainResult, init_distributed,
                                 make_ema, warmup_cosine_schedule)
from torchrl_frmd.stages import TrainingSetup, rollout_evaluator, run_stage
from torchrl_frmd.stages.cli import cli_distill, cli_train, cli_train_dp, cli_train_teacher
from torchrl_frmd.stages.teacher import build_teacher_training

__all__ = ["Engine", "TrainResult", "TrainingSetup", "NonFiniteLossError", "ResumeError", "DistContext",
           "init_distributed", "warmup_cosine_schedule", "make_ema", "rollout_evaluator", "run_stage",
           "build_teacher_training", "check_dataset_fits", "image_shape", "cli_train", "cli_train_teacher",
           "cli_distill", "cli_train_dp"]


def check_dataset_fits(dataset, cfg) -> None:
    """Raise ``ValueError`` when the dataset's windows do not fit the config: ``DatasetInfo.of(dataset).check(cfg)``."""
    DatasetInfo.of(dataset).check(cfg)


def image_shape(dataset) -> tuple[int, int, int]:
    """``(3, h, w)`` of the dataset's pixel observations: ``DatasetInfo.of(dataset).image_shape``."""
    shape = DatasetInfo.of(dataset).image_shape
    if shape is None:
        raise ValueError("the dataset has pixels but its metadata gives neither shapes['pixels'] nor image_size")
    return shape
