"""The report of a ``frmd bench suite`` results directory: success aggregation, tables, plots.

Everything here reads the ``*/task_result.json`` files the suite writes (:mod:`torchrl_frmd.suite`), so
``frmd bench report OUT`` rebuilds every table and plot without the stages that produced them. The rows are the
methods present in the results (their labels are recorded in each ``task_result.json``).

Examples:
    >>> res = [{"task": "t", "tier": "easy", "episodes": 20, "seeds": [0], "labels": {"m": "my method"},
    ...         "methods": {"m": {"0": {"success_rate": 0.5, "successes": 10, "episodes": 20}}}}]
    >>> report_methods(res), "my method" in success_table(res)
    (['m'], True)
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Sequence

import matplotlib.pyplot as plt

from torchrl_frmd import plots
from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.files import describe_entries
from torchrl_frmd.evaluation.results import EvalResult, wilson_interval
from torchrl_frmd.tasks import task_slug

__all__ = ["METHODS", "LABELS", "aggregate_success", "report_methods", "success_table", "latency_table",
           "smoothness_table", "write_report", "write_json"]

#: the evaluation rows of the built-in stages (teacher, distill, dp); a suite run has one row per
#: ``Stage.evaluations`` entry of every stage it trains (:func:`torchrl_frmd.suite.evaluation_rows`)
METHODS = ("teacher", "teacher-1", "frmd", "dp")
#: row labels of results written before task_result.json recorded its own (``"labels"``)
LABELS = {"teacher": "MPD teacher", "teacher-1": "teacher, 1 step", "frmd": "FRMD (1 step)", "dp": "Diffusion Policy"}


def write_json(path: pathlib.Path, data) -> None:
    """``data`` as indented JSON at ``path``, atomically."""
    atomic_write_text(str(path), json.dumps(data, indent=1, default=float))


# ---------------------------------------------------------------------------------------------------
# aggregation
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


def report_methods(results: Sequence[dict]) -> list[str]:
    """The evaluation rows present in ``results``, in order of first appearance (the built-in ones for none)."""
    out: list[str] = []
    for r in results:
        out += [m for m in r.get("methods", {}) if m not in out]
    return out or list(METHODS)


def _label(results: Sequence[dict], method: str) -> str:
    for r in results:
        if method in r.get("labels", {}):
            return r["labels"][method]
    return LABELS.get(method, method)


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f}"


def _fmt_rate(res: dict, method: str) -> str:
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
    methods = report_methods(results)
    head = "| task | tier | " + " | ".join(_label(results, m) for m in methods) + " |"
    lines = [head, "|" + "---|" * (len(methods) + 2)]
    for r in results:
        lines.append(f"| {r['task']} | {r.get('tier') or '—'} | " + " | ".join(_fmt_rate(r, m) for m in methods) + " |")
    aggs = {m: aggregate_success(results, m) for m in methods}
    tiers = sorted({t for a in aggs.values() for t in a["tier_means"]}, key=lambda t: _TIER_ORDER.get(t, 9))
    for t in tiers:
        lines.append(f"| **{t} (tier mean)** | {t} | " + " | ".join(_pct(aggs[m]["tier_means"].get(t, float('nan')))
                                                                 for m in methods) + " |")
    lines.append("| **mean of tier means** (FRMD convention) | all | " + " | ".join(
        f"{_pct(a['mean_of_tier_means'])} [{_pct(a['mot_ci95'][0])}, {_pct(a['mot_ci95'][1])}]"
        for a in aggs.values()) + " |")
    lines.append("| **mean over tasks** | all | " + " | ".join(
        f"{_pct(a['task_mean'])} [{_pct(a['task_ci95'][0])}, {_pct(a['task_ci95'][1])}]" for a in aggs.values()) + " |")
    eps = sorted({r["episodes"] for r in results})
    seeds = sorted({len(r["seeds"]) for r in results})
    lines += ["", f"Success rate in % of {'/'.join(map(str, eps))} evaluation episodes per task and training seed "
              f"({'/'.join(map(str, seeds))} seed(s); '± x' = std over seeds), checkpoint best.pt, selected on "
              "validation seeds. Brackets: "
              "Wilson 95 % interval of the pooled episodes (per task and mean over tasks) and, for the mean of tier "
              "means, a Wilson interval at the Kish effective number of episodes of that weighted mean."]
    return "\n".join(lines)


def latency_table(results: Sequence[dict]) -> str:
    """Markdown: per task and method p50/p90/p99 per call, per step, NFE, MFLOP, speed-ups, in-loop p50."""
    lines = ["| task | method | NFE | MFLOP/call | p50 ms/call | p90 | p99 | p50 ms/step | teacher / this | "
             "DP / this | in-loop p50 ms |", "|" + "---|" * 11]
    methods = report_methods(results)
    for r in results:
        lat = r.get("latency", {})
        for m in methods:
            s = lat.get(m)
            if s is None:
                continue
            flops = "n/a" if s.get("flops") is None else f"{s['flops'] / 1e6:.1f}"
            tr = lat.get("teacher", {}).get("p50_ms", float("nan")) / s["p50_ms"]
            dr = lat.get("dp", {}).get("p50_ms", float("nan")) / s["p50_ms"]
            inloop = [v["call_ms"]["p50"] for v in r["methods"].get(m, {}).values()]
            il = f"{inloop[0]:.2f}" if inloop else "n/a"
            lines.append(f"| {r['task']} | {_label(results, m)} | {s.get('nfe')} | {flops} | {s['p50_ms']:.2f} | "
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

    methods = report_methods(results)
    for r in results:
        for m in methods:
            runs = list(r["methods"].get(m, {}).values())
            if not runs:
                continue
            mm = lambda k: (lambda v: sum(v) / len(v) if v else float("nan"))(  # noqa: E731
                [x["metrics"].get(k) for x in runs if x["metrics"].get(k) == x["metrics"].get(k)
                 and x["metrics"].get(k) is not None])
            lines.append(f"| {r['task']} | {_label(results, m)} | {f(mm('nonsmooth_robust/all'))} | "
                         f"{f(mm('nonsmooth_robust/success'))} / {f(mm('nonsmooth_robust/failure'))} | "
                         f"{f(mm('nonsmooth_robust_per_m/all'))} | {f(mm('nonsmooth_literal/all'))} | "
                         f"{f(mm('ldlj/all'), 2)} |")
    lines += ["", "Mean per evaluation episode. Robust N: path resampled every 5 mm of arc length, Menger curvature "
              "in cm⁻¹, k > 1 (turn > 29° between 5 mm chords); literal N: raw control-rate samples, metres, "
              "k > 1 m⁻¹, chords < 0.1 mm masked (saturates on real paths); LDLJ: log dimensionless jerk of the "
              "speed profile (higher = smoother). Definitions: torchrl_frmd/metrics.py, docs/protocol.md §Smoothness."]
    return "\n".join(lines)


def write_report(out: str | os.PathLike) -> dict:
    """(Re)build every table and plot of ``out`` from its ``*/task_result.json``; returns the file map.

    Raises:
        FileExistsError: ``out`` is not a results directory of ``frmd bench suite`` (no ``suite.json``): the
            report's files (``report.md``, ``results.json``, ...) are written only where the suite wrote.
    """
    out = pathlib.Path(out)
    if not (out / "suite.json").is_file():
        what = f"it holds {describe_entries(out)}" if out.is_dir() else "it is not a directory"
        raise FileExistsError(f"{out} is not a results directory of `frmd bench suite` (no suite.json; {what}); the "
                              f"report is written only into one")
    results = [json.loads(p.read_text()) for p in sorted(out.glob("*/task_result.json"))]
    files = {}
    tables = {"success_table.md": success_table(results), "latency_table.md": latency_table(results),
              "smoothness_table.md": smoothness_table(results)}
    for name, text in tables.items():
        files[name] = str(atomic_write_text(out / name, text + "\n"))
    summary = {"tasks": [r["task"] for r in results],
               "aggregates": {m: aggregate_success(results, m) for m in report_methods(results)}, "results": results}
    write_json(out / "results.json", summary)
    files["results.json"] = str(out / "results.json")
    images = []
    for r in results:
        slug = task_slug(r["task"])
        curves = {m: [tuple(v) for v in runs.values()] for m, runs in r["curves"].items()}
        fig = plots.plot_learning_curves(curves, title=f"{r['task']}: success during training",
                                         out=str(out / f"learning_curves_{slug}.png"))
        plt.close(fig)
        paths = {}
        for m in r["methods"]:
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
    atomic_write_text(out / "report.md", "\n".join(report) + "\n")
    files["report.md"] = str(out / "report.md")
    return files
