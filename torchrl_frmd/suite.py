"""``frmd bench suite``: collect -> train teacher -> distil -> train Diffusion Policy -> evaluate -> report.

For every task (default: the 12-task suite of :data:`torchrl_frmd.tasks.SUITE`) and every training seed::

    TASK_DIR = OUT/<task slug>/
      data/                       expert demos (or an existing dataset under --data-root/<slug>)
      teacher_s<seed>/            MPD teacher run      (frmd train-teacher, same engine, Python API)
      frmd_s<seed>/               FRMD student run     (frmd distill from teacher_s<seed>/checkpoints/best.pt)
      dp_s<seed>/                 Diffusion Policy run (frmd train-dp)
      eval/<method>_s<seed>.json  EvalResult of the selected checkpoint (best.pt) on the held-out test seeds
      latency.json                latency of every method (seed-0 checkpoints; docs/protocol.md §Latency),
                                  one isolated process, methods interleaved in rounds
      task_result.json            written last: the task is done

Methods: ``teacher`` (MPD at its evaluation sampler/steps), ``teacher-1`` (the same checkpoint at 1 step,
so what distillation adds is visible), ``frmd`` (1-step student), ``dp`` (DDIM, ``eval_num_steps``).
The final numbers use each run's ``best.pt``: the engine picks it by its training-time rollouts, which run on
the *validation* seeds (:func:`torchrl_frmd.tasks.validation_seeds`, 200000+), disjoint from the test seeds
(100000+) of the final evaluation, so the selection does not see the test episodes. A run that never
evaluated falls back to ``last.pt``. The student is distilled from its teacher's ``best.pt``.

Resumability: every stage is skipped when its output exists (training resumes from ``last.pt`` when
interrupted), and a finished task is never recomputed; the report is regenerated after every task from
all ``task_result.json`` files, so a crash loses at most the task in progress. ``OUT/suite.json`` records
the format versions and the preset: a results directory written by another version or preset is rejected
with a clear error.

Report (``OUT/``): ``success_table.md`` (per task with Wilson 95 % intervals; per tier; overall as **both**
the mean of tier means -- FRMD's 64.8 % convention -- and the mean over tasks), ``latency_table.md``,
``smoothness_table.md``, ``results.json``, ``report.md`` and the plots ``learning_curves_<slug>.png``,
``trajectories_<slug>.png``, ``latency_<slug>.png``.

Presets (:data:`SUITE_PRESETS`; stage presets from :mod:`torchrl_frmd.presets`):

=========  ======================================================================================
micro      seconds per task: 3 demos, micro networks (30 steps), 2 episodes of <= 40 steps, in-process
           latency with 5 calls. Tests and smoke runs only; its numbers mean nothing.
cpu-small  this 2-core CPU: 100 demos, cpu-small stage presets with teacher 3000 steps, Diffusion Policy
           3000 (the same optimiser steps), distillation 1000 on top of the teacher; batch 128, 1 thread;
           40 test episodes, 1 training seed, isolated latency (30 + 300 calls, 1 thread). Budget:
           roughly 45-75 min of one core per task (training dominates).
paper      GPU: 100 demos, paper stage presets (30k steps, batch 128), 20 episodes, seeds 0, 1, 2.
=========  ======================================================================================
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import math
import os
import pathlib
import sys
import time
from typing import Callable, Sequence

__all__ = ["SuitePreset", "SUITE_PRESETS", "METHODS", "SuiteError", "run_suite", "run_task", "write_report",
           "aggregate_success", "cli", "SUITE_FORMAT_VERSION"]

#: bumped whenever the layout of a results directory changes
SUITE_FORMAT_VERSION = 1
METHODS = ("teacher", "teacher-1", "frmd", "dp")
_LABELS = {"teacher": "MPD teacher", "teacher-1": "teacher, 1 step", "frmd": "FRMD (1 step)", "dp": "Diffusion Policy"}
_TRAINED = {"teacher": "teacher", "frmd": "frmd", "dp": "dp"}  # run-dir prefix per trained model


class SuiteError(RuntimeError):
    """The results directory cannot be used (other version/preset) or a stage failed."""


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
        stage_overrides: ``{"teacher"|"distill"|"dp": {field: value}}`` on top of the stage presets.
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


_MICRO_STAGE = {"eval_max_steps": 40, "progress": False}
SUITE_PRESETS = {
    "micro": SuitePreset("micro", num_demos=3, episodes=2, seeds=(0,), eval_max_steps=40, latency_warmup=2,
                         latency_iters=5, latency_rounds=1, latency_isolated=False,
                         stage_overrides={"teacher": dict(_MICRO_STAGE), "distill": dict(_MICRO_STAGE),
                                          "dp": dict(_MICRO_STAGE)}),
    # sized for a 2-core CPU: teacher and Diffusion Policy 3000 optimiser steps each, CD 1000 on top of the
    # teacher, plus training-time (validation) and final (40 test episodes) evaluations (docs/results.md)
    "cpu-small": SuitePreset("cpu-small", num_demos=100, episodes=40, seeds=(0,),
                             stage_overrides={"distill": {"steps": 1000, "warmup_steps": 100, "eval_every": 500},
                                              "dp": {"eval_every": 1000}}),
    "paper": SuitePreset("paper", num_demos=100, episodes=20, seeds=(0, 1, 2), threads=0),
}


def _slug(task: str) -> str:
    return task.replace("/", "_")


def _log(msg: str) -> None:
    print(f"[bench suite {datetime.datetime.now().strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _write_json(path: pathlib.Path, data) -> None:
    from torchrl_frmd.eval import _atomic_write_text

    _atomic_write_text(str(path), json.dumps(data, indent=1, default=float))


def _versions() -> dict:
    from torchrl_frmd.checkpoint import FORMAT_VERSION
    from torchrl_frmd.eval import EVAL_FORMAT_VERSION

    try:
        from importlib.metadata import version
        pkg = version("torchrl-frmd")
    except Exception:  # pragma: no cover - not installed as a distribution
        pkg = "unknown"
    return {"suite_format_version": SUITE_FORMAT_VERSION, "checkpoint_format_version": FORMAT_VERSION,
            "eval_format_version": EVAL_FORMAT_VERSION, "torchrl_frmd": pkg}


def _check_out_dir(out: pathlib.Path, preset_name: str, preset: SuitePreset) -> None:
    """Create ``suite.json`` or check that the existing one is compatible."""
    meta_path = out / "suite.json"
    want = {**_versions(), "preset": preset_name, "preset_fields": dataclasses.asdict(preset)}
    if meta_path.exists():
        try:
            have = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise SuiteError(f"{meta_path} is not valid JSON ({e}): not a results directory of this tool") from e
        for key in ("suite_format_version", "checkpoint_format_version", "eval_format_version"):
            if have.get(key) != want[key]:
                raise SuiteError(f"{out} was written by another version of torchrl_frmd ({key} "
                                 f"{have.get(key)!r}, this version writes {want[key]!r}); use a new --out directory")
        if have.get("preset") != preset_name or have.get("preset_fields") != json.loads(json.dumps(want["preset_fields"])):
            raise SuiteError(f"{out} holds results of preset {have.get('preset')!r} with other settings; resuming "
                             f"it with preset {preset_name!r} would mix them: use a new --out directory")
        return
    if out.exists() and any(p.name != "suite.json" for p in out.iterdir()):
        raise SuiteError(f"{out} exists, is not empty and has no suite.json: not a suite results directory")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(meta_path, {**want, "created": datetime.datetime.now().isoformat(timespec="seconds")})


# ---------------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------------
def _stage_config(stage: str, preset: SuitePreset, seed: int, extra: dict | None):
    from torchrl_frmd.presets import get_preset

    over = {**preset.stage_overrides.get(stage, {}), **(extra or {}).get(stage, {}), "seed": int(seed)}
    if preset.threads:
        over.setdefault("num_threads", preset.threads)
    if preset.eval_max_steps and "eval_max_steps" not in over:
        over["eval_max_steps"] = preset.eval_max_steps
    return get_preset(stage, preset.stage_preset, **over)


def _train_stage(stage: str, kind: str, data_dir: pathlib.Path, run_dir: pathlib.Path, cfg, *,
                 teacher: pathlib.Path | None = None) -> pathlib.Path:
    """Train one stage through the engine's Python API (skip when ``last.pt`` is complete, else resume);
    returns the run's selected checkpoint (:func:`_selected`)."""
    import torch

    from torchrl_frmd.checkpoint import load_checkpoint
    from torchrl_frmd.data.dataset import DemoDataset
    from torchrl_frmd.train import (Engine, TrainingSetup, _meta, _plain_metadata, build_teacher_training,
                                    rollout_evaluator)

    last = run_dir / "checkpoints" / "last.pt"
    resume = last.exists()
    if resume and int(load_checkpoint(last, kind)["step"]) >= cfg.steps:
        return _selected(last)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)  # identical model init to `frmd train-*`
    ds = DemoDataset(data_dir, batch_size=cfg.batch_size, horizon=getattr(cfg, "horizon", 12),
                     frame_stack=getattr(cfg, "frame_stack", 3), seed=cfg.seed)
    if stage == "teacher":
        setup = build_teacher_training(ds, cfg)
    elif stage == "distill":
        from torchrl_frmd.actor import build_distillation

        setup = build_distillation(load_checkpoint(teacher, expected_kind="teacher"), ds, cfg)
    else:
        from torchrl_frmd.baselines.diffusion_policy import build_training

        setup = build_training(ds, cfg)
    setup = TrainingSetup(*setup)
    evaluate = None
    task = _meta(ds, "task")
    if setup.policy_factory is not None and cfg.eval_episodes > 0 and task:
        evaluate = rollout_evaluator(setup.policy_factory, task, episodes=cfg.eval_episodes,
                                     obs_mode=_meta(ds, "obs_mode") or "state",
                                     frame_stack=getattr(cfg, "frame_stack", 3), image_size=_meta(ds, "image_size"),
                                     max_steps=cfg.eval_max_steps or None)
    engine = Engine(setup.loss_module, ds, cfg, model=setup.model, run_dir=run_dir, kind=kind,
                    target_updater=setup.target_updater, evaluate=evaluate, normalizer=ds.normalizer,
                    metadata=_plain_metadata(ds), checkpoint_extra=setup.checkpoint_extra)
    engine.run(resume=resume)
    if not last.exists():
        raise SuiteError(f"training {stage} in {run_dir} finished without writing {last}")
    return _selected(last)


