"""The stage registry: method name -> lazy import string of its :class:`~torchrl_frmd.stages.Stage`.

A *stage* is one training method (the MPD teacher, FRMD distillation, Diffusion Policy, or yours). The engine
entry point (:func:`torchrl_frmd.stages.run_stage`), the training CLI and ``frmd bench suite`` find a stage here
by name and import its module only then -- the pattern of :mod:`torchrl_frmd.cli`; a new method registers itself
(:func:`register_stage`) and no other module changes (``docs/design.md``, *How to add a method*). Importing this
module imports no stage, but consulting it does: ``tests/test_layers.py`` counts its import strings as arrows to
the stages, so only the stages and the floors above them use it (loading a policy goes by the checkpoint's kind,
:mod:`torchrl_frmd.restore`, instead).

Examples:
    >>> stage_names()[:3]
    ['teacher', 'frmd', 'dp']
    >>> get_stage("frmd").kind, get_stage("frmd").method
    ('frmd', 'frmd')
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["STAGE_TARGETS", "register_stage", "unregister_stage", "get_stage", "stage_names"]

#: stage name -> ``"module:attribute"`` of its Stage object (or the object itself, once registered so)
STAGE_TARGETS: dict[str, Any] = {
    "teacher": "torchrl_frmd.stages.teacher:STAGE",
    "frmd": "torchrl_frmd.stages.distill:STAGE",
    "dp": "torchrl_frmd.stages.dp:STAGE",
}
_LOADED: dict[str, Any] = {}


def register_stage(name: str, target: Any, *, replace: bool = False) -> None:
    """Register a stage under ``name``: a ``"module:attribute"`` string (imported on first use) or the object.

    Raises:
        ValueError: ``name`` is taken (pass ``replace=True`` to override it) or the string is malformed.
    """
    if name in STAGE_TARGETS and not replace:
        raise ValueError(f"a stage named {name!r} is already registered ({STAGE_TARGETS[name]!r})")
    if isinstance(target, str) and ":" not in target:
        raise ValueError(f"a stage target must look like 'package.module:attribute', got {target!r}")
    STAGE_TARGETS[name] = target
    _LOADED.pop(name, None)


def unregister_stage(name: str) -> None:
    """Remove a registered stage (e.g. a test's); unknown names are ignored."""
    STAGE_TARGETS.pop(name, None)
    _LOADED.pop(name, None)


def stage_names() -> list[str]:
    """Registered stage names, in registration order (the order of reports and of ``frmd --help``)."""
    return list(STAGE_TARGETS)


def get_stage(name: str):
    """The Stage registered as ``name``, importing its module on first use.

    Raises:
        ValueError: no stage of that name (the message lists the registered ones).
    """
    if name not in STAGE_TARGETS:
        raise ValueError(f"unknown stage {name!r}; registered stages: {', '.join(STAGE_TARGETS)}")
    if name not in _LOADED:
        target = STAGE_TARGETS[name]
        if isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
        if getattr(target, "name", name) != name:
            raise ValueError(f"stage registered as {name!r} calls itself {target.name!r}")
        _LOADED[name] = target
    return _LOADED[name]
