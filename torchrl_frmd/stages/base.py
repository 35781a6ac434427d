"""What a stage is: the :class:`Stage` record and the :class:`TrainingSetup` its builder returns.

Builder protocol (``Stage.build(dataset, cfg, **inputs) -> TrainingSetup``): ``dataset`` is a
``torchrl_frmd.data.dataset.DemoDataset`` (``.sample()``, ``.normalizer``, ``.info``, ``.metadata``) already
sharded for this rank, ``cfg`` an instance of ``Stage.config``, ``inputs`` the checkpoint paths of the stages
named in ``Stage.inputs`` (e.g. ``teacher=`` for distillation). A builder raises a clear ``ValueError`` when the
dataset does not fit (:meth:`~torchrl_frmd.data.info.DatasetInfo.check`) and returns:

================  ===========================================================================================
loss_module       a TorchRL ``LossModule``; ``loss_module(batch)`` returns a TensorDict whose ``loss_*``
                  entries are summed and optimised; other scalar entries are logged as diagnostics
model             the ``nn.Module`` whose parameters are optimised, EMA'd and exported (shares its
                  ``Parameter`` objects with the loss, as ``convert_to_functional`` does); ``model.config``
                  (a dict, if present) is stored as ``model_config``; ``model.optim_groups(wd)`` if present
                  gives the AdamW groups
target_updater    ``SoftUpdate(loss_module, eps=mu)`` or ``None``; built once, before the engine
checkpoint_extra  dict of plain data stored under ``extra`` (e.g. the teacher path); may be ``None``
policy_factory    ``policy_factory(model) -> TensorDictModule`` building the env policy (raw obs in,
                  env-scale ``"action_chunk"`` out) around an (EMA) model, for evaluation; may be ``None``
loss_factory      ``loss_factory(model) -> LossModule``: the stage's training loss, as configured, around
                  another copy of the model (the EMA weights), for the held-out loss of the evaluations
                  (``TrainConfig.heldout_data``); ``None`` when the stage has no such loss to report
================  ===========================================================================================
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, NamedTuple

from torch import nn

from torchrl_frmd.presets import TrainConfig

__all__ = ["Stage", "TrainingSetup"]


class TrainingSetup(NamedTuple):
    """What a stage builder returns (see the module docstring's builder protocol)."""

    loss_module: nn.Module
    model: nn.Module
    target_updater: Any = None
    checkpoint_extra: dict | None = None
    policy_factory: Callable[[nn.Module], nn.Module] | None = None
    loss_factory: Callable[[nn.Module], nn.Module] | None = None


@dataclasses.dataclass(frozen=True, repr=False)
class Stage:
    """One training method, as a plugin of the engine, the CLI, ``frmd evaluate`` and the suite.

    Attributes:
        name: registry, preset and CLI name (``frmd train NAME``), e.g. ``"frmd"``.
        kind: the ``kind`` of its checkpoints (checked on resume and load), e.g. ``"frmd"``.
        config: its config dataclass (a :class:`~torchrl_frmd.presets.TrainConfig` subclass), which holds the
            stage's presets (``config.PRESETS``: ``micro``, ``cpu-small``, ``paper``).
        build: ``build(dataset, cfg, **inputs) -> TrainingSetup`` (module docstring).
        policy: the policy class its checkpoints rebuild (``policy.from_checkpoint_dict(ckpt, **overrides)``);
            its ``checkpoint_kind`` must be ``kind``.
        inputs: stages whose selected checkpoint this one trains from, passed to ``build`` by name
            (distillation: ``("teacher",)``, so ``run_stage("frmd", ..., teacher=PATH)``).
        method: name of its run directories and result rows in ``frmd bench suite`` (default: ``name``).
        evaluations: the suite's evaluation rows of one trained run, ``{row: {"label": ..., **overrides}}``
            (``overrides`` go to the policy, e.g. ``{"num_steps": 1}``); default: one row ``method``.
        description: one line, shown by ``frmd train --help``.
        windows: ``windows(cfg, **inputs) -> (horizon, frame_stack)``, the demo windows (chunk length H,
            observation frames m) it trains on; default (``None``): the config's ``horizon`` and ``frame_stack``
            fields. Distillation reads them from the teacher checkpoint, whose network the student copies.
    """

    name: str
    kind: str
    config: type
    build: Callable[..., TrainingSetup]
    policy: type
    inputs: tuple[str, ...] = ()
    method: str = ""
    evaluations: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    description: str = ""
    windows: Callable[..., tuple[int, int]] | None = None

    def __post_init__(self):
        if not (isinstance(self.config, type) and issubclass(self.config, TrainConfig)):
            raise TypeError(f"stage {self.name!r}: config must be a TrainConfig subclass, got {self.config!r}")
        names = {f.name for f in dataclasses.fields(self.config)}
        if self.windows is None and not {"horizon", "frame_stack"} <= names:
            raise TypeError(f"stage {self.name!r}: {self.config.__name__} has no horizon/frame_stack fields, so the "
                            "stage must say which demo windows it trains on (windows=...)")
        declared = getattr(self.policy, "checkpoint_kind", None)
        if declared is not None and declared != self.kind:  # one name: what the stage writes is what loads it
            raise ValueError(f"stage {self.name!r} writes checkpoints of kind {self.kind!r} but its policy "
                             f"{self.policy.__name__} loads kind {declared!r}")
        if not self.method:
            object.__setattr__(self, "method", self.name)
        if not self.evaluations:
            object.__setattr__(self, "evaluations", {self.method: {"label": self.description or self.method}})

    def __repr__(self) -> str:
        return (f"Stage(name={self.name!r}, kind={self.kind!r}, config={self.config.__name__}, "
                f"policy={self.policy.__name__}, inputs={self.inputs!r}, method={self.method!r})")

    def preset(self, name: str = "cpu-small", **overrides) -> TrainConfig:
        """``self.config.preset(name, **overrides)``: its config class's preset (validated)."""
        return self.config.preset(name, **overrides)

    def data_windows(self, cfg: TrainConfig, **inputs) -> tuple[int, int]:
        """``(horizon, frame_stack)`` of the demo windows this stage trains on with ``cfg`` and ``inputs``."""
        if self.windows is None:
            return int(cfg.horizon), int(cfg.frame_stack)
        horizon, frame_stack = self.windows(cfg, **inputs)
        return int(horizon), int(frame_stack)
