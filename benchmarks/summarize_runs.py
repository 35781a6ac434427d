"""One markdown table over finished training runs: rollout success per evaluation, final loss, per-sigma loss.

The teacher and distillation studies (``docs/teacher.md``, ``docs/frmd.md``) train one run per row with
``frmd train-teacher`` / ``frmd distill`` (the training-time rollouts use the *validation* seeds, 200000+);
this script reads what the engine wrote into each run directory and prints the table::

    python benchmarks/summarize_runs.py RUNS/abl/D_enc RUNS/abl/D_mpd01 --labels base "MPD decoder"

Columns: success (in %) at every training-time evaluation, with the Wilson 95 % interval of the best one and
the number of episodes; the mean training loss over the last 250 steps; ``mse_low_sigma`` / ``mse_high_sigma``
(the loss of the samples below / above the median noise level) over the same steps; for runs trained with
``--heldout-data``, the held-out and training losses logged at the best evaluation (``eval/heldout_loss`` /
``eval/train_loss``, ``docs/data.md`` §5), else "-".
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib


def _series(run: pathlib.Path, name: str) -> dict[int, float]:
    """``{step: value}`` of a CSVLogger scalar (``logs/**/<name>.csv``); later rows win (resumed runs)."""
    out: dict[int, float] = {}
    for f in sorted(run.glob(f"logs/**/{name}.csv")):
        with open(f) as fh:
            for row in csv.reader(fh):
                try:
                    out[int(float(row[0]))] = float(row[1])
                except (ValueError, IndexError):
                    continue
    return out


def _wilson(p: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def _tail_mean(series: dict[int, float], last: int = 250) -> float:
    if not series:
        return float("nan")
    end = max(series)
    vals = [v for s, v in series.items() if s > end - last]
    return sum(vals) / len(vals)


def _fmt(x: float) -> str:
    return f"{x:.4f}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def summarize(run: pathlib.Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    succ = _series(run, "eval/success_rate")
    best_step = max(succ, key=lambda s: (succ[s], s)) if succ else None
    n = int(cfg.get("eval_episodes", 0))
    return {"run": str(run), "success": succ, "best_step": best_step, "episodes": n,
            "best_ci": _wilson(succ[best_step], n) if best_step is not None else None,
            "loss": _tail_mean(_series(run, "train/loss")),
            "mse_low": _tail_mean(_series(run, "train/mse_low_sigma")),
            "mse_high": _tail_mean(_series(run, "train/mse_high_sigma")), "steps": int(cfg["steps"]),
            "heldout": _series(run, "eval/heldout_loss"), "train_fixed": _series(run, "eval/train_loss")}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path)
    p.add_argument("--labels", nargs="*", default=None, help="one label per run (default: the folder name)")
    a = p.parse_args(argv)
    labels = a.labels or [r.name for r in a.runs]
    if len(labels) != len(a.runs):
        p.error("give one label per run")
    rows = [summarize(r) for r in a.runs]
    evals = sorted({s for r in rows for s in r["success"]})
    head = ["row"] + [f"success @ {s}" for s in evals] + ["best (95 % CI)", "loss", "mse σ<med", "mse σ>med",
                                                           "held-out / training loss @ best"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for label, r in zip(labels, rows):
        cells = [label] + [f"{100 * r['success'][s]:.1f}" if s in r["success"] else "-" for s in evals]
        if r["best_step"] is None:
            cells.append("-")
        else:
            lo, hi = r["best_ci"]
            cells.append(f"{100 * r['success'][r['best_step']]:.1f} @ {r['best_step']} ({100 * lo:.0f}-{100 * hi:.0f}, "
                         f"n={r['episodes']})")
        cells += [_fmt(r["loss"]), _fmt(r["mse_low"]), _fmt(r["mse_high"])]
        b = r["best_step"]  # the held-out loss of --heldout-data runs, at the best evaluation
        cells.append(f"{r['heldout'][b]:.4g} / {r['train_fixed'][b]:.4g}" if b in r["heldout"] and b in r["train_fixed"]
                     else "-")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
