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

Stages and rows come from the stage registry (:mod:`torchrl_frmd.registry`), so a registered plugin stage is
trained, evaluated and reported with no edit here: each stage ``S`` trains into ``<S.method>_s<seed>/`` and
adds its ``S.evaluations`` rows. The built-in rows: ``teacher`` (MPD at its evaluation sampler/steps),
``teacher-1`` (the same checkpoint at 1 step, so what distillation adds is visible), ``frmd`` (1-step student),
``dp`` (DDIM, ``eval_num_steps``). ``--stages`` trains a subset (plus the stages they train from).
The final numbers use each run's ``best.pt``: the engine picks it by its training-time rollouts, which run on
the *validation* seeds (:func:`torchrl_frmd.tasks.validation_seeds`, 200000+), disjoint from the test seeds
(100000+) of the final evaluation, so the selection does not see the test episodes. A run that never
evaluated falls back to ``last.pt``. The student is distilled from its teacher's ``best.pt``.

Resumability: every stage is skipped when its output exists (training resumes from ``last.pt`` when
interrupted), and a finished task is never recomputed; the report is regenerated after every task from
all ``task_result.json`` files, so a crash loses at most the task in progress. ``OUT/suite.json`` records
the format versions, the preset, the stages and the finished runs reused with ``--<stage>-run`` (``--teacher-run``,
``--dp-run``, ...): a results directory written by another version or with other settings is rejected with an error
naming what differs. An ``eval/`` file is reused only when
it evaluated the checkpoint evaluated now.

Report (``OUT/``): ``success_table.md`` (per task with Wilson 95 % intervals; per tier; overall as **both**
the mean of tier means -- FRMD's 64.8 % convention -- and the mean over tasks; with several training seeds
mean ± std over seeds beside the pooled interval), ``latency_table.md``, ``smoothness_table.md`` (from the
per-episode values of ``eval/``: successful and all episodes, FRMD / DP ratio), ``results.json``, ``report.md``
and the plots ``learning_curves_<slug>.png``, ``trajectories_<slug>.png``, ``latency_<slug>.png``.

