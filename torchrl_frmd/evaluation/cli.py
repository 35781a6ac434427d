"""``frmd evaluate``: load a checkpoint (:func:`~torchrl_frmd.evaluation.load.load_policy`), roll it out
(:func:`~torchrl_frmd.evaluation.rollout.evaluate`) and print or write its
:class:`~torchrl_frmd.evaluation.results.EvalResult`."""

from __future__ import annotations

import argparse
import sys

import torch
from torchrl.envs.utils import ExplorationType

from torchrl_frmd.checkpoint import CheckpointError
from torchrl_frmd.evaluation.load import load_policy
from torchrl_frmd.evaluation.rollout import evaluate
from torchrl_frmd.files import check_writable
from torchrl_frmd.tasks import eval_seeds, validation_seeds

__all__ = ["cli"]


def _ckpt_task(ckpt) -> str | None:
    meta = ckpt.get("metadata") if isinstance(ckpt, dict) else None
    if isinstance(meta, dict):
        return meta.get("task")
    return None


def cli(argv: list[str] | None = None) -> int:
    """``frmd evaluate CHECKPOINT [--task T] [--episodes 20] [--out results.json]``."""
    p = argparse.ArgumentParser(prog="frmd evaluate", description=cli.__doc__)
    p.add_argument("checkpoint", help="a .pt checkpoint or a run directory (of any registered stage: teacher, ...)")
    p.add_argument("--kind", default=None, help="expected checkpoint kind, e.g. teacher, frmd, dp (else an error)")
    p.add_argument("--task", default=None, help="task (default: the task the checkpoint was trained on)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (seeds 100000, 100001, ...)")
    p.add_argument("--split", choices=["test", "validation"], default="test",
                   help="episode seeds: test (100000+, for reported numbers) or validation (200000+, the seeds "
                        "that select best.pt and hyper-parameters)")
    p.add_argument("--exploration", choices=["deterministic", "random"], default="deterministic",
                   help="TorchRL exploration type: deterministic (the fixed initial latent) or random (sampled noise, "
                        "from a generator seeded with the first episode seed)")
    p.add_argument("--num-steps", type=int, default=None,
                   help="sampler steps (teacher, dp; the student's multistep consistency steps); default: the run's")
    p.add_argument("--n-exec", type=int, default=None,
                   help="actions executed per policy call, at the training rate (default: the whole chunk, the "
                        "policy's horizon)")
    p.add_argument("--upsample", type=int, default=1,
                   help="run the controller K times faster and the ProDMP chunk at dt/K (ManiSkill absolute "
                        "controllers; docs/design.md, Control-rate upsampling)")
    p.add_argument("--camera", default=None,
                   help="render camera (default: the one the policy was trained on; another one is refused)")
    p.add_argument("--image-size", type=int, default=None,
                   help="image size (default: the policy's training size; another one is refused)")
    p.add_argument("--num-envs", type=int, default=1, help="episodes in parallel (ParallelEnv workers)")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=None, help="write the full results as JSON here")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.threads < 1:
        p.error(f"--threads must be >= 1, got {a.threads}")
    torch.set_num_threads(a.threads)
    try:
        if a.out:  # before the evaluation: never a user's file, a checkpoint or a directory (results not lost)
            check_writable(a.out, "evaluation", hint="give a new file name for --out")
        policy, ckpt = load_policy(a.checkpoint, kind=a.kind, num_steps=a.num_steps)
        if a.upsample != 1 and hasattr(policy, "set_upsample"):
            policy.set_upsample(a.upsample)  # a policy without it is refused by evaluate, naming the reason
        task = a.task or _ckpt_task(ckpt)
        if task is None:
            p.error("the checkpoint does not name its task: pass --task")
        seeds = (validation_seeds if a.split == "validation" else eval_seeds)(a.episodes)
        exploration = ExplorationType.RANDOM if a.exploration == "random" else ExplorationType.DETERMINISTIC
        if a.exploration == "random" and hasattr(policy, "set_seed"):
            policy.set_seed(seeds[0])  # the noise of a re-run is the same (as benchmarks/reevaluate_suite.py seeds it)
        n_exec = None if a.n_exec is None else a.n_exec * a.upsample  # counted in fine steps
        res = evaluate(policy, task, a.episodes, seeds=seeds, max_steps=a.max_steps, num_envs=a.num_envs,
                       n_exec=n_exec, exploration_type=exploration, progress=not a.no_progress,
                       control_upsample=a.upsample, camera=a.camera, image_size=a.image_size)
    except (CheckpointError, ValueError, FileExistsError) as e:
        print(f"frmd evaluate: error: {e}", file=sys.stderr)
        return 1
    s = res.summary()
    lo, hi = s["ci95"]
    print(f"{task}: success {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} "
          f"(Wilson 95% [{lo:.2f}, {hi:.2f}]), mean length {s['mean_length']:.1f}, "
          f"policy call p50 {s['call_ms']['p50']:.2f} ms")
    m = s["metrics"]
    if "nonsmooth_robust/all" in m:
        print(f"  non-smooth (robust, 5 mm / cm^-1) {m['nonsmooth_robust/all']:.1f}, "
              f"literal (m^-1) {m['nonsmooth_literal/all']:.1f}, LDLJ {m['ldlj/all']:.2f}")
    if a.out:
        res.to_json(a.out)
        print(f"wrote {a.out}")
    return 0
