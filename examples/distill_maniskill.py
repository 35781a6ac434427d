"""FRMD end to end on a ManiSkill task (CPU simulation): demos -> MPD teacher -> distillation -> evaluation.

    python examples/distill_maniskill.py                                  # PushCube-v1, small CPU budget
    python examples/distill_maniskill.py --task maniskill/PlugCharger-v1  # the paper's smoothness task
    python examples/distill_maniskill.py --preset micro --episodes 2      # smoke test

The pipeline is the one of ``examples/distill_metaworld.py`` (read that file: every stage, flag and output is
the same); only the defaults differ: a ManiSkill task (``pd_joint_pos`` control, 8-D joint-position actions,
dt = 0.05 s), and ``WORKDIR = runs/distill_maniskill``. ManiSkill runs on its CPU backend here
(``torchrl_frmd.envs`` wraps it for TorchRL; rendering is not needed for state observations).
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from distill_metaworld import main  # noqa: E402  (the shared pipeline)

DEFAULTS = ["--task", "maniskill/PushCube-v1", "--workdir", "runs/distill_maniskill"]

if __name__ == "__main__":
    # later flags win in argparse, so anything given on the command line overrides these defaults
    sys.exit(main(DEFAULTS + sys.argv[1:]))
