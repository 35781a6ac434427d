"""Re-score a finished suite run's selected checkpoints under another exploration type, on the same test seeds.

``frmd bench suite`` scores every method under TorchRL's ``DETERMINISTIC`` exploration, i.e. from one fixed
initial latent (:func:`torchrl_frmd.policy.fixed_latent`). A single latent is a point estimate of a sampler:
this script re-runs the final evaluation of each task's checkpoints (the ones in ``task_result.json``) under
``RANDOM`` exploration (fresh noise per call, from a generator seeded with the first episode seed, so a re-run
gives the same numbers) or with the zero latent, and prints one table with Wilson 95 % intervals::

    python benchmarks/reevaluate_suite.py results/2026-12-15 --latent random     # or: zero, fixed
    python benchmarks/reevaluate_suite.py results/2026-12-15 --latent random --tasks maniskill/PushCube-v1

Results go to ``TASK_DIR/eval_<latent>/<method>_s0.json`` (skipped when present, so the script resumes).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import torch
from torchrl.envs.utils import ExplorationType

from torchrl_frmd.evaluation import EvalResult, evaluate, load_policy, wilson_interval
from torchrl_frmd.tasks import eval_seeds

METHODS = {"teacher": ("teacher", None), "teacher-1": ("teacher", 1), "frmd": ("frmd", None), "dp": ("dp", None)}


def rescore(task_dir: pathlib.Path, latent: str, threads: int = 1) -> dict[str, EvalResult]:
    res = json.loads((task_dir / "task_result.json").read_text())
    seeds = eval_seeds(int(res["episodes"]))
    out_dir = task_dir / f"eval_{latent}"
    out_dir.mkdir(exist_ok=True)
    results = {}
    for method, (ckpt_key, num_steps) in METHODS.items():
        path = out_dir / f"{method}_s0.json"
        if not path.exists():
            torch.set_num_threads(threads)
            policy, _ = load_policy(res["checkpoints"][ckpt_key], num_steps=num_steps)
            mode = ExplorationType.RANDOM if latent == "random" else ExplorationType.DETERMINISTIC
            if latent == "random":
                policy.set_seed(seeds[0])
            else:
                policy.set_deterministic_latent(latent)
            ev = evaluate(policy, res["task"], seeds=seeds, exploration_type=mode, progress=False)
            ev.info.update(checkpoint=res["checkpoints"][ckpt_key], latent=latent)
            ev.to_json(str(path))
        results[method] = EvalResult.from_json(str(path))
    return results


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=pathlib.Path, help="a `frmd bench suite` results directory")
    p.add_argument("--latent", choices=["random", "zero", "fixed"], default="random")
    p.add_argument("--tasks", nargs="*", default=None, help="task ids (default: every finished task)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    dirs = sorted(d for d in a.results.iterdir() if (d / "task_result.json").exists())
    if a.tasks:
        wanted = {t.replace("/", "_") for t in a.tasks}
        dirs = [d for d in dirs if d.name in wanted]
    print(f"| task | {' | '.join(METHODS)} |")
    print("|---" * (len(METHODS) + 1) + "|")
    for d in dirs:
        res = rescore(d, a.latent, a.threads)
        cells = []
        for m in METHODS:
            r = res[m]
            lo, hi = wilson_interval(r.num_successes, r.num_episodes)
            cells.append(f"{100 * r.success_rate:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        print(f"| {json.loads((d / 'task_result.json').read_text())['task']} | {' | '.join(cells)} |", flush=True)


if __name__ == "__main__":
    main()
