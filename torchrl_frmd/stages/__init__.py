"""Training methods as plugins: one module per method, found through :mod:`torchrl_frmd.registry`.

=================  =========  =========  ======================================================================
stage (registry)   kind       method     what it trains
=================  =========  =========  ======================================================================
``teacher``        teacher    teacher    the MPD teacher (:mod:`.teacher`)
``frmd``           frmd       frmd       the one-step FRMD student from a teacher checkpoint (:mod:`.distill`)
``dp``             dp         dp         the Diffusion Policy baseline (:mod:`.dp`)
=================  =========  =========  ======================================================================

*kind* is what its checkpoints say (``frmd evaluate`` picks the policy class by it), *method* names its run
directories and result rows in ``frmd bench suite``. Every stage module defines a :class:`Stage` called
``STAGE``: its config class and presets, its builder (dataset + config -> :class:`TrainingSetup`) and its policy
class. :func:`run_stage` trains any of them; ``docs/design.md`` (*How to add a method*) shows a new one.

Examples:
    >>> from torchrl_frmd.registry import get_stage
    >>> stage = get_stage("teacher")
    >>> stage.kind, stage.policy.__name__, sorted(stage.evaluations)
    ('teacher', 'MPDTeacher', ['teacher', 'teacher-1'])
    >>> stage.preset("micro").n_layers
    2
"""

from torchrl_frmd.registry import get_stage, register_stage, stage_names, unregister_stage
from torchrl_frmd.stages.base import Stage, TrainingSetup
from torchrl_frmd.stages.run import build_stage, checkpoint_metadata, finish_stage, run_stage

__all__ = ["Stage", "TrainingSetup", "run_stage", "finish_stage", "build_stage", "checkpoint_metadata",
           "get_stage", "register_stage", "unregister_stage", "stage_names"]