Presets: :mod:`torchrl_frmd.suite_presets` (``micro``, ``cpu-small``, ``cpu-long``, ``cpu-pixels``, ``paper``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import os
import pathlib
import sys
import time
from typing import Callable, Sequence

import torch

from torchrl_frmd import bench, interrupt
from torchrl_frmd.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, resolve_checkpoint
from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.data.checks import partial_reason
from torchrl_frmd.engine.history import learning_curve
from torchrl_frmd.evaluation import EVAL_FORMAT_VERSION, EvalResult, evaluate, load_policy
from torchrl_frmd.keys import env_setup
from torchrl_frmd.registry import STAGE_TARGETS, get_stage, stage_names
from torchrl_frmd.report import (METHODS, aggregate_success, check_outputs, latency_table, report_outputs,
                                 smoothness_table, success_table, write_json, write_report)
from torchrl_frmd.stages import finish_stage
from torchrl_frmd.suite_presets import SUITE_PRESETS, SuitePreset
from torchrl_frmd.tasks import DEMO_SEED_BASE, HELDOUT_SEED_BASE, SUITE, eval_seeds, get_task, task_slug

__all__ = ["SuitePreset", "SUITE_PRESETS", "METHODS", "SuiteError", "run_suite", "run_task", "write_report",
           "aggregate_success", "success_table", "latency_table", "smoothness_table", "suite_stages",
           "evaluation_rows", "cli", "SUITE_FORMAT_VERSION"]

#: bumped whenever the layout of a results directory changes
SUITE_FORMAT_VERSION = 1


class SuiteError(RuntimeError):
    """The results directory cannot be used (other version/preset) or a stage failed."""


def _log(msg: str) -> None:
    print(f"[bench suite {datetime.datetime.now().strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _versions() -> dict:
    try:
        from importlib.metadata import version
        pkg = version("torchrl-frmd")
    except Exception:  # pragma: no cover - not installed as a distribution
        pkg = "unknown"
    return {"suite_format_version": SUITE_FORMAT_VERSION, "checkpoint_format_version": FORMAT_VERSION,
            "eval_format_version": EVAL_FORMAT_VERSION, "torchrl_frmd": pkg}


def _settings(preset_name, fields: dict, stages, runs: dict) -> dict:
    """The settings a results directory is resumed with, flat (``stage_overrides.teacher.steps``,
    ``dp_runs.<task>``) and as JSON stores them, so that a difference names its field; ``progress`` changes no
    result and does not count. ``runs``: the reused runs, ``{stage: {task id: run}}``."""
    flat = {"preset": preset_name, "stages": sorted(stages),
            **{f"{st}_runs.{t}": r for st, by_task in runs.items() for t, r in by_task.items()}}

    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif k != "progress" or not prefix.startswith("stage_overrides."):
                flat[f"{prefix}{k}"] = v
    walk(fields, "")
    return json.loads(json.dumps(flat))


def _check_out_dir(out: pathlib.Path, preset_name: str, preset: SuitePreset, stages: Sequence[str] | None = None,
                   reuse_runs: dict | None = None) -> None:
    """Create ``suite.json`` or check that the existing one holds the same settings: versions, preset (its
    fields), the trained ``stages`` (default: all) and the reused runs (``reuse_runs``: ``{stage: {task id:
    run}}``, kept as ``<stage>_runs``)."""
    if out.exists() and not out.is_dir():
        raise SuiteError(f"--out {out} is a file, not a results directory: give a new or a suite results directory")
    meta_path = out / "suite.json"
    runs = {st: {t: os.path.abspath(r) for t, r in (reuse_runs or {}).get(st, {}).items()} for st in stage_names()}
    want = {**_versions(), "preset": preset_name, "preset_fields": dataclasses.asdict(preset),
            "stages": sorted(stages or stage_names()), **{f"{st}_runs": r for st, r in runs.items()}}
    if meta_path.exists():
        try:
            have = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise SuiteError(f"{meta_path} is not valid JSON ({e}): not a results directory of this tool") from e
        for key in ("suite_format_version", "checkpoint_format_version", "eval_format_version"):
            if have.get(key) != want[key]:
                raise SuiteError(f"{out} was written by another version of torchrl_frmd ({key} "
                                 f"{have.get(key)!r}, this version writes {want[key]!r}); use a new --out directory")
        # a setting added after the directory was written counts as its default: preset fields, stages (all), no runs
        defaults = {f.name: f.default for f in dataclasses.fields(SuitePreset) if f.default is not dataclasses.MISSING}
        old = _settings(have.get("preset"), {**defaults, **(have.get("preset_fields") or {})},
                        have.get("stages", stage_names()), {st: have.get(f"{st}_runs", {}) for st in stage_names()})
        new = _settings(preset_name, want["preset_fields"], want["stages"], runs)
        diff = [f"{k} {old.get(k, 'unset')!r}, now {new.get(k, 'unset')!r}" for k in {**old, **new}
                if old.get(k, "unset") != new.get(k, "unset")]
        if diff:
            raise SuiteError(f"{out} holds results of preset {have.get('preset')!r} with other settings "
                             f"({'; '.join(diff)}); resuming it with preset {preset_name!r} would mix them: use a new "
                             "--out directory, or the settings it was written with")
        return
    if out.exists() and any(p.name != "suite.json" for p in out.iterdir()):
        raise SuiteError(f"{out} exists, is not empty and has no suite.json: not a suite results directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SuiteError(f"cannot create the results directory --out {out}: {e}") from None
    write_json(meta_path, {**want, "created": datetime.datetime.now().isoformat(timespec="seconds")})


# ---------------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------------
def suite_stages(names: Sequence[str] | None = None) -> list:
    """The stages a suite run trains, in training order: ``names`` (default: every registered stage) plus the
    stages they train from; stages nothing waits for first (so that a teacher given with ``--teacher-run`` may
    still be finishing meanwhile), then each stage after its inputs."""
    wanted = list(names) if names else stage_names()
    todo, order = [], []
    while wanted:  # close over the inputs
        name = wanted.pop(0)
        if name not in todo:
            todo.append(name)
            wanted += list(get_stage(name).inputs)
    todo = [n for n in stage_names() if n in todo]  # registry order
    needed = {i for n in todo for i in get_stage(n).inputs}
    order = [n for n in todo if n not in needed and not get_stage(n).inputs]
    while len(order) < len(todo):
        ready = [n for n in todo if n not in order and all(i in order for i in get_stage(n).inputs)]
        if not ready:
            raise SuiteError(f"the stages {sorted(set(todo) - set(order))} wait for each other")
        order.append(ready[0])
    return [get_stage(n) for n in order]


def evaluation_rows(stages: Sequence) -> dict:
    """``{row: (stage, {"label": ..., **policy overrides})}`` of the suite's evaluation rows, in registry order."""
    rows = {}
    for name in stage_names():
        for stage in stages:
            if stage.name == name:
                rows.update({row: (stage, dict(spec)) for row, spec in stage.evaluations.items()})
    return rows


def _stage_config(stage, preset: SuitePreset, seed: int, extra: dict | None, heldout: pathlib.Path | None = None,
                  progress: bool = True):
    over = {**preset.stage_overrides.get(stage.name, {}), **(extra or {}).get(stage.name, {}), "seed": int(seed)}
    if not progress:  # not a preset field: it changes no result, so a resume may switch it
        over["progress"] = False
    if heldout is not None and not stage.inputs:  # a stage that trains from demos alone has a demo loss
        over.setdefault("heldout_data", str(heldout))
    if preset.threads:
        over.setdefault("num_threads", preset.threads)
    if preset.eval_max_steps and "eval_max_steps" not in over:
        over["eval_max_steps"] = preset.eval_max_steps
    return stage.preset(preset.stage_preset, **over)


def _policy_specs(rows: dict, ckpts: dict) -> dict:
    """``{row: {"path", "kind", **overrides}}``: what :func:`torchrl_frmd.evaluation.load_policy` rebuilds per row."""
    out = {}
    for row, (stage, spec) in rows.items():
        out[row] = {"path": str(ckpts[stage.name]), "kind": stage.kind,
                    **{k: v for k, v in spec.items() if k != "label"}}
    return out


def _external_run(run: str, stage, min_steps: int, task: str, preset: SuitePreset) -> pathlib.Path:
    """The selected checkpoint (``best.pt``) of an existing, finished run of ``stage`` (``--<stage>-run``), refused
    when it was trained on another task or on observations other than the preset's (its rows would score it on
    what it never saw)."""
    last = resolve_checkpoint(run, "last")
    ckpt = load_checkpoint(last, stage.kind)
    step, meta = int(ckpt["step"]), ckpt.get("metadata") or {}
    if meta.get("task") != task:
        raise SuiteError(f"{stage.name} run {run} was trained on {meta.get('task')!r}, not {task}")
    bad = _observation_mismatch(meta, preset)
    if bad:
        raise SuiteError(f"{stage.name} run {run} was trained on {bad}")
    if step < min_steps:
        raise SuiteError(f"{stage.name} run {run} is not finished ({step}/{min_steps} steps); resume the suite later")
    return resolve_checkpoint(last.parent, "best")


def _same_path(a, b) -> bool:
    """Whether two recorded paths name the same file (a relative and an absolute spelling are the same)."""
    return a is not None and b is not None and os.path.realpath(a) == os.path.realpath(b)


def run_task(task: str, task_dir: pathlib.Path, preset: SuitePreset, *, data_root: str | None = None,
             extra_overrides: dict | None = None, progress: bool = True, log: Callable[[str], None] = _log,
             stages: Sequence[str] | None = None, reuse_runs: dict | None = None) -> dict:
    """Run (or finish) every stage of one task; returns (and writes) ``task_result.json``.

    ``stages``: the registered stages to train (default: all; their inputs are added). ``reuse_runs``:
    ``{stage: RUN_DIR}`` of finished runs (seed 0) used instead of training them (a teacher the user already
    trained with the same stage preset, the Diffusion Policy of an earlier suite run kept while the teacher's recipe
    changes); a reused stage's inputs are reused too (:func:`run_suite` checks it). Reused runs are recorded in the
    result. An existing ``task_result.json`` is returned as it is when it holds the same stages
    and reused runs; otherwise the task is finished again (what exists is reused where it still applies).
    """
    spec = get_task(task)
    reuse = {k: v for k, v in (reuse_runs or {}).items() if v is not None}
    trained = suite_stages(stages)
    task_dir.mkdir(parents=True, exist_ok=True)
    done = task_dir / "task_result.json"
    if done.exists():
        result = json.loads(done.read_text())
        had = result.get("reused_runs") or {}
        if (sorted(result.get("checkpoints", {})) == sorted(st.method for st in trained) and set(had) == set(reuse)
                and all(_same_path(had[k], v) for k, v in reuse.items())):
            return result
        log(f"{task}: {done} holds other stages or reused runs: finishing the task again")
    t_task = time.time()
    # -- data ---------------------------------------------------------------------------------------
    demos = functools.partial(_task_demos, task, task_dir, preset, data_root, progress, log)
    data_dir = demos("data", "", preset.num_demos, DEMO_SEED_BASE)
    heldout = demos("heldout", "_heldout", preset.heldout_demos, HELDOUT_SEED_BASE) if preset.heldout_demos else None
    # -- training and evaluation per seed ---------------------------------------------------------------
    rows = evaluation_rows(trained)
    seeds = eval_seeds(preset.episodes)
    per_seed: dict = {row: {} for row in rows}
    curves: dict = {get_stage(n).method: {} for n in stage_names() if n in {st.name for st in trained}}
    ckpts_s0 = None
    for seed in preset.seeds:
        ckpts = {}
        for stage in trained:
            run_dir = task_dir / f"{stage.method}_s{seed}"
            cfg = _stage_config(stage, preset, seed, extra_overrides, heldout, progress)
            if reuse.get(stage.name) is not None and seed == preset.seeds[0]:
                ckpts[stage.name] = _external_run(reuse[stage.name], stage, cfg.steps, spec.task_id, preset)
                run_dir = ckpts[stage.name].parent.parent
                log(f"{task}: reusing the {stage.name} run {run_dir}")
            else:
                log(f"{task}: {stage.method} seed {seed} ({cfg.steps} steps)")
                t0 = time.time()
                ckpts[stage.name] = finish_stage(stage, data_dir, run_dir, cfg,
                                                 **{i: ckpts[i] for i in stage.inputs})
                log(f"{task}: {stage.method} seed {seed} ready ({time.time() - t0:.0f} s)")
            curves[stage.method][str(seed)] = learning_curve(run_dir)
        ckpts_s0 = ckpts_s0 or ckpts
        for method, pspec in _policy_specs(rows, ckpts).items():
            out = task_dir / "eval" / f"{method}_s{seed}.json"
            # the suite's own file: reused only when it evaluated this checkpoint (a --<stage>-run added since)
            if not out.exists() or not _same_path(EvalResult.from_json(str(out)).info.get("checkpoint"), pspec["path"]):
                if preset.threads:
                    torch.set_num_threads(preset.threads)
                overrides = {k: v for k, v in pspec.items() if k not in ("path", "kind")}
                policy, _ = load_policy(pspec["path"], kind=pspec["kind"], **overrides)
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
    specs = _policy_specs(rows, ckpts_s0)
    lat = json.loads(lat_path.read_text()) if lat_path.exists() else {}
    if set(lat) != set(specs) or any(not _same_path(lat[k].get("checkpoint", s["path"]), s["path"])
                                     for k, s in specs.items()):  # (a file without checkpoints: as measured)
        lat = measure_latency(specs, preset, log=log, task=task)
        write_json(lat_path, {k: {**v.to_dict(), "checkpoint": specs[k]["path"]} for k, v in lat.items()})
    latency = {k: {kk: vv for kk, vv in v.items() if kk != "times_ms"}
               for k, v in json.loads(lat_path.read_text()).items()}
    methods = {stage.name: stage.method for stage in trained}
    result = {"task": task, "tier": spec.tier, "episodes": preset.episodes, "seeds": list(preset.seeds),
              "first_seed": seeds[0], "reused_runs": reuse,
              "checkpoints": {methods[k]: str(v) for k, v in (ckpts_s0 or {}).items()},
              "labels": {row: spec.get("label", row) for row, (_, spec) in rows.items()},
              "methods": per_seed, "latency": latency, "curves": curves, "data_dir": str(data_dir),
              "seconds": time.time() - t_task}
    write_json(done, result)
    return result


def _task_demos(task: str, task_dir: pathlib.Path, preset: SuitePreset, data_root: str | None, progress: bool,
                log: Callable[[str], None], name: str, suffix: str, num_demos: int, seed_base: int) -> pathlib.Path:
    """A dataset of the task: ``DATA_ROOT/<task slug><suffix>`` when frozen there, else ``TASK_DIR/<name>``
    (collected once: ``num_demos`` demos from episode seed ``seed_base``, the preset's observations), checked
    against the preset's observations. The training demos are ``("data", "", num_demos, DEMO_SEED_BASE)``, the
    held-out ones ``("heldout", "_heldout", heldout_demos, HELDOUT_SEED_BASE)``; a partial one is refused."""
    frozen = pathlib.Path(data_root) / f"{task_slug(task)}{suffix}" if data_root is not None else None
    if frozen is not None and (frozen / "metadata.json").exists():
        out = frozen
        log(f"{task}: using the frozen dataset {out}")
    else:
        out = task_dir / name
        if not (out / "metadata.json").exists():
            log(f"{task}: collecting {num_demos} demos into {out} ({preset.obs}, seeds {seed_base}+)")
            collect_demos(task, num_demos, out, progress=progress, overwrite=out.exists(), obs=preset.obs,
                          image_size=preset.image_size, camera=preset.camera, seed_base=seed_base)
    partial = partial_reason(json.loads((out / "metadata.json").read_text()))
    if partial is not None:
        raise SuiteError(f"{out} is a partial dataset, {partial}: the suite does not train on it; collect the demos "
                         f"again (`frmd collect`) into DATA_ROOT/{task_slug(task)}{suffix} and give --data-root")
    _check_observations(out, preset)
    return out


def _observation_mismatch(meta: dict, preset: SuitePreset) -> str | None:
    """How the observations a dataset's ``meta`` records differ from the preset's (another mode, image size or
    camera), or None."""
    have = env_setup(meta)
    if have["obs"] != preset.obs:
        return f"{have['obs']!r} observations but the preset trains on {preset.obs!r}"
    want = {"image_size": preset.image_size, "camera": preset.camera}
    bad = [f"{k} {have.get(k)!r} (the preset's {v!r})" for k, v in want.items()
           if "pixels" in preset.obs and v is not None and have.get(k) != v]
    return f"images of {', '.join(bad)}" if bad else None


def _check_observations(data_dir: pathlib.Path, preset: SuitePreset) -> None:
    """Refuse a (frozen) dataset whose observations are not the preset's: another mode, image size or camera."""
    bad = _observation_mismatch(json.loads((data_dir / "metadata.json").read_text()), preset)
    if bad:
        raise SuiteError(f"{data_dir} holds {bad}: collect a dataset with the preset's (--obs, --image-size, "
                         "--camera), or give another --data-root")


def measure_latency(specs: dict, preset: SuitePreset, *, log=_log, task: str | None = None) -> dict:
    """Latency (``docs/protocol.md`` §Latency) of every method, interleaved in one (isolated, for real presets)
    process; per env step = per call / each policy's chunk (``bench`` reads it from the loaded policy)."""
    kw = dict(warmup=preset.latency_warmup, iters=preset.latency_iters, rounds=preset.latency_rounds)
    threads = preset.threads or 1
    log(f"latency: {', '.join(specs)} ({'isolated process, ' if preset.latency_isolated else ''}{threads} thread(s))")
    if preset.latency_isolated:
        plugins = {n: t for n, t in STAGE_TARGETS.items() if isinstance(t, str)}  # importable by the worker
        return bench.time_isolated("checkpoints",
                                   {"checkpoints": specs, "stages": plugins}, threads=threads, interleaved=True, **kw)
    pols, example = bench.policies_from_checkpoints(specs)
    return bench.time_interleaved(pols, example, threads=threads, **kw)


def _check_settings(preset: SuitePreset, trained: Sequence, extra: dict | None, reuse_runs: dict | None,
                    tasks: Sequence[str]) -> dict:
    """Refuse, before any task runs, what would fail only later: a preset's episode and thread counts, every stage
    config of every seed (its ``__post_init__`` names the bad field: ``--teacher-steps 0``, ``--frmd-steps -2``, a
    negative ``--eval-every``), and every reused run (``reuse_runs``: ``{stage: {task: run}}``) that is missing, of
    another kind or unfinished, or that would be ignored or mismatched: for a task not among ``tasks`` (a typo, a
    slug), of a stage not trained (``--stages``), or of a stage whose inputs are trained anew (a student reused
    beside a new teacher would be scored next to a teacher it was not distilled from). Returns the reused runs as
    ``{stage: {task id: run}}`` (``get_task(t).task_id``), as :func:`run_suite` looks them up."""
    if int(preset.episodes) < 1:
        raise ValueError(f"episodes must be >= 1 (the test episodes per cell), got {preset.episodes}")
    if int(preset.num_demos) < 1:
        raise ValueError(f"num_demos must be >= 1, got {preset.num_demos}")
    if int(preset.threads) < 0:
        raise ValueError(f"threads must be >= 0 (0: torch's default), got {preset.threads}")
    configs = {stage.name: [_stage_config(stage, preset, seed, extra) for seed in preset.seeds] for stage in trained}
    by_name = {stage.name: stage for stage in trained}
    ids, runs, given = [get_task(t).task_id for t in tasks], {}, {}
    for name, by_task in (reuse_runs or {}).items():  # the task ids first, so that the inputs can be looked up
        for task, run in ((t, r) for t, r in by_task.items() if r is not None):
            try:
                tid = get_task(task).task_id
            except (ValueError, ImportError):
                tid = None
            if tid not in ids:
                what = "is not a task id" if tid is None else "is not among the tasks being run"
                raise SuiteError(f"--{name}-run {task}={run}: {task!r} {what} (tasks being run: {', '.join(tasks)}), "
                                 "so the run would be ignored")
            if tid in runs.get(name, {}):
                raise SuiteError(f"--{name}-run {task}={run}: {tid} is given a {name} run twice "
                                 f"({given[name, tid]}={runs[name][tid]} too)")
            runs.setdefault(name, {})[tid], given[name, tid] = run, task
    for name, by_task in runs.items():
        for tid, run in by_task.items():
            flag = f"--{name}-run {given[name, tid]}={run}"
            if name not in by_name:
                raise SuiteError(f"{flag}: the stages trained ({', '.join(st.name for st in trained)}) do not include "
                                 f"the {name}, so the run would be ignored")
            for need in by_name[name].inputs:
                if tid not in runs.get(need, {}):
                    raise SuiteError(f"{flag}: the {name} trains from the {need}, which this suite would train anew "
                                     f"for {tid}; give the {need} run it was trained from too (--{need}-run {tid}=...)")
            try:  # reused for the first seed, as run_task does
                _external_run(run, by_name[name], configs[name][0].steps, tid, preset)
            except (CheckpointError, SuiteError) as e:
                raise SuiteError(f"{flag}: {e}") from None
    return runs


def run_suite(tasks: Sequence[str] | None, out: str | os.PathLike, preset: str | SuitePreset = "cpu-small", *,
              data_root: str | None = None, extra_overrides: dict | None = None, progress: bool = True,
              preset_name: str | None = None, log: Callable[[str], None] = _log,
              reuse_runs: dict | None = None, stages: Sequence[str] | None = None) -> dict:
    """Run the suite task by task (resumable; module docstring) and write the report after each task.

    ``stages``: the registered stages to train (default: all, see :func:`suite_stages`). ``reuse_runs``:
    ``{stage: {task: RUN_DIR}}``, finished runs (seed 0) used instead of training them (``--<stage>-run``).
    Returns the file map of :func:`write_report`. A task that fails is logged and skipped (its partial
    outputs stay for a later resume); the error is re-raised after the remaining tasks ran.
    """
    if isinstance(preset, str):
        if preset not in SUITE_PRESETS:
            raise ValueError(f"unknown suite preset {preset!r}; choose from {sorted(SUITE_PRESETS)}")
        preset_name, preset = preset, SUITE_PRESETS[preset]
    preset_name = preset_name or preset.stage_preset
    tasks = list(tasks) if tasks else list(SUITE)
    for t in tasks:
        get_task(t)  # fail fast on a typo, before anything runs
    trained = suite_stages(stages)  # and on an unknown stage
    reuse_runs = _check_settings(preset, trained, extra_overrides, reuse_runs, tasks)
    out = pathlib.Path(out)
    _check_out_dir(out, preset_name, preset, [st.name for st in trained], reuse_runs)
    finished = [json.loads(p.read_text())["task"] for p in out.glob("*/task_result.json")]
    try:  # the report written after each task replaces only its own files: refused now, before any task runs
        check_outputs(report_outputs(out, [*tasks, *finished]))
    except FileExistsError as e:
        raise SuiteError(str(e)) from None
    failures = []
    for task in tasks:
        tid = get_task(task).task_id  # how _check_settings keys the reused runs
        try:
            run_task(task, out / task_slug(task), preset, data_root=data_root, extra_overrides=extra_overrides,
                     progress=progress, log=log, stages=stages,
                     reuse_runs={st: r[tid] for st, r in reuse_runs.items() if tid in r})
        except KeyboardInterrupt:
            raise
        except Exception as e:  # keep going: finished tasks stay, this one resumes next time
            if interrupt.requested():  # the error came from a signal (torchrl_frmd.interrupt): stop the suite
                raise KeyboardInterrupt from e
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
    s.add_argument("--stages", nargs="*", default=None, choices=stage_names(),
                   help="stages to train (default: every registered one; the stages they train from are added)")
    for stage in stage_names():
        s.add_argument(f"--{stage}-steps", type=int, default=None, dest=f"steps_{stage}",
                       help=f"override the {stage} training steps")
    s.add_argument("--eval-every", type=int, default=None, help="training-time evaluation interval (all stages)")
    for stage in stage_names():
        s.add_argument(f"--{stage}-run", action="append", default=[], metavar="TASK=RUN_DIR", dest=f"run_{stage}",
                       help=f"reuse a finished {stage} run for TASK (seed 0) instead of training one; repeatable")
    s.add_argument("--no-progress", action="store_true")
    r = sub.add_parser("report", help="rebuild the tables and plots of a results directory")
    r.add_argument("out")
    a = p.parse_args(argv)
    if a.command == "report":
        try:
            files = write_report(a.out)
        except (FileExistsError, ValueError) as e:
            print(f"frmd bench report: error: {e}", file=sys.stderr)
            return 2
        for name, path in files.items():
            print(f"{name}: {path}")
        return 0
    preset = SUITE_PRESETS[a.preset]
    changes = {k: v for k, v in (("episodes", a.episodes), ("num_demos", a.num_demos), ("threads", a.threads))
               if v is not None}
    if a.seeds:
        changes["seeds"] = tuple(a.seeds)
    over = {st: dict(preset.stage_overrides.get(st, {})) for st in stage_names()}
    for st in over:
        steps = getattr(a, f"steps_{st}")
        if steps is not None:
            over[st]["steps"] = steps
            over[st].setdefault("warmup_steps", min(500, max(1, steps // 10)))
        if a.eval_every is not None:
            over[st]["eval_every"] = a.eval_every
    preset = dataclasses.replace(preset, stage_overrides=over, **changes)
    reuse_runs = {}
    for stage in stage_names():
        for item in getattr(a, f"run_{stage}"):
            task, sep, path = item.partition("=")
            if not sep:
                p.error(f"--{stage}-run wants TASK=RUN_DIR, got {item!r}")
            if task in reuse_runs.get(stage, {}):
                p.error(f"--{stage}-run {task}= is given twice ({reuse_runs[stage][task]!r} and {path!r})")
            reuse_runs.setdefault(stage, {})[task] = path
    out = a.out or os.path.join("results", datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"))
    try:
        files = run_suite(a.tasks, out, preset, data_root=a.data_root, progress=not a.no_progress,
                          preset_name=a.preset, reuse_runs=reuse_runs, stages=a.stages)
    except (SuiteError, ValueError) as e:
        print(f"frmd bench suite: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # SIGINT or SIGTERM (torchrl_frmd.interrupt)
        what = str(e) or f"interrupted by {interrupt.signal_name()}"
        print(f"frmd bench suite: {what}; the finished tasks and stages in {out} are kept (a training stage keeps "
              "its last.pt); run the same command again to continue", file=sys.stderr)
        return interrupt.exit_code()
    print(f"wrote {out}:")
    for name, path in files.items():
        print(f"  {name}: {path}")
    return 0