def _selected(last: pathlib.Path) -> pathlib.Path:
    """``best.pt`` beside ``last.pt`` (chosen on validation seeds), or ``last.pt`` when no evaluation ran."""
    best = last.parent / "best.pt"
    return best if best.exists() else last


def _learning_curve(run_dir: pathlib.Path) -> tuple[list, list]:
    """(steps, success rates) from the engine's CSV log ``logs/scalars/eval/success_rate.csv``."""
    files = sorted(run_dir.glob("**/eval/success_rate.csv"))
    if not files:
        return [], []
    pts = {}
    with open(files[0]) as f:
        for row in csv.reader(f):
            if len(row) == 2:
                try:
                    pts[int(float(row[0]))] = float(row[1])
                except ValueError:
                    continue
    steps = sorted(pts)
    return steps, [pts[s] for s in steps]


def _policy_specs(ckpts: dict) -> dict:
    return {"teacher": {"path": str(ckpts["teacher"]), "kind": "teacher"},
            "teacher-1": {"path": str(ckpts["teacher"]), "kind": "teacher", "num_steps": 1},
            "frmd": {"path": str(ckpts["frmd"]), "kind": "student"},
            "dp": {"path": str(ckpts["dp"]), "kind": "dp"}}


def _external_teacher(run: str, min_steps: int) -> pathlib.Path:
    """The selected checkpoint (``best.pt``) of an existing, finished teacher run (``--teacher-run TASK=DIR``)."""
    from torchrl_frmd.checkpoint import load_checkpoint, resolve_checkpoint

    last = resolve_checkpoint(run, "last")
    step = int(load_checkpoint(last, "teacher")["step"])
    if step < min_steps:
        raise SuiteError(f"teacher run {run} is not finished ({step}/{min_steps} steps); resume the suite later")
    return _selected(last)


