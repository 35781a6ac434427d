"""FRMD end to end on one MetaWorld task: demos -> MPD teacher -> consistency distillation -> side-by-side evaluation.

    python examples/distill_metaworld.py                               # drawer-open-v3, small CPU budget
    python examples/distill_metaworld.py --task metaworld/dial-turn-v3
    python examples/distill_metaworld.py --teacher RUNS/teacher_drawer-open   # reuse a trained teacher
    python examples/distill_metaworld.py --preset paper                # the paper's 30k-step schedules (hours)
    python examples/distill_metaworld.py --preset micro --episodes 2   # smoke test (seconds, meaningless numbers)

What it does, top to bottom (every stage is skipped when its output already exists in ``--workdir``):

1. **demos**: ``--num-demos`` scripted-expert episodes (``torchrl_frmd.data.collect.collect_demos``).
2. **teacher**: the MPD teacher, trained by the project's engine (``run_stage("teacher", ...)``, what
   ``frmd train-teacher`` runs).
3. **student**: consistency distillation (Algorithm 1 of FRMD) by the same engine (``run_stage("distill", ...,
   teacher=...)``, i.e. ``frmd distill``); the engine keeps the checkpoint with the best rollout success.
4. **evaluation** on ``--episodes`` held-out seeds (``torchrl_frmd.tasks.eval_seeds``, disjoint from the demo
   seeds): FRMD (1 network evaluation per chunk), the teacher at ``--teacher-eval-steps`` (10) steps, and the
   teacher at **1** step -- without that last row nobody can tell what distillation added. Success (Wilson 95 %
   interval), latency per 12-action chunk (``torchrl_frmd.bench`` protocol: batch 1, inference mode, warm-up,
   p50), and smoothness of the end-effector path (``torchrl_frmd.metrics``).
5. a markdown table on stdout, ``results.json`` and plots in ``WORKDIR/plots/``.

Budget: the default ``--preset cpu-small`` trains the teacher for ``--teacher-steps`` and distils for
``--distill-steps`` optimiser steps, sized for a 2-core CPU; ``--preset paper`` uses the paper's 30k steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time


@dataclasses.dataclass
class Config:
    task: str = "metaworld/drawer-open-v3"  # MetaWorld v3 task id
    preset: str = "cpu-small"  # engine preset of both training stages: micro | cpu-small | paper
    workdir: str = "runs/distill_metaworld"  # where data/, teacher/, student/, plots/, results.json go
    data: str | None = None  # reuse this demo dataset directory instead of WORKDIR/data
    teacher: str | None = None  # reuse this teacher run directory / checkpoint instead of training one
    num_demos: int = 100  # expert demos to collect
    teacher_steps: int | None = None  # teacher optimiser steps (default: this script's budget for the preset)
    distill_steps: int | None = None  # distillation optimiser steps (default: the budget for the preset)
    train_eval_episodes: int | None = None  # rollouts per in-training evaluation (best.pt selection)
    episodes: int = 20  # held-out evaluation episodes per policy
    teacher_eval_steps: int = 10  # the teacher's sampler steps in the comparison
    max_steps: int | None = None  # episode limit (default: the task's)
    latency_iters: int = 300  # timed calls per policy (after 30 warm-up calls)
    threads: int = 1  # torch threads for training and evaluation (1 is fastest on a shared 2-core box)
    seed: int = 0
    plots: bool = True

    def __post_init__(self):
        if self.preset not in ("micro", "cpu-small", "paper"):
            raise ValueError(f"preset must be micro, cpu-small or paper, got {self.preset!r}")
        if self.episodes < 1 or self.num_demos < 1 or self.teacher_eval_steps < 1 or self.latency_iters < 1:
            raise ValueError("episodes, num_demos, teacher_eval_steps and latency_iters must be >= 1")


# Training budgets of this example per preset: (teacher steps, distillation steps, in-training eval episodes).
# cpu-small is sized so that the whole script fits a shared 2-core CPU; the calibration prototype reached
# 100 % on drawer-open after ~1.5k teacher steps and kept it through distillation (docs/calibration.md §Results).
BUDGETS = {"micro": (20, 10, 0), "cpu-small": (1500, 600, 10), "paper": (30_000, 30_000, 20)}


def parse_args(argv=None) -> Config:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            kind = {"int": int, "int | None": int, "str": str, "str | None": str}[f.type]
            p.add_argument(flag, type=kind, default=f.default)
    return Config(**vars(p.parse_args(argv)))


def has_checkpoint(run_dir: pathlib.Path) -> bool:
    return (run_dir / "checkpoints" / "last.pt").is_file()


def main(argv=None) -> int:
    cfg = parse_args(argv)
    import torch

    torch.set_num_threads(cfg.threads)
    from torchrl_frmd.actor import FRMDActor
    from torchrl_frmd.bench import example_input, time_policy
    from torchrl_frmd.data.collect import collect_demos
    from torchrl_frmd.evaluation import evaluate
    from torchrl_frmd.presets import get_preset
    from torchrl_frmd.stages import run_stage
    from torchrl_frmd.teacher import MPDTeacher

    work = pathlib.Path(cfg.workdir)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    teacher_steps, distill_steps, train_eval = BUDGETS[cfg.preset]
    teacher_steps = cfg.teacher_steps or teacher_steps
    distill_steps = cfg.distill_steps or distill_steps
    train_eval = train_eval if cfg.train_eval_episodes is None else cfg.train_eval_episodes
    common = dict(seed=cfg.seed, num_threads=cfg.threads, progress=False, eval_episodes=train_eval,
                  eval_max_steps=cfg.max_steps or 0)

    # -- 1. demos ------------------------------------------------------------------------------------
    data_dir = pathlib.Path(cfg.data) if cfg.data else work / "data"
    if not (data_dir / "metadata.json").is_file():
        print(f"\n=== collecting {cfg.num_demos} expert demos of {cfg.task} into {data_dir}", flush=True)
        collect_demos(cfg.task, cfg.num_demos, data_dir, progress=False)
    else:
        print(f"\n=== reusing demos in {data_dir}")

    # -- 2. teacher (MPD) ----------------------------------------------------------------------------
    teacher_dir = pathlib.Path(cfg.teacher) if cfg.teacher else work / "teacher"
    if cfg.teacher or has_checkpoint(teacher_dir):
        print(f"\n=== reusing the teacher in {teacher_dir}")
    else:
        print(f"\n=== teacher training: {teacher_steps} steps into {teacher_dir}", flush=True)
        run_stage("teacher", data_dir, teacher_dir, get_preset("teacher", cfg.preset, steps=teacher_steps,
                                                               eval_every=max(teacher_steps // 3, 1), **common))

    # -- 3. student (FRMD consistency distillation) --------------------------------------------------
    student_dir = work / "student"
    if has_checkpoint(student_dir):
        print(f"\n=== reusing the student in {student_dir} (delete it to distil again)")
    else:
        print(f"\n=== consistency distillation: {distill_steps} steps into {student_dir}", flush=True)
        run_stage("distill", data_dir, student_dir, get_preset("distill", cfg.preset, steps=distill_steps,
                                                               eval_every=max(distill_steps // 3, 1), **common),
                  teacher=teacher_dir)

    # -- 4. evaluation: FRMD (1 NFE) vs the teacher at K steps and at 1 step ----------------------------
    policies = {
        "FRMD (1 step)": FRMDActor.from_checkpoint(student_dir),
        f"MPD teacher ({cfg.teacher_eval_steps} steps)": MPDTeacher.from_checkpoint(
            teacher_dir, num_steps=cfg.teacher_eval_steps),
        "MPD teacher (1 step)": MPDTeacher.from_checkpoint(teacher_dir, num_steps=1),
    }
    rows = {}
    for name, policy in policies.items():
        print(f"\n=== evaluating {name} on {cfg.episodes} held-out episodes", flush=True)
        res = evaluate(policy, cfg.task, cfg.episodes, max_steps=cfg.max_steps, progress=False)
        lat = time_policy(policy, example_input(policy), warmup=30, iters=cfg.latency_iters, threads=None,
                          flops=False, name=name)
        metrics = res.metric_summary()
        lo, hi = res.ci95
        rows[name] = {"success_rate": res.success_rate, "ci95": [lo, hi], "nfe": getattr(policy, "nfe", None),
                      "latency_p50_ms": lat.p50_ms, "latency_p90_ms": lat.quantile(0.9),
                      "per_step_ms": lat.p50_ms / 12, "in_loop_p50_ms": res.call_time_quantiles()["p50"],
                      "nonsmooth_robust": metrics.get("nonsmooth_robust/all"), "ldlj": metrics.get("ldlj/all"),
                      "mean_length": sum(res.lengths) / len(res.lengths), "paths": res.paths}

    # -- 5. report -----------------------------------------------------------------------------------
    frmd_ms = rows["FRMD (1 step)"]["latency_p50_ms"]
    lines = [f"\n## {cfg.task}: {cfg.episodes} held-out episodes per policy (preset {cfg.preset}, "
             f"{torch.get_num_threads()} thread(s))\n",
             "| policy | NFE | success | 95% CI | latency / chunk p50 (ms) | speed-up vs FRMD | per env step (ms) | "
             "non-smooth count | LDLJ | mean episode length |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        ldlj = "n/a" if r["ldlj"] is None else f"{r['ldlj']:.2f}"
        nsm = "n/a" if r["nonsmooth_robust"] is None else f"{r['nonsmooth_robust']:.1f}"
        lines.append(f"| {name} | {r['nfe']} | {100 * r['success_rate']:.0f}% | {100 * r['ci95'][0]:.0f}-"
                     f"{100 * r['ci95'][1]:.0f}% | {r['latency_p50_ms']:.2f} | {r['latency_p50_ms'] / frmd_ms:.2f}x | "
                     f"{r['per_step_ms']:.3f} | {nsm} | {ldlj} | {r['mean_length']:.0f} |")
    lines.append(f"\ntotal wall time {time.time() - t_start:.0f} s; runs in {work}")
    report = "\n".join(lines)
    print(report)
    out = {name: {k: v for k, v in r.items() if k != "paths"} for name, r in rows.items()}
    tmp = work / "results.json.tmp"
    tmp.write_text(json.dumps({"task": cfg.task, "config": dataclasses.asdict(cfg), "results": out}, indent=1))
    os.replace(tmp, work / "results.json")
    (work / "results.md").write_text(report + "\n")
    if cfg.plots:
        save_plots(rows, work / "plots", cfg.task)
    return 0


def save_plots(rows: dict, out_dir: pathlib.Path, task: str) -> None:
    """Success/latency bars and the end-effector paths of the first episodes (x-y view)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(rows)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].bar(names, [100 * rows[n]["success_rate"] for n in names], color=["C0", "C1", "C2"])
    axes[0].set_ylabel("success (%)")
    axes[0].set_ylim(0, 105)
    axes[1].bar(names, [rows[n]["latency_p50_ms"] for n in names], color=["C0", "C1", "C2"])
    axes[1].set_ylabel("latency per chunk, p50 (ms)")
    for ax in axes:
        ax.tick_params(axis="x", labelrotation=15, labelsize=8)
    fig.suptitle(task)
    fig.tight_layout()
    fig.savefig(out_dir / "success_latency.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.5), sharex=True, sharey=True)
    for ax, name in zip(axes, names):
        for path in (rows[name]["paths"] or [])[:5]:
            p = path.numpy()
            ax.plot(p[:, 0], p[:, 1], lw=1)
            ax.plot(p[0, 0], p[0, 1], "k.", ms=4)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(out_dir / "ee_paths.png", dpi=120)
    plt.close(fig)
    print(f"plots in {out_dir}")


if __name__ == "__main__":
    sys.exit(main())
