"""Statistics and records of an evaluation: :class:`EvalResult` (per-episode lists, summaries, JSON, TensorDict)
and :func:`wilson_interval` (the success rate's 95 % interval, since 10-20 episodes give wide binomial errors).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from tensordict import TensorDict

from torchrl_frmd import metrics as M
from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.files import check_writable, json_text, marker

__all__ = ["EvalResult", "wilson_interval", "EVAL_FORMAT_VERSION"]

#: bumped whenever the JSON layout written by :meth:`EvalResult.to_json` changes
EVAL_FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927), 95 % by default.

    ``centre = (p + z²/2n) / (1 + z²/n)``, ``half = z·sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n)``, with
    ``p = successes / n``. Unlike the normal approximation it stays inside [0, 1] and is not degenerate
    at p = 0 or 1 (20/20 successes give [0.839, 1]).

    Examples:
        >>> lo, hi = wilson_interval(20, 20)
        >>> round(lo, 3), hi
        (0.839, 1.0)
        >>> lo, hi = wilson_interval(5, 10)
        >>> round(lo, 3), round(hi, 3)
        (0.237, 0.763)
    """
    if n <= 0:
        raise ValueError(f"wilson_interval needs n >= 1 trials, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# ---------------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------------
@dataclass
class EvalResult:
    """Per-episode records of one :func:`evaluate` call.

    Attributes:
        task: task name.
        seeds, success, lengths, first_success: per-episode lists (``first_success`` is -1 on failure).
        paths: per-episode end-effector paths (T_i + 1, 3) in metres, or ``None`` if the env has no
            ``"ee_pos"``.
        actions: per-episode executed env-scale actions (T_i, D).
        call_times: wall time (s) of every policy call made inside the rollout loop (including calls of
            steps past a worker's last recorded episode, so ``len(call_times) >= sum(num_calls)``).
        num_calls: per-episode number of policy calls (chunks started), ``ceil(T_i / n_exec)``.
        metrics: per-episode smoothness metrics (name -> list of floats), see :mod:`torchrl_frmd.metrics`.
        n_exec: actions executed per policy call; ``dt``: control period (s).
        info: free-form metadata (policy class, NFE, wall time, ...).

    Examples:
        >>> import torch
        >>> r = EvalResult("toy", seeds=[0, 1], success=[True, False], lengths=[3, 5], first_success=[2, -1],
        ...                paths=[torch.zeros(4, 3), torch.zeros(6, 3)], actions=[torch.zeros(3, 2), torch.zeros(5, 2)],
        ...                call_times=[1e-3, 2e-3], n_exec=12, dt=0.1)
        >>> r.success_rate, r.num_episodes
        (0.5, 2)
        >>> td = r.to_tensordict()
        >>> td.batch_size, td["path"].shape, bool(td["path_mask"][1].all()), int(td["path_mask"][0].sum())
        (torch.Size([2]), torch.Size([2, 6, 3]), True, 4)
    """

    task: str
    seeds: list
    success: list
    lengths: list
    first_success: list
    paths: list | None
    actions: list
    call_times: list
    n_exec: int
    dt: float
    metrics: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    num_calls: list = field(default_factory=list)

    # -- summaries ----------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.success)

    @property
    def num_successes(self) -> int:
        return int(sum(bool(s) for s in self.success))

    @property
    def success_rate(self) -> float:
        return self.num_successes / self.num_episodes

    @property
    def ci95(self) -> tuple[float, float]:
        """Wilson 95 % interval of :attr:`success_rate`."""
        return wilson_interval(self.num_successes, self.num_episodes)

    def call_time_quantiles(self, qs: Sequence[float] = (0.5, 0.9, 0.99)) -> dict:
        """In-loop policy call time quantiles in milliseconds (``docs/protocol.md`` §In-loop cross-check)."""
        if not self.call_times:
            return {f"p{round(q * 100)}": float("nan") for q in qs}
        t = torch.tensor(self.call_times, dtype=torch.float64) * 1e3
        return {f"p{round(q * 100)}": float(torch.quantile(t, q)) for q in qs}

    def metric_summary(self) -> dict:
        """Mean of every per-episode metric over all / successful / failed episodes (undefined ones ignored;
        :func:`torchrl_frmd.metrics.episode_means`)."""
        return {f"{name}/{tag}": float("nan") if g["mean"] is None else g["mean"]
                for name, vals in self.metrics.items() for tag, g in M.episode_means(vals, self.success).items()}

    def summary(self) -> dict:
        lo, hi = self.ci95
        return {"task": self.task, "episodes": self.num_episodes, "successes": self.num_successes,
                "success_rate": self.success_rate, "ci95": [lo, hi],
                "mean_length": sum(self.lengths) / self.num_episodes, "n_exec": self.n_exec,
                "call_ms": self.call_time_quantiles(), "num_calls": int(sum(self.num_calls)),
                "metrics": self.metric_summary(), **{k: v for k, v in self.info.items() if _jsonable(v)}}

    # -- containers ---------------------------------------------------------------------------------
    def to_tensordict(self) -> TensorDict:
        """All episodes as one TensorDict of batch [E]; paths/actions padded (last value) with masks."""
        E = self.num_episodes
        T = max(self.lengths) if self.lengths else 0
        D = self.actions[0].shape[-1] if self.actions and self.actions[0].ndim == 2 else 0
        act = torch.zeros(E, T, D)
        amask = torch.zeros(E, T, dtype=torch.bool)
        for i, a in enumerate(self.actions):
            act[i, : a.shape[0]] = a
            amask[i, : a.shape[0]] = True
        data = {"seed": torch.tensor(self.seeds, dtype=torch.int64), "success": torch.tensor(self.success),
                "length": torch.tensor(self.lengths, dtype=torch.int64),
                "first_success": torch.tensor(self.first_success, dtype=torch.int64),
                "action": act, "action_mask": amask}
        if self.paths is not None:
            path = torch.zeros(E, T + 1, 3)
            pmask = torch.zeros(E, T + 1, dtype=torch.bool)
            for i, p in enumerate(self.paths):
                path[i, : p.shape[0]] = p
                path[i, p.shape[0]:] = p[-1]
                pmask[i, : p.shape[0]] = True
            data.update(path=path, path_mask=pmask)
        for name, vals in self.metrics.items():
            data[("metrics", name)] = torch.tensor([float("nan") if x is None else x for x in vals],
                                                   dtype=torch.float64)
        td = TensorDict(batch_size=[E])
        for k, v in data.items():
            td.set(k, v)
        return td

    def to_dict(self) -> dict:
        return {**marker("evaluation"), "format_version": EVAL_FORMAT_VERSION, "summary": self.summary(),
                "task": self.task,
                "seeds": list(map(int, self.seeds)), "success": [bool(s) for s in self.success],
                "lengths": list(map(int, self.lengths)), "first_success": list(map(int, self.first_success)),
                "paths": None if self.paths is None else [p.tolist() for p in self.paths],
                "actions": [a.tolist() for a in self.actions], "call_times": list(map(float, self.call_times)),
                "n_exec": int(self.n_exec), "dt": float(self.dt), "metrics": self.metrics,
                "num_calls": list(map(int, self.num_calls)),
                "info": {k: v for k, v in self.info.items() if _jsonable(v)}}

    def to_json(self, path: str) -> str:
        """Write :meth:`to_dict` as JSON atomically (temp file + ``os.replace``); returns ``path``. A
        ``FileExistsError`` when ``path`` holds anything else than an evaluation result (``files.check_writable``)."""
        check_writable(path, "evaluation")
        atomic_write_text(path, json_text(self.to_dict()))
        return path

    @classmethod
    def from_dict(cls, d: dict) -> "EvalResult":
        if d.get("format_version") != EVAL_FORMAT_VERSION:
            raise ValueError(f"evaluation file has format_version {d.get('format_version')!r}, this version of "
                             f"torchrl_frmd reads {EVAL_FORMAT_VERSION}: re-run the evaluation")
        return cls(task=d["task"], seeds=d["seeds"], success=d["success"], lengths=d["lengths"],
                   first_success=d["first_success"],
                   paths=None if d["paths"] is None else [torch.tensor(p, dtype=torch.float32) for p in d["paths"]],
                   actions=[torch.tensor(a, dtype=torch.float32).reshape(len(a), -1) for a in d["actions"]],
                   call_times=d["call_times"], n_exec=d["n_exec"], dt=d["dt"], metrics=d.get("metrics", {}),
                   info=d.get("info", {}), num_calls=d.get("num_calls", []))

    @classmethod
    def from_json(cls, path: str) -> "EvalResult":
        """Read :meth:`to_json`'s file; a ``ValueError`` naming ``path`` when it is not one this version reads."""
        try:
            with open(path) as f:
                return cls.from_dict(json.load(f))
        except (ValueError, KeyError) as e:
            raise ValueError(f"{path}: not an evaluation result this version reads ({e})") from e


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False