def run_task(task: str, task_dir: pathlib.Path, preset: SuitePreset, *, data_root: str | None = None,
             extra_overrides: dict | None = None, progress: bool = True, log: Callable[[str], None] = _log,
             teacher_run: str | None = None) -> dict:
    """Run (or finish) every stage of one task; returns (and writes) ``task_result.json``.

    ``teacher_run``: reuse this finished teacher run (seed 0) instead of training one (e.g. a teacher the
    user already trained with the same stage preset); it is recorded in the result.
    """
    from torchrl_frmd.eval import EvalResult, evaluate, load_policy
    from torchrl_frmd.tasks import eval_seeds, get_task

    spec = get_task(task)
    task_dir.mkdir(parents=True, exist_ok=True)
    done = task_dir / "task_result.json"
    if done.exists():
        return json.loads(done.read_text())
    t_task = time.time()
    # -- data ---------------------------------------------------------------------------------------
    data_dir = task_dir / "data"
    if data_root is not None and (pathlib.Path(data_root) / _slug(task) / "metadata.json").exists():
        data_dir = pathlib.Path(data_root) / _slug(task)
        log(f"{task}: using the frozen dataset {data_dir}")
    elif not (data_dir / "metadata.json").exists():
        from torchrl_frmd.data.collect import collect_demos

        log(f"{task}: collecting {preset.num_demos} demos")
        collect_demos(task, preset.num_demos, data_dir, progress=progress, overwrite=data_dir.exists())
    # -- training and evaluation per seed ---------------------------------------------------------------
    seeds = eval_seeds(preset.episodes)
    per_seed: dict = {m: {} for m in METHODS}
    curves: dict = {m: {} for m in _TRAINED}
    ckpts_s0 = None
    for seed in preset.seeds:
        ckpts = {}
        # DP first: it needs no teacher (so an external teacher run may still be finishing meanwhile)
        for stage, kind, name in (("dp", "dp", "dp"), ("teacher", "teacher", "teacher"), ("distill", "student", "frmd")):
            run_dir = task_dir / f"{name}_s{seed}"
            cfg = _stage_config(stage, preset, seed, extra_overrides)
            if name == "teacher" and teacher_run is not None and seed == preset.seeds[0]:
                ckpts[name] = _external_teacher(teacher_run, cfg.steps)
                run_dir = ckpts[name].parent.parent
                log(f"{task}: reusing the teacher run {run_dir}")
            else:
                log(f"{task}: {name} seed {seed} ({cfg.steps} steps)")
                t0 = time.time()
                ckpts[name] = _train_stage(stage, kind, data_dir, run_dir, cfg, teacher=ckpts.get("teacher"))
                log(f"{task}: {name} seed {seed} ready ({time.time() - t0:.0f} s)")
            curves[name][str(seed)] = _learning_curve(run_dir)
        ckpts_s0 = ckpts_s0 or ckpts
        for method, pspec in _policy_specs(ckpts).items():
            out = task_dir / "eval" / f"{method}_s{seed}.json"
            if not out.exists():
                import torch

                if preset.threads:
                    torch.set_num_threads(preset.threads)
                policy, _ = load_policy(pspec["path"], kind=pspec["kind"], num_steps=pspec.get("num_steps"))
                log(f"{task}: evaluating {method} seed {seed} on {len(seeds)} episodes")
                res = evaluate(policy, task, seeds=seeds, max_steps=preset.eval_max_steps, progress=progress)
                res.info["checkpoint"] = pspec["path"]
                res.to_json(str(out))
            res = EvalResult.from_json(str(out))
            s = res.summary()
            per_seed[method][str(seed)] = {k: s[k] for k in ("success_rate", "successes", "episodes", "ci95",
                                                            "mean_length", "call_ms", "metrics")}
    # -- latency ------------------------------------------------------------------------------------
    lat_path = task_dir / "latency.json"
    if not lat_path.exists():
        lat = measure_latency(_policy_specs(ckpts_s0), preset, log=log, task=task)
        _write_json(lat_path, {k: v.to_dict() for k, v in lat.items()})
    latency = {k: {kk: vv for kk, vv in v.items() if kk != "times_ms"}
               for k, v in json.loads(lat_path.read_text()).items()}
    result = {"task": task, "tier": spec.tier, "episodes": preset.episodes, "seeds": list(preset.seeds),
              "first_seed": seeds[0], "teacher_run": teacher_run,
              "checkpoints": {k: str(v) for k, v in (ckpts_s0 or {}).items()},
              "methods": per_seed, "latency": latency, "curves": curves, "data_dir": str(data_dir),
              "seconds": time.time() - t_task}
    _write_json(done, result)
    return result


