"""What a run records besides checkpoints: its evaluation history and its logger scalars.

* ``RUN_DIR/eval_history.jsonl``: one JSON object per evaluation, ``{"step": k, "success_rate": ...}``, written
  by the engine itself (rank 0) the moment the evaluation ends. :func:`read_eval_history` and
  :func:`learning_curve` read it back (the suite's learning curves), so nothing parses a logger's files.
  A resumed run first drops the records after its checkpoint (they are evaluated again).
* Logger scalars (``train/*``, ``eval/*``) go through :class:`ScalarBuffer`: they are handed to the TorchRL
  logger when the checkpoint that covers their step is written (:meth:`ScalarBuffer.commit`), so a run
  killed between two checkpoints and resumed never logs a step twice, whatever the logger backend (CSV rows,
  tensorboard events, wandb points). The cost: a logger sees a step at most ``ckpt_every`` steps late (the
  progress bar and ``eval_history.jsonl`` are live).

Examples:
    >>> import tempfile, pathlib
    >>> run = pathlib.Path(tempfile.mkdtemp())
    >>> h = EvalHistory(run)
    >>> for step, sr in [(10, 0.2), (20, 0.5), (30, 0.4)]:
    ...     h.append({"step": step, "success_rate": sr})
    >>> h.truncate(20)  # a resume from step 20
    >>> learning_curve(run)
    ([10, 20], [0.2, 0.5])
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any

from torchrl_frmd.checkpoint import atomic_write_text

__all__ = ["EVAL_HISTORY", "EvalHistory", "read_eval_history", "learning_curve", "ScalarBuffer", "make_logger"]

#: file name of the evaluation history inside a run directory
EVAL_HISTORY = "eval_history.jsonl"


class EvalHistory:
    """Append-only ``RUN_DIR/eval_history.jsonl`` (module docstring)."""

    def __init__(self, run_dir: str | os.PathLike):
        self.path = pathlib.Path(run_dir) / EVAL_HISTORY

    def append(self, record: dict) -> None:
        """Add one evaluation ``{"step": int, <metric>: float, ...}`` (flushed at once)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def truncate(self, step: int) -> None:
        """Drop the records of evaluations after ``step`` (``step < 0``: all of them)."""
        if not self.path.exists():
            return
        keep = [r for r in read_eval_history(self.path.parent) if int(r["step"]) <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))


def read_eval_history(run_dir: str | os.PathLike) -> list[dict]:
    """Every evaluation record of a run, in the order written (``[]`` when it never evaluated)."""
    path = pathlib.Path(run_dir) / EVAL_HISTORY
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def learning_curve(run_dir: str | os.PathLike, metric: str = "success_rate") -> tuple[list, list]:
    """``(steps, values)`` of ``metric`` over a run's evaluations (the last record wins for a repeated step)."""
    points = {int(r["step"]): float(r[metric]) for r in read_eval_history(run_dir) if metric in r}
    steps = sorted(points)
    return steps, [points[s] for s in steps]


class ScalarBuffer:
    """Scalars waiting for the checkpoint that covers their step (module docstring)."""

    def __init__(self, logger: Any = None):
        self.logger = logger
        self.pending: list[tuple[str, float, int]] = []

    def add(self, name: str, value: float, step: int) -> None:
        if self.logger is not None:
            self.pending.append((name, float(value), int(step)))

    def commit(self) -> None:
        """Hand every pending scalar to the logger, in the order logged."""
        for name, value, step in self.pending:
            self.logger.log_scalar(name, value, step=step)
        self.pending = []


def make_logger(cfg, run_dir: pathlib.Path, *, log_hparams: bool):
    """The TorchRL logger of ``cfg.logger`` (``"csv"``, ``"tensorboard"``, ``"wandb"``) under ``RUN_DIR/logs``."""
    if cfg.logger == "none":
        return None
    if cfg.logger == "csv":
        from torchrl.record.loggers.csv import CSVLogger  # torchrl's logger package loads on first use

        logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))
    else:
        from torchrl.record.loggers import get_logger

        try:
            logger = get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs")
        except ImportError as e:
            raise ImportError(f"logger={cfg.logger!r} needs its package installed ({e}); use --logger csv") from e
    if log_hparams:
        logger.log_hparams({k: str(v) for k, v in dataclasses.asdict(cfg).items()})
    return logger
