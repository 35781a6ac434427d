"""The easy tier's training seeds, run one suite call per task and seed, gathered into one table.

Issue 20's seed runs outlive no machine: each ``frmd bench suite --seeds S`` call writes a results directory that is
gone with the session. What the tables need of it is small, so it is kept in git instead:

    python benchmarks/seed_tables.py summarize RUNS/easy/metaworld_dial-turn-v3_s2 --out docs/seeds
    python benchmarks/seed_tables.py table docs/seeds/*.json

``summarize`` reads every task of a suite results directory and writes, per task, training seed and exploration,
one JSON file ``OUT/<task slug>_s<seed>_<exploration>.json``: each row's successes and episodes, its smoothness
statistics (:func:`torchrl_frmd.report.smoothness_stats`: means over successful, failed and all episodes, with
their counts) and the validation curves. The suite's own evaluations (``TASK_DIR/eval/``) are the DETERMINISTIC
ones (fixed latent), ``benchmarks/reevaluate_suite.py --latent random`` writes the RANDOM ones (``eval_random/``).

``table`` merges those files per task and exploration into the suite's result layout and prints the suite's own
tables (:func:`torchrl_frmd.report.success_table`: mean ± std over the seeds with the Wilson interval of the
pooled episodes; :func:`torchrl_frmd.report.smoothness_table`: pooled over the seeds' episodes, successful and
all, with the FRMD / DP ratio), then the per-seed success of every row.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import pathlib
import sys

from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.evaluation import EvalResult, wilson_interval
from torchrl_frmd.files import check_writable, json_text, marker, read_json_object
from torchrl_frmd.report import (SMOOTHNESS_RATIOS, smoothness_ratio, smoothness_stats, smoothness_table,
                                 success_table)
from torchrl_frmd.tasks import task_slug

#: the evaluation folder of a task directory per exploration type
EVAL_DIRS = {"deterministic": "eval", "random": "eval_random"}


def summarize(results: list[pathlib.Path], out: pathlib.Path) -> list[pathlib.Path]:
    """One summary file per task, seed and exploration of the suite results directories ``results``, in ``out``;
    every file is checked (:func:`~torchrl_frmd.files.check_writable`) before the first is written."""
    todo = [item for r in results for item in _summaries(r, out)]
    for path, _ in todo:
        check_writable(path, "report")
    out.mkdir(parents=True, exist_ok=True)
    for path, data in todo:
        atomic_write_text(path, json_text(data, indent=1) + "\n")
    return [p for p, _ in todo]


def _summaries(results: pathlib.Path, out: pathlib.Path) -> list[tuple[pathlib.Path, dict]]:
    todo = []
    for task_dir in sorted(d for d in results.iterdir() if (d / "task_result.json").is_file()):
        res = json.loads((task_dir / "task_result.json").read_text())
        for exploration, sub in EVAL_DIRS.items():
            if not (task_dir / sub).is_dir():
                continue
            for seed in res["seeds"]:
                rows = {}
                for row in res["methods"]:
                    path = task_dir / sub / f"{row}_s{seed}.json"
                    if path.is_file():
                        ev = EvalResult.from_json(str(path))
                        rows[row] = {"successes": sum(bool(x) for x in ev.success), "episodes": ev.num_episodes,
                                     "smoothness": smoothness_stats([ev]), "checkpoint": ev.info.get("checkpoint")}
                if rows:
                    name = f"{task_slug(res['task'])}_s{seed}_{exploration}.json"
                    todo.append((out / name, {**marker("report"), "task": res["task"], "tier": res.get("tier"),
                                              "seed": seed, "exploration": exploration, "labels": res.get("labels", {}),
                                              "rows": rows, "curves": {m: c.get(str(seed)) for m, c in
                                                                       res.get("curves", {}).items()}}))
    return todo


def pool_smoothness(stats: list[dict]) -> dict:
    """:func:`~torchrl_frmd.report.smoothness_stats` of the pooled episodes of several, from their means and counts
    (every episode weighs the same, as when the per-episode lists are concatenated)."""
    metrics = {}
    for name in stats[0]["metrics"]:
        metrics[name] = {}
        for tag in ("all", "success", "failure"):
            parts = [s["metrics"][name][tag] for s in stats if s["metrics"][name][tag]["n"]]
            n = sum(p["n"] for p in parts)
            metrics[name][tag] = {"mean": math.fsum(p["mean"] * p["n"] for p in parts) / n if n else None, "n": n}
    return {"episodes": sum(s["episodes"] for s in stats), "successes": sum(s["successes"] for s in stats),
            "seeds": sum(s["seeds"] for s in stats), "metrics": metrics}


def merge(summaries: list[dict]) -> dict[str, list[dict]]:
    """``{exploration: [task result]}`` in the suite's ``task_result.json`` layout (seeds side by side) with the
    pooled ``"smoothness"`` the report's tables read."""
    groups = collections.defaultdict(list)
    for s in summaries:
        groups[(s["exploration"], s["task"])].append(s)
    out = collections.defaultdict(list)
    for (exploration, task), runs in sorted(groups.items()):
        seeds = [r["seed"] for r in runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{task} ({exploration}): seed(s) {sorted({s for s in seeds if seeds.count(s) > 1})} "
                             "summarised twice")
        runs = sorted(runs, key=lambda r: r["seed"])
        methods = collections.defaultdict(dict)
        for r in runs:
            for row, v in r["rows"].items():
                lo, hi = wilson_interval(v["successes"], v["episodes"])
                methods[row][str(r["seed"])] = {"success_rate": v["successes"] / v["episodes"], "ci95": [lo, hi],
                                                "successes": v["successes"], "episodes": v["episodes"]}
        pooled = {row: pool_smoothness([r["rows"][row]["smoothness"] for r in runs if row in r["rows"]])
                  for row in methods}
        ratios = {f"{a}/{b}": smoothness_ratio(pooled.get(a), pooled.get(b)) for a, b in SMOOTHNESS_RATIOS
                  if a in pooled or b in pooled}
        episodes = sorted({v["episodes"] for r in runs for v in r["rows"].values()})
        out[exploration].append({"task": task, "tier": runs[0]["tier"], "labels": runs[0]["labels"],
                                 "episodes": episodes[0] if len(episodes) == 1 else episodes,
                                 "seeds": [r["seed"] for r in runs], "methods": dict(methods),
                                 "smoothness": {"methods": pooled, "ratios": ratios}})
    return out


