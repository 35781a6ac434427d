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

Every name resolves on first access (module ``__getattr__``, like the package's own lazy API), so
``from torchrl_frmd.train import Engine`` imports the engine only, not the stages or the simulators.
"""

from __future__ import annotations

import importlib

from torchrl_frmd.data.info import DatasetInfo

#: public name -> the module that defines it now
_MOVED = {
    **dict.fromkeys(["Engine", "TrainResult", "NonFiniteLossError", "TrainingInterrupted", "ResumeError", "DistContext",
                     "init_distributed", "warmup_cosine_schedule", "make_ema"], "torchrl_frmd.engine"),
    "check_finite_config": "torchrl_frmd.presets",
    **dict.fromkeys(["TrainingSetup", "rollout_evaluator", "run_stage"], "torchrl_frmd.stages"),
    "build_teacher_training": "torchrl_frmd.stages.teacher",
    **dict.fromkeys(["cli_train", "cli_train_teacher", "cli_distill", "cli_train_dp"], "torchrl_frmd.stages.cli"),
}

__all__ = [*_MOVED, "check_dataset_fits", "image_shape"]


def __getattr__(name: str):
    if name in _MOVED:
        value = getattr(importlib.import_module(_MOVED[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check_dataset_fits(dataset, cfg) -> None:
    """Raise ``ValueError`` when the dataset's windows do not fit the config: ``DatasetInfo.of(dataset).check(cfg)``."""
    return DatasetInfo.of(dataset).check(cfg)


def image_shape(dataset) -> tuple[int, int, int]:
    """``(3, h, w)`` of the dataset's pixel observations: ``DatasetInfo.of(dataset).image_shape``."""
    shape = DatasetInfo.of(dataset).image_shape
    if shape is None:
        raise ValueError("the dataset has pixels but its metadata gives neither shapes['pixels'] nor image_size")
    return shape