def measure_latency(specs: dict, preset: SuitePreset, *, log=_log, task: str | None = None) -> dict:
    """Latency (``docs/protocol.md`` §Latency) of every method, interleaved in one (isolated, for real presets)
    process."""
    from torchrl_frmd import bench

    kw = dict(warmup=preset.latency_warmup, iters=preset.latency_iters, rounds=preset.latency_rounds)
    threads = preset.threads or 1
    log(f"latency: {', '.join(specs)} ({'isolated process, ' if preset.latency_isolated else ''}{threads} thread(s))")
    if preset.latency_isolated:
        return bench.time_isolated("torchrl_frmd.bench:policies_from_checkpoints", {"checkpoints": specs},
                                   threads=threads, interleaved=True, **kw)
    pols, example = bench.policies_from_checkpoints(specs)
    return bench.time_interleaved(pols, example, threads=threads, **kw)


# ---------------------------------------------------------------------------------------------------
# aggregation and report
# ---------------------------------------------------------------------------------------------------
def _task_rate(res: dict, method: str) -> tuple[float, float, int, int]:
    """(mean SR over seeds, std over seeds, pooled successes, pooled episodes) of one task and method."""
    runs = list(res["methods"].get(method, {}).values())
    if not runs:
        return float("nan"), float("nan"), 0, 0
    rates = [r["success_rate"] for r in runs]
    mean = sum(rates) / len(rates)
    std = math.sqrt(sum((r - mean) ** 2 for r in rates) / len(rates)) if len(rates) > 1 else 0.0
    return mean, std, sum(r["successes"] for r in runs), sum(r["episodes"] for r in runs)


