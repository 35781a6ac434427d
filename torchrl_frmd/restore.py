"""Rebuilding a policy from a checkpoint: the one template every policy class inherits, and the kind table.

A checkpoint (:mod:`torchrl_frmd.checkpoint`) says which policy it holds by its ``kind``. A policy class
declares the kind it loads (``checkpoint_kind``) and the network class it rebuilds (``model_class``); defining
such a class records it in :data:`POLICY_KINDS`, so ``policy_class(ckpt["kind"])`` finds it with no knowledge of
how it was trained (the training stages live floors above, ``docs/design.md``). The template
(:meth:`RestoreTemplate.from_checkpoint_dict`) is the same for every policy: the network from ``model_config``
with the EMA weights, the normaliser, the control period, then the run's options (``checkpoint_options``).

Examples:
    >>> class Mine(RestoreTemplate):
    ...     checkpoint_kind = "mine-doctest"
    >>> policy_class("mine-doctest") is Mine
    True
    >>> try:
    ...     policy_class("nope")
    ... except ValueError as e:
    ...     "no policy class loads checkpoints of kind 'nope'" in str(e)
    True
    >>> _ = POLICY_KINDS.pop("mine-doctest")
"""

from __future__ import annotations

import os
from typing import Any

from torch import nn

from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.keys import env_setup
from torchrl_frmd.normalize import Normalizer

__all__ = ["RestoreTemplate", "policy_class", "checkpoint_weights", "checkpoint_dt"]

#: checkpoint ``kind`` -> the policy class that loads it (filled as the classes are defined)
POLICY_KINDS: dict[str, type] = {}


def policy_class(kind: str) -> type:
    """The policy class that loads checkpoints of ``kind``.

    Raises:
        ValueError: no class defined so far declares that kind (the message lists the known ones).
    """
    if kind not in POLICY_KINDS:
        known = ", ".join(sorted(POLICY_KINDS)) or "none"
        raise ValueError(f"no policy class loads checkpoints of kind {kind!r} (known kinds: {known}); import the "
                         "module that defines it first")
    return POLICY_KINDS[kind]


class RestoreTemplate:
    """The checkpoint side of a policy: ``from_checkpoint`` / ``from_checkpoint_dict`` and their parts.

    A subclass that sets ``checkpoint_kind`` in its own body is recorded in :data:`POLICY_KINDS` (a later class
    of the same kind replaces an earlier one, as a re-imported module does).
    """

    #: the checkpoint ``kind`` the class loads (``from_checkpoint`` refuses other kinds)
    checkpoint_kind: str | None = None
    #: the network class rebuilt from the checkpoint's ``model_config`` (``model_class.from_config``)
    model_class: type | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        kind = cls.__dict__.get("checkpoint_kind")
        if kind is not None:
            POLICY_KINDS[kind] = cls

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, use_ema: bool = True, **overrides):
        """Rebuild the policy from a checkpoint file or a run directory (``best.pt``, else ``last.pt``).

        ``overrides`` replace constructor options (``num_steps``, ``sampler``, ``clip``...; ``None`` values are
        ignored); by default the run's evaluation settings (:meth:`checkpoint_options`) are used. ``use_ema``
        picks the EMA weights (the ones to deploy) when the checkpoint has them. Raises
        :class:`~torchrl_frmd.checkpoint.CheckpointError` on a missing, corrupt or other-kind file.
        """
        return cls.from_checkpoint_dict(load_checkpoint(path, expected_kind=cls.checkpoint_kind), use_ema=use_ema,
                                        **overrides)

    @classmethod
    def from_checkpoint_dict(cls, ckpt: dict, *, use_ema: bool = True, **overrides):
        """Like :meth:`from_checkpoint` on an already-loaded payload (:func:`torchrl_frmd.checkpoint.load_checkpoint`).

        The template: the network from ``model_config`` (:meth:`model_from_checkpoint`), the normaliser
        (``Normalizer.from_state_dict``), the control period (:func:`checkpoint_dt`), then
        ``cls(network, normaliser, dt, **options)`` in eval mode, whose ``env_kwargs`` are the observations and the
        controller of the training data (:func:`~torchrl_frmd.keys.env_setup` of the checkpoint's ``metadata``:
        mode, image size, camera, control mode), what an evaluation env must give it.
        """
        model = cls.model_from_checkpoint(ckpt, use_ema=use_ema)
        normalizer = Normalizer.from_state_dict(ckpt.get("normalizer"))
        options = {**cls.checkpoint_options(ckpt), **{k: v for k, v in overrides.items() if v is not None}}
        policy = cls(model, normalizer, checkpoint_dt(ckpt), **options).eval()
        policy.env_kwargs = env_setup(ckpt.get("metadata"))
        policy.task = (ckpt.get("metadata") or {}).get("task")
        return policy

    @classmethod
    def model_from_checkpoint(cls, ckpt: dict, *, use_ema: bool = True) -> nn.Module:
        """The network of a checkpoint: ``model_class.from_config(model_config)`` with its EMA (or raw) weights."""
        config = ckpt.get("model_config") or (ckpt.get("config") or {}).get("model")
        if not isinstance(config, dict) or cls.model_class is None:
            raise ValueError(f"the checkpoint has no 'model_config': it was not written for a {cls.__name__}")
        model = cls.model_class.from_config(config)
        try:
            model.load_state_dict(checkpoint_weights(ckpt, use_ema=use_ema))
        except RuntimeError as e:
            raise ValueError(f"the checkpoint's weights do not fit its model_config: {e}") from e
        return model.eval()

    @classmethod
    def checkpoint_options(cls, ckpt: dict) -> dict[str, Any]:
        """Constructor options recorded by the training run (e.g. its evaluation sampler); none by default."""
        return {}


def checkpoint_weights(ckpt: dict, *, use_ema: bool = True) -> dict:
    """The state dict to deploy from a checkpoint payload: ``ema`` when present and ``use_ema``, else ``model``."""
    state = ckpt.get("ema") if use_ema and ckpt.get("ema") is not None else ckpt.get("model")
    if state is None:
        raise ValueError("the checkpoint has neither 'ema' nor 'model' weights")
    return state


def checkpoint_dt(ckpt: dict) -> float:
    """The control period of a checkpoint: ``metadata["dt"]``, else the run config's or the model config's."""
    meta, config = ckpt.get("metadata") or {}, ckpt.get("config") or {}
    dt = meta.get("dt", config.get("dt", (ckpt.get("model_config") or {}).get("dt")))
    if dt is None:
        raise ValueError("the checkpoint records no control period 'dt' (metadata, config or model_config)")
    return float(dt)
