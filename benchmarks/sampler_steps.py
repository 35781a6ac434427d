"""One teacher checkpoint under several samplers and step counts, on the validation seeds, both exploration types.

What it answers: is the teacher at 10 steps worse than its own 1-step output, and does any sampler change that
(``docs/teacher.md`` §Basketball)? Validation seeds only (200000, ...), so nothing is selected on the test seeds.

Usage::

    python benchmarks/sampler_steps.py results/medium/metaworld_basketball-v3/teacher_s0 \\
        --task metaworld/basketball-v3 --episodes 40 --out steps.json
"""

from __future__ import annotations

import argparse
import sys

import torch
from torchrl.envs.utils import ExplorationType

from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.evaluation import evaluate, load_policy, wilson_interval
from torchrl_frmd.files import check_writable_arg, json_text, marker
from torchrl_frmd.tasks import validation_seeds

SETTINGS = [("dpmpp_2m", 1), ("dpmpp_2m", 3), ("dpmpp_2m", 10), ("euler", 10), ("heun", 10)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="teacher run directory or checkpoint")
    p.add_argument("--task", default=None, help="task (default: the checkpoint's)")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.out:
        check_writable_arg(p, a.out, "evaluation", hint="give a new file name for --out")  # before the rollouts
    torch.set_num_threads(1)
    seeds = validation_seeds(a.episodes)
    out = {}
    for sampler, steps in SETTINGS:
        policy, ckpt = load_policy(a.run, num_steps=steps, sampler=sampler)
        task = a.task or (ckpt.get("metadata") or {}).get("task")
        for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
            policy.set_seed(seeds[0])
            res = evaluate(policy, task, seeds=seeds, exploration_type=mode, progress=False, compute_metrics=False,
                           record=False)
            s = sum(bool(x) for x in res.success)
            lo, hi = wilson_interval(s, len(seeds))
            key = f"{sampler}/{steps}/{str(mode).split('.')[-1]}"
            out[key] = [s, lo, hi]
            print(f"{key}: {s}/{len(seeds)} [{lo:.2f}, {hi:.2f}]", flush=True)
    if a.out:
        atomic_write_text(a.out, json_text({**marker("evaluation"), **out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
