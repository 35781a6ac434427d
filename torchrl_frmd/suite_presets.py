"""The presets of ``frmd bench suite`` (:mod:`torchrl_frmd.suite`): how many demos, test episodes and training
seeds per task, which stage preset every stage trains with, and the latency protocol's sizes.

Presets (:data:`SUITE_PRESETS`; the stage presets they name are in :mod:`torchrl_frmd.presets`):

=========  ======================================================================================
micro      seconds per task: 3 demos, micro networks (30 steps), 2 episodes of <= 40 steps, in-process
           latency with 5 calls. Tests and smoke runs only; its numbers mean nothing.
cpu-small  a small CPU: 100 demos, cpu-small stage presets with teacher 3000 steps, Diffusion Policy
           3000 (the same optimiser steps), distillation 1000 on top of the teacher; batch 128, 1 thread;
           40 test episodes, 1 training seed, isolated latency (30 + 300 calls, 1 thread). Its time per task:
           ``docs/results.md``.
cpu-long   the medium and hard tiers' budget: cpu-small with the cpu-long stage presets, teacher and Diffusion
           Policy 15 000 steps each (validation every 2500; the teacher blind to the previous action), distillation
           1000 on top of the teacher; 50 held-out demos per task, whose loss the teacher and Diffusion Policy log
           at each validation.
cpu-pixels cpu-small's budget and sizes from RGB + proprioception: 100 demos recorded with ``--obs
           proprio+pixels --image-size 64`` (the simulator's default camera), the ``cpu-pixels`` stage presets
           (small conv encoder, 2 frames, 4 px random shifts), 40 test episodes.
paper      GPU: 100 demos, paper stage presets (30k steps, batch 128), 20 episodes, seeds 0, 1, 2.
=========  ======================================================================================
"""

from __future__ import annotations

import dataclasses

__all__ = ["SuitePreset", "SUITE_PRESETS"]


@dataclasses.dataclass(frozen=True)
class SuitePreset:
    """One suite preset (module docstring).

    Attributes:
        stage_preset: the :mod:`torchrl_frmd.presets` preset of every training stage.
        num_demos: demos collected per task. episodes: final evaluation episodes per method and seed.
        seeds: training seeds. eval_max_steps: episode limit of every evaluation (``None``: the task's).
        threads: ``torch.set_num_threads`` for training and evaluation.
        latency_warmup, latency_iters, latency_rounds: latency protocol sizes (``docs/protocol.md`` §Timing
        procedure); latency_isolated: fresh process.
        stage_overrides: ``{"teacher"|"frmd"|"dp": {field: value}}`` on top of the stage presets.
        obs, image_size, camera: what the demos record (``frmd collect --obs --image-size --camera``; the camera
            ``None`` is the simulator's default); a frozen dataset (``--data-root``) must have the same ``obs``.
        heldout_demos: demos of other seeds (from ``HELDOUT_SEED_BASE``) collected per task (or found frozen as
            ``DATA_ROOT/<task slug>_heldout``); the stages that train from demos alone (teacher, Diffusion
            Policy) log their loss on them at every evaluation (``--heldout-data``, ``docs/data.md`` §5); 0: none.
    """

    stage_preset: str
    num_demos: int
    episodes: int
    seeds: tuple = (0,)
    eval_max_steps: int | None = None
    threads: int = 1
    latency_warmup: int = 30
    latency_iters: int = 300
    latency_rounds: int = 10
    latency_isolated: bool = True
    stage_overrides: dict = dataclasses.field(default_factory=dict)
    obs: str = "state"
    image_size: int = 84
    camera: str | None = None
    heldout_demos: int = 0


_MICRO_STAGE = {"eval_max_steps": 40, "progress": False}
# the CPU presets distil 1000 steps on top of the teacher
_CPU_FRMD = {"steps": 1000, "warmup_steps": 100, "eval_every": 500}
SUITE_PRESETS = {
    "micro": SuitePreset("micro", num_demos=3, episodes=2, seeds=(0,), eval_max_steps=40, latency_warmup=2,
                         latency_iters=5, latency_rounds=1, latency_isolated=False,
                         stage_overrides={"teacher": dict(_MICRO_STAGE), "frmd": dict(_MICRO_STAGE),
                                          "dp": dict(_MICRO_STAGE)}),
    # sized for a small CPU: teacher and Diffusion Policy 3000 optimiser steps each, CD 1000 on top of the
    # teacher, plus training-time (validation) and final (40 test episodes) evaluations (docs/results.md)
    "cpu-small": SuitePreset("cpu-small", num_demos=100, episodes=40, seeds=(0,),
                             stage_overrides={"frmd": dict(_CPU_FRMD)}),
    # cpu-small at five times the teacher and Diffusion Policy steps (docs/teacher.md §Budget)
    "cpu-long": SuitePreset("cpu-long", num_demos=100, episodes=40, seeds=(0,), heldout_demos=50,
                            stage_overrides={"frmd": dict(_CPU_FRMD)}),
    # cpu-small's budget from RGB + proprioception (FRMD Sec. III-A): 64 px images of the default camera
    "cpu-pixels": SuitePreset("cpu-pixels", num_demos=100, episodes=40, seeds=(0,), obs="proprio+pixels",
                              image_size=64,
                              stage_overrides={"frmd": dict(_CPU_FRMD)}),
    "paper": SuitePreset("paper", num_demos=100, episodes=20, seeds=(0, 1, 2), threads=0),
}
