"""Re-score a finished suite run's selected checkpoints under another exploration type, on the same test seeds and
episode limit.

``frmd bench suite`` scores every method under TorchRL's ``DETERMINISTIC`` exploration, i.e. from one fixed
initial latent (:func:`torchrl_frmd.policy.fixed_latent`). A single latent is a point estimate of a sampler:
this script re-runs the final evaluation of each task's rows and training seeds (the checkpoint each
``eval/<row>_s<seed>.json`` was scored with) under ``RANDOM`` exploration (fresh noise per call, from a generator
seeded with the first episode seed, so a re-run gives the same numbers) or with the zero latent, and writes the
suite's success table (mean ± std over training seeds, Wilson 95 % intervals of the pooled episodes) and
smoothness table (successful and all episodes, FRMD / DP ratio) of those evaluations::

    python benchmarks/reevaluate_suite.py results/2026-12-15 --latent random     # or: zero, fixed
    python benchmarks/reevaluate_suite.py results/2026-12-15 --latent random --tasks maniskill/PushCube-v1

Evaluations go to ``TASK_DIR/eval_<latent>/<row>_s<seed>.json`` (skipped when present, so the script resumes);
the tables are printed and written to ``RESULTS/success_table_<latent>.md`` and ``smoothness_table_<latent>.md``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch
from torchrl.envs.utils import ExplorationType

from torchrl_frmd.evaluation import EvalResult, evaluate, load_policy
from torchrl_frmd.report import (check_outputs, load_task_evals, smoothness_table, success_table, task_smoothness,
                                 write_markdown)
from torchrl_frmd.suite import evaluation_rows, suite_stages
from torchrl_frmd.tasks import eval_seeds, task_slug

#: what each ``--latent`` scores, the first line of the tables it writes
EXPLORATION = {"random": "Exploration RANDOM: fresh noise per policy call, generator seeded with the first test seed.",
               "zero": "Exploration DETERMINISTIC from the zero initial latent.",
               "fixed": "Exploration DETERMINISTIC from the fixed initial latent (as the suite)."}


def rescore(task_dir: pathlib.Path, latent: str, threads: int = 1) -> tuple[dict, dict[str, list[EvalResult]]]:
    """``(task_result.json, {row: [EvalResult per training seed]})`` of one task under ``latent``."""
    res = json.loads((task_dir / "task_result.json").read_text())
    seeds = eval_seeds(int(res["episodes"]))
    scored = load_task_evals(task_dir, res)  # the suite's own evaluations name the checkpoint of every row and seed
    rows = evaluation_rows(suite_stages())
    out_dir = task_dir / f"eval_{latent}"
    out_dir.mkdir(exist_ok=True)
    results: dict[str, list[EvalResult]] = {}
    for row, runs in res["methods"].items():
        if row not in rows:
            raise ValueError(f"{task_dir}: row {row!r} of task_result.json is no evaluation row of a registered "
                             f"stage ({sorted(rows)})")
        overrides = {k: v for k, v in rows[row][1].items() if k != "label"}
        results[row] = []
        for seed, det in zip(runs, scored[row]):
            path = out_dir / f"{row}_s{seed}.json"
            if not path.exists():
                ckpt = det.info.get("checkpoint")
                if ckpt is None:
                    raise ValueError(f"{task_dir}/eval/{row}_s{seed}.json does not name its checkpoint")
                torch.set_num_threads(threads)
                policy, _ = load_policy(ckpt, **overrides)
                mode = ExplorationType.RANDOM if latent == "random" else ExplorationType.DETERMINISTIC
                if latent == "random":
                    policy.set_seed(seeds[0])
                else:
                    policy.set_deterministic_latent(latent)
                ev = evaluate(policy, res["task"], seeds=seeds, max_steps=det.info.get("max_steps"), n_exec=det.n_exec,
                              exploration_type=mode, progress=False)
                ev.info.update(checkpoint=ckpt, latent=latent)
                ev.to_json(str(path))
            results[row].append(EvalResult.from_json(str(path)))
    return res, results


def task_entry(res: dict, evals: dict[str, list[EvalResult]]) -> dict:
    """The ``task_result.json`` ``res`` with its rows' success and smoothness replaced by those of ``evals``, as
    :func:`torchrl_frmd.report.success_table` and :func:`~torchrl_frmd.report.smoothness_table` read it."""
    methods = {row: {str(seed): {"success_rate": ev.success_rate, "successes": ev.num_successes,
                                 "episodes": ev.num_episodes} for seed, ev in zip(res["methods"][row], runs)}
               for row, runs in evals.items()}
    return {**res, "methods": methods, "smoothness": task_smoothness(evals)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=pathlib.Path, help="a `frmd bench suite` results directory")
    p.add_argument("--latent", choices=["random", "zero", "fixed"], default="random")
    p.add_argument("--tasks", nargs="*", default=None, help="task ids (default: every finished task)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if not (a.results / "suite.json").is_file():
        print(f"reevaluate_suite: error: {a.results} is not a results directory of `frmd bench suite` (no "
              "suite.json)", file=sys.stderr)
        return 2
    tables = {name: a.results / f"{name}_{a.latent}.md" for name in ("success_table", "smoothness_table")}
    try:  # before the rollouts: the tables replace only this script's own
        check_outputs({path: "report" for path in tables.values()})
    except FileExistsError as e:
        print(f"reevaluate_suite: error: {e}", file=sys.stderr)
        return 2
    dirs = sorted(d for d in a.results.iterdir() if (d / "task_result.json").exists())
    if a.tasks:
        wanted = {task_slug(t) for t in a.tasks}
        dirs = [d for d in dirs if d.name in wanted]
    if not dirs:
        print(f"reevaluate_suite: error: no finished task{' of ' + ' '.join(a.tasks) if a.tasks else ''} in "
              f"{a.results}", file=sys.stderr)
        return 1
    entries = []
    try:
        for d in dirs:
            entries.append(task_entry(*rescore(d, a.latent, a.threads)))
            print(f"{entries[-1]['task']}: done", file=sys.stderr, flush=True)
    except ValueError as e:
        print(f"reevaluate_suite: error: {e}", file=sys.stderr)
        return 1
    for name, table in (("success_table", success_table(entries)), ("smoothness_table", smoothness_table(entries))):
        path = tables[name]
        write_markdown(path, f"{EXPLORATION[a.latent]}\n\n{table}")
        print(f"{table}\n\n(wrote {path})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