def aggregate_success(results: Sequence[dict], method: str) -> dict:
    """Per-tier and overall success of ``method`` with both aggregations (``docs/protocol.md`` §Reporting).

    * ``tier_means[t]``: mean over the tier's tasks.
    * ``mean_of_tier_means`` (FRMD's convention) with a Wilson 95 % interval at the Kish effective sample
      size of that weighted mean, ``n_eff = 1 / sum_i (w_i^2 / n_i)``, ``w_i = 1 / (K |tier(i)|)``.
    * ``task_mean`` (mean over tasks) with the Wilson interval of the pooled episodes (equal episodes per
      task make the pooled proportion equal to the task mean).

    Examples:
        >>> r = lambda task, tier, k: {"task": task, "tier": tier, "methods": {"m": {"0": {
        ...     "success_rate": k / 20, "successes": k, "episodes": 20}}}}
        >>> agg = aggregate_success([r("a", "easy", 20), r("b", "easy", 18), r("c", "hard", 4)], "m")
        >>> agg["tier_means"], round(agg["mean_of_tier_means"], 3), round(agg["task_mean"], 3)
        ({'easy': 0.95, 'hard': 0.2}, 0.575, 0.7)
    """
    from torchrl_frmd.eval import wilson_interval

    tiers: dict = {}
    for res in results:
        mean, _, k, n = _task_rate(res, method)
        if n == 0:
            continue
        tiers.setdefault(res.get("tier") or "untiered", []).append((mean, k, n))
    if not tiers:
        return {"tier_means": {}, "mean_of_tier_means": float("nan"), "mot_ci95": [float("nan")] * 2,
                "task_mean": float("nan"), "task_ci95": [float("nan")] * 2, "num_tasks": 0}
    tier_means = {t: sum(m for m, _, _ in v) / len(v) for t, v in tiers.items()}
    K = len(tiers)
    mot = sum(tier_means.values()) / K
    # weighted binomial mean: Kish effective sample size n_eff = 1 / sum_i (w_i^2 / n_i), then a Wilson
    # interval at n_eff (equals the pooled Wilson interval when the weights are equal; sane at p = 0 or 1)
    n_eff = 1.0 / sum((1 / (K * len(v))) ** 2 / n for v in tiers.values() for _, _, n in v)
    mot_ci = _wilson_float(mot, n_eff)
    all_tasks = [x for v in tiers.values() for x in v]
    task_mean = sum(m for m, _, _ in all_tasks) / len(all_tasks)
    lo, hi = wilson_interval(sum(k for _, k, _ in all_tasks), sum(n for _, _, n in all_tasks))
    return {"tier_means": tier_means, "mean_of_tier_means": mot, "mot_ci95": list(mot_ci), "mot_n_eff": n_eff,
            "task_mean": task_mean, "task_ci95": [lo, hi], "num_tasks": len(all_tasks)}


def _wilson_float(p: float, n: float, z: float = 1.959964) -> tuple[float, float]:
    """Wilson interval for a proportion ``p`` observed with a (possibly fractional) sample size ``n``."""
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(max(p * (1 - p), 0.0) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f}"


def _fmt_rate(res: dict, method: str) -> str:
    from torchrl_frmd.eval import wilson_interval

    mean, std, k, n = _task_rate(res, method)
    if n == 0:
        return "—"
    lo, hi = wilson_interval(k, n)
    sd = f" ± {100 * std:.1f}" if len(res["methods"][method]) > 1 else ""
    return f"{_pct(mean)}{sd} [{_pct(lo)}, {_pct(hi)}]"


_TIER_ORDER = {"easy": 0, "medium": 1, "hard": 2}