def per_seed_table(results: list[dict]) -> str:
    """Markdown: the success (%) of every row per task and training seed."""
    rows = list(dict.fromkeys(m for r in results for m in r["methods"]))
    labels = {m: r["labels"].get(m, m) for r in results for m in r["methods"]}
    lines = ["| task | seed | " + " | ".join(labels[m] for m in rows) + " |", "|" + "---|" * (len(rows) + 2)]
    for r in results:
        for seed in r["seeds"]:
            cells = [r["methods"].get(m, {}).get(str(seed)) for m in rows]
            lines.append(f"| {r['task']} | {seed} | " + " | ".join(
                "—" if c is None else f"{100 * c['success_rate']:.1f}" for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("summarize", help="suite results directories -> one summary JSON per task, seed, exploration")
    s.add_argument("results", nargs="+", type=pathlib.Path)
    s.add_argument("--out", type=pathlib.Path, required=True)
    t = sub.add_parser("table", help="summary JSONs -> the tables")
    t.add_argument("summaries", nargs="+", type=pathlib.Path)
    a = p.parse_args(argv)
    if a.command == "summarize":
        for results in a.results:
            if not (results / "suite.json").is_file():
                p.error(f"{results} is no results directory of `frmd bench suite` (it has no suite.json)")
        try:
            written = summarize(a.results, a.out)
        except FileExistsError as e:  # before anything was written
            p.error(str(e))
        for path in written:
            print(f"wrote {path}")
        return 0
    summaries = []
    for f in a.summaries:
        obj = read_json_object(f)
        if obj is None or not {"task", "seed", "exploration", "rows"} <= set(obj):
            p.error(f"{f} is no summary of this script (write them with `seed_tables.py summarize`)")
        summaries.append(obj)
    for exploration, results in merge(summaries).items():
        print(f"\n## {exploration.upper()}\n\n{success_table(results)}\n\n{smoothness_table(results)}\n\n"
              f"{per_seed_table(results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