def success_table(results: Sequence[dict]) -> str:
    """Markdown: per task SR (%) with Wilson 95 % CI, per-tier means and both overall aggregates."""
    results = sorted(results, key=lambda r: (_TIER_ORDER.get(r.get("tier"), 9), r["task"]))
    head = "| task | tier | " + " | ".join(_LABELS[m] for m in METHODS) + " |"
    lines = [head, "|" + "---|" * (len(METHODS) + 2)]
    for r in results:
        lines.append(f"| {r['task']} | {r.get('tier') or '—'} | " + " | ".join(_fmt_rate(r, m) for m in METHODS) + " |")
    aggs = {m: aggregate_success(results, m) for m in METHODS}
    tiers = sorted({t for a in aggs.values() for t in a["tier_means"]}, key=lambda t: _TIER_ORDER.get(t, 9))
    for t in tiers:
        lines.append(f"| **{t} (tier mean)** | {t} | " + " | ".join(_pct(aggs[m]["tier_means"].get(t, float('nan')))
                                                                 for m in METHODS) + " |")
    lines.append("| **mean of tier means** (FRMD convention) | all | " + " | ".join(
        f"{_pct(a['mean_of_tier_means'])} [{_pct(a['mot_ci95'][0])}, {_pct(a['mot_ci95'][1])}]"
        for a in aggs.values()) + " |")
    lines.append("| **mean over tasks** | all | " + " | ".join(
        f"{_pct(a['task_mean'])} [{_pct(a['task_ci95'][0])}, {_pct(a['task_ci95'][1])}]" for a in aggs.values()) + " |")
    eps = sorted({r["episodes"] for r in results})
    seeds = sorted({len(r["seeds"]) for r in results})
    lines += ["", f"Success rate in % of {'/'.join(map(str, eps))} evaluation episodes per task and training seed "
              f"({'/'.join(map(str, seeds))} seed(s); '± x' = std over seeds), checkpoint best.pt, selected on validation seeds. Brackets: "
              "Wilson 95 % interval of the pooled episodes (per task and mean over tasks) and, for the mean of tier "
              "means, a Wilson interval at the Kish effective number of episodes of that weighted mean."]
    return "\n".join(lines)


def latency_table(results: Sequence[dict]) -> str:
    """Markdown: per task and method p50/p90/p99 per call, per step, NFE, MFLOP, speed-ups, in-loop p50."""
    lines = ["| task | method | NFE | MFLOP/call | p50 ms/call | p90 | p99 | p50 ms/step | teacher / this | "
             "DP / this | in-loop p50 ms |", "|" + "---|" * 11]
    for r in results:
        lat = r.get("latency", {})
        for m in METHODS:
            s = lat.get(m)
            if s is None:
                continue
            flops = "n/a" if s.get("flops") is None else f"{s['flops'] / 1e6:.1f}"
            tr = lat.get("teacher", {}).get("p50_ms", float("nan")) / s["p50_ms"]
            dr = lat.get("dp", {}).get("p50_ms", float("nan")) / s["p50_ms"]
            inloop = [v["call_ms"]["p50"] for v in r["methods"].get(m, {}).values()]
            il = f"{inloop[0]:.2f}" if inloop else "n/a"
            lines.append(f"| {r['task']} | {_LABELS[m]} | {s.get('nfe')} | {flops} | {s['p50_ms']:.2f} | "
                         f"{s['p90_ms']:.2f} | {s['p99_ms']:.2f} | {s['per_step_ms']['p50']:.3f} | {tr:.1f}× | "
                         f"{dr:.1f}× | {il} |")
    hw = next((s.get("hardware") for r in results for s in r.get("latency", {}).values()), "")
    thr = next((s.get("threads") for r in results for s in r.get("latency", {}).values()), "")
    it = next((s.get("iters") for r in results for s in r.get("latency", {}).values()), "")
    lines += ["", f"Batch 1, fp32, torch.inference_mode, {thr} thread(s), {it} timed calls after warm-up, methods "
              f"interleaved in one process; n_exec = 12 actions per call (per step = per call / 12). Hardware: {hw}. "
              "FLOPs counted with the fused-attention fast path disabled. 'in-loop' = median policy call inside "
              "the evaluation rollouts (a cross-check, not the protocol number)."]
    return "\n".join(lines)


def smoothness_table(results: Sequence[dict]) -> str:
    """Markdown: robust and literal non-smooth counts, N per metre, LDLJ per task and method."""
    lines = ["| task | method | robust N (all) | robust N (succ. / fail.) | robust N per m | literal N (m⁻¹) | "
             "LDLJ |", "|" + "---|" * 7]

    def f(x, d=1):
        return "n/a" if x is None or x != x else f"{x:.{d}f}"

    for r in results:
        for m in METHODS:
            runs = list(r["methods"].get(m, {}).values())
            if not runs:
                continue
            mm = lambda k: (lambda v: sum(v) / len(v) if v else float("nan"))(  # noqa: E731
                [x["metrics"].get(k) for x in runs if x["metrics"].get(k) == x["metrics"].get(k)
                 and x["metrics"].get(k) is not None])
            lines.append(f"| {r['task']} | {_LABELS[m]} | {f(mm('nonsmooth_robust/all'))} | "
                         f"{f(mm('nonsmooth_robust/success'))} / {f(mm('nonsmooth_robust/failure'))} | "
                         f"{f(mm('nonsmooth_robust_per_m/all'))} | {f(mm('nonsmooth_literal/all'))} | "
                         f"{f(mm('ldlj/all'), 2)} |")
    lines += ["", "Mean per evaluation episode. Robust N: path resampled every 5 mm of arc length, Menger curvature "
              "in cm⁻¹, k > 1 (turn > 29° between 5 mm chords); literal N: raw control-rate samples, metres, "
              "k > 1 m⁻¹, chords < 0.1 mm masked (saturates on real paths); LDLJ: log dimensionless jerk of the "
              "speed profile (higher = smoother). Definitions: torchrl_frmd/metrics.py, docs/protocol.md §Smoothness."]
    return "\n".join(lines)


def write_report(out: str | os.PathLike) -> dict:
    """(Re)build every table and plot of ``out`` from its ``*/task_result.json``; returns the file map."""
    import matplotlib.pyplot as plt

    from torchrl_frmd import plots
    from torchrl_frmd.eval import EvalResult

    out = pathlib.Path(out)
    results = [json.loads(p.read_text()) for p in sorted(out.glob("*/task_result.json"))]
    files = {}
    tables = {"success_table.md": success_table(results), "latency_table.md": latency_table(results),
              "smoothness_table.md": smoothness_table(results)}
    for name, text in tables.items():
        (out / f".{name}.tmp").write_text(text + "\n")
        os.replace(out / f".{name}.tmp", out / name)
        files[name] = str(out / name)
    summary = {"tasks": [r["task"] for r in results],
               "aggregates": {m: aggregate_success(results, m) for m in METHODS}, "results": results}
    _write_json(out / "results.json", summary)
    files["results.json"] = str(out / "results.json")
    images = []
    for r in results:
        slug = _slug(r["task"])
        curves = {m: [tuple(v) for v in r["curves"].get(m, {}).values()] for m in _TRAINED}
        fig = plots.plot_learning_curves(curves, title=f"{r['task']}: success during training",
                                         out=str(out / f"learning_curves_{slug}.png"))
        plt.close(fig)
        paths = {}
        for m in METHODS:
            ev = out / slug / "eval" / f"{m}_s{r['seeds'][0]}.json"
            if ev.exists():
                res = EvalResult.from_json(str(ev))
                if res.paths:
                    paths[m] = res.paths[0]
        if paths:
            fig = plots.plot_trajectories(paths, title=f"{r['task']}, episode seed {r.get('first_seed')}: "
                                                       "end-effector path, x = robust non-smooth point",
                                          out=str(out / f"trajectories_{slug}.png"))
            plt.close(fig)
        if r.get("latency"):
            fig = plots.plot_latency(r["latency"], title=f"{r['task']}: latency per policy call",
                                     out=str(out / f"latency_{slug}.png"))
            plt.close(fig)
        for kind in ("learning_curves", "trajectories", "latency"):
            p = out / f"{kind}_{slug}.png"
            if p.exists():
                files[p.name] = str(p)
                images.append(p.name)
    report = ["# Benchmark suite report", "", f"Tasks: {', '.join(summary['tasks']) or 'none'}.", "",
              "## Success", "", tables["success_table.md"], "", "## Latency", "", tables["latency_table.md"], "",
              "## Smoothness", "", tables["smoothness_table.md"], "", "## Plots", ""]
    report += [f"![{name}]({name})" for name in images]
    (out / "report.md").write_text("\n".join(report) + "\n")
    files["report.md"] = str(out / "report.md")
    return files


def run_suite(tasks: Sequence[str] | None, out: str | os.PathLike, preset: str | SuitePreset = "cpu-small", *,
              data_root: str | None = None, extra_overrides: dict | None = None, progress: bool = True,
              preset_name: str | None = None, log: Callable[[str], None] = _log,
              teacher_runs: dict | None = None) -> dict:
    """Run the suite task by task (resumable; module docstring) and write the report after each task.

    Returns the file map of :func:`write_report`. A task that fails is logged and skipped (its partial
    outputs stay for a later resume); the error is re-raised after the remaining tasks ran.
    """
    from torchrl_frmd.tasks import SUITE, get_task

    if isinstance(preset, str):
        if preset not in SUITE_PRESETS:
            raise ValueError(f"unknown suite preset {preset!r}; choose from {sorted(SUITE_PRESETS)}")
        preset_name, preset = preset, SUITE_PRESETS[preset]
    preset_name = preset_name or preset.stage_preset
    tasks = list(tasks) if tasks else list(SUITE)
    for t in tasks:
        get_task(t)  # fail fast on a typo, before anything runs
    out = pathlib.Path(out)
    _check_out_dir(out, preset_name, preset)
    failures = []
    for task in tasks:
        try:
            run_task(task, out / _slug(task), preset, data_root=data_root, extra_overrides=extra_overrides,
                     progress=progress, log=log, teacher_run=(teacher_runs or {}).get(task))
        except KeyboardInterrupt:
            raise
        except Exception as e:  # keep going: finished tasks stay, this one resumes next time
            log(f"{task}: FAILED ({type(e).__name__}: {e})")
            failures.append((task, e))
        files = write_report(out)
    if failures:
        task, err = failures[0]
        raise SuiteError(f"{len(failures)} task(s) failed, first {task}: {err}") from err
    return files


def cli(argv: list[str] | None = None) -> int:
    """``frmd bench suite --preset cpu-small --tasks T1 T2 --out results/<date>`` (``frmd bench report OUT``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="frmd bench", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("suite", help="run collect/train/distil/DP/evaluate per task and write the report")
    s.add_argument("--preset", default="cpu-small", choices=sorted(SUITE_PRESETS))
    s.add_argument("--tasks", nargs="*", default=None, help="task ids (default: the 12-task suite)")
    s.add_argument("--out", default=None, help="results directory (default results/<UTC date>)")
    s.add_argument("--data-root", default=None,
                   help="reuse frozen datasets DATA_ROOT/<task slug> (e.g. metaworld_drawer-open-v3) when present")
    s.add_argument("--episodes", type=int, default=None, help="final evaluation episodes (preset default)")
    s.add_argument("--seeds", type=int, nargs="*", default=None, help="training seeds (preset default)")
    s.add_argument("--num-demos", type=int, default=None)
    s.add_argument("--threads", type=int, default=None, help="torch threads for training/eval/latency")
    for stage in ("teacher", "distill", "dp"):
        s.add_argument(f"--{stage}-steps", type=int, default=None, help=f"override the {stage} training steps")
    s.add_argument("--eval-every", type=int, default=None, help="training-time evaluation interval (all stages)")
    s.add_argument("--teacher-run", action="append", default=[], metavar="TASK=RUN_DIR",
                   help="reuse a finished teacher run for TASK (seed 0) instead of training one; repeatable")
    s.add_argument("--no-progress", action="store_true")
    r = sub.add_parser("report", help="rebuild the tables and plots of a results directory")
    r.add_argument("out")
    a = p.parse_args(argv)
    if a.command == "report":
        for name, path in write_report(a.out).items():
            print(f"{name}: {path}")
        return 0
    preset = SUITE_PRESETS[a.preset]
    changes = {k: v for k, v in (("episodes", a.episodes), ("num_demos", a.num_demos), ("threads", a.threads))
               if v is not None}
    if a.seeds:
        changes["seeds"] = tuple(a.seeds)
    over = {st: dict(preset.stage_overrides.get(st, {})) for st in ("teacher", "distill", "dp")}
    for st in over:
        steps = getattr(a, f"{st}_steps")
        if steps is not None:
            over[st]["steps"] = steps
            over[st].setdefault("warmup_steps", min(500, max(1, steps // 10)))
        if a.eval_every is not None:
            over[st]["eval_every"] = a.eval_every
        if a.no_progress:
            over[st]["progress"] = False
    preset = dataclasses.replace(preset, stage_overrides=over, **changes)
    teacher_runs = {}
    for item in a.teacher_run:
        task, sep, path = item.partition("=")
        if not sep:
            p.error(f"--teacher-run wants TASK=RUN_DIR, got {item!r}")
        teacher_runs[task] = path
    out = a.out or os.path.join("results", datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"))
    try:
        files = run_suite(a.tasks, out, preset, data_root=a.data_root, progress=not a.no_progress,
                          preset_name=a.preset, teacher_runs=teacher_runs)
    except (SuiteError, ValueError) as e:
        print(f"frmd bench suite: error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out}:")
    for name, path in files.items():
        print(f"  {name}: {path}")
    return 0
