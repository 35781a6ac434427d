"""Evaluation harness: deterministic TorchRL rollouts of a chunk policy, success, paths and in-loop timings.

One call to :func:`evaluate` runs ``episodes`` episodes of a task on fixed, per-episode seeds
(``tasks.eval_seeds``, disjoint from the demo seeds; ``docs/protocol.md`` §Seeds, §Success and stopping) and
returns an :class:`EvalResult` holding, per episode: the seed, any-step success, the episode length, the
first-success step, the recorded end-effector path ``ee_pos`` (T+1, 3) (reset position, then one sample
after every control step), the executed actions (T, D) and the smoothness metrics of
:mod:`torchrl_frmd.metrics` computed on that same path (``docs/protocol.md`` §Reporting: smoothness and latency
come from the same rollouts). The wall time of every policy call made inside the rollout loop is logged too, as the
cross-check of the isolated latency protocol in :mod:`torchrl_frmd.bench` (``docs/protocol.md`` §In-loop
cross-check).

Execution (``n_exec`` actions per policy call; the policy writes a chunk of H actions)::

    env step      0   1  ...  n_exec-1 | n_exec ... 2*n_exec-1 | ...
    policy call   *                    | *                     | ...    (* = ChunkPolicy forward)
    action        chunk[0] ... chunk[n_exec-1] | new chunk[0] ...

It is TorchRL's :class:`~torchrl.modules.MultiStepActorWrapper` with ``replan_interval=n_exec`` over a
batched env (``SerialEnv``/``ParallelEnv``, one worker per episode of a group of ``num_envs``), under
``set_exploration_type(DETERMINISTIC)`` and ``torch.no_grad()``; every episode stops at its first success
(any-step success, as MetaWorld and ManiSkill's ``success_once`` define it). Success rates come with a
Wilson 95 % interval (:func:`wilson_interval`) because 10-20 episodes give wide binomial errors.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_frmd import keys as K, metrics as M
from torchrl_frmd.checkpoint import CheckpointError, atomic_write_text, load_checkpoint
from torchrl_frmd.envs import batched_env, make_env
from torchrl_frmd.files import check_writable, marker
from torchrl_frmd.interrupt import children_ignore_sigint, signal_point
from torchrl_frmd.registry import stage_for_kind
from torchrl_frmd.tasks import eval_seeds, get_task, validation_seeds

__all__ = ["EvalResult", "evaluate", "wilson_interval", "load_policy", "cli"]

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
        atomic_write_text(path, json.dumps(self.to_dict()))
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


# ---------------------------------------------------------------------------------------------------
# rollout pieces
# ---------------------------------------------------------------------------------------------------
class _TimedPolicy(TensorDictModuleBase):
    """Delegates to ``policy`` and appends the wall time of every call to ``self.times`` (seconds)."""

    def __init__(self, policy: TensorDictModuleBase):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.times: list[float] = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t0 = time.perf_counter()
        out = self.policy(tensordict)
        self.times.append(time.perf_counter() - t0)
        signal_point("policy-call")  # the test hook of torchrl_frmd.interrupt: mid-rollout
        return out


def _check_dims(policy, env: EnvBase) -> None:
    """Raise a clear error when the policy was trained on other observation/action sizes than ``env``'s."""
    norm = getattr(policy, "normalizer", None)
    if norm is None:
        return
    act_dim = env.action_spec.shape[-1]
    if norm.action_dim != act_dim:
        raise ValueError(f"policy outputs {norm.action_dim}-D actions but the env takes {act_dim}-D actions: "
                         "the checkpoint was trained on another task or control mode")
    if getattr(policy, "use_state", True):
        spec = env.observation_spec.get(K.OBSERVATION, None)
        if spec is not None and spec.shape[-1] != norm.obs_dim:
            raise ValueError(f"policy was trained on {norm.obs_dim}-D observations but the env emits "
                             f"{spec.shape[-1]}-D ones: the checkpoint was trained on another task")


def _seed_plan(seeds: list[int], num_envs: int) -> list[tuple[list[int], int, list[int]]]:
    """Runs of (worker start seeds, seed stride, per-worker episode quota) covering ``seeds``.

    Consecutive seeds (the protocol's 100000, 100001, ...) run on one persistent batched env whose worker i
    plays seeds ``s0 + i, s0 + i + n, ...``; any other list runs one single-worker env per seed.
    """
    s0 = seeds[0]
    if seeds == list(range(s0, s0 + len(seeds))):
        n = min(num_envs, len(seeds))
        return [([s0 + i for i in range(n)], n, [len(range(i, len(seeds), n)) for i in range(n)])]
    return [([s], 1, [1]) for s in seeds]


def _make_batched(factory: Callable[..., EnvBase], starts: list[int], stride: int, parallel: bool) -> EnvBase:
    fns = [partial(factory, seed=int(s), seed_stride=int(stride)) for s in starts]
    parallel = parallel and len(fns) > 1
    env = batched_env(fns, parallel=parallel)
    if parallel:
        with children_ignore_sigint():  # a terminal's Ctrl-C reaches only this process (torchrl_frmd.interrupt)
            env.start()
    return env


def _run_episodes(env: EnvBase, actor, quotas: list[int], starts: list[int], stride: int, max_steps: int,
                  exploration_type, bar=None, chunk_steps: int = 48) -> list[dict]:
    """Roll ``env`` (batch [n]) until worker i has finished ``quotas[i]`` episodes; return their records.

    Uses repeated ``env.rollout(..., auto_reset=False, tensordict=td)`` calls (auto partial resets inside),
    continuing from ``env.maybe_reset(env.step_mdp(last))`` so the chunk cache of ``MultiStepActorWrapper``
    survives across calls.
    """
    n = len(quotas)
    quotas_t = torch.tensor(quotas)
    done_count = torch.zeros(n, dtype=torch.long)
    rolls = []
    with torch.no_grad(), set_exploration_type(exploration_type):
        td = env.reset()
        # short rollouts (wasting at most ``chunk_steps`` steps after the last episode); the bound is loose
        # because every episode ends by its env limit
        for _ in range((int(quotas_t.max()) + 2) * (max_steps // chunk_steps + 2)):
            roll = env.rollout(chunk_steps, actor, auto_reset=False, tensordict=td, break_when_any_done=False)
            rolls.append(roll)
            new = roll.get(("next", "done")).reshape(n, -1).sum(-1)
            if bar is not None:
                finished = torch.minimum(done_count + new, quotas_t).sum() - torch.minimum(done_count, quotas_t).sum()
                bar.update(int(finished))
            done_count += new
            if bool((done_count >= quotas_t).all()):
                break
            td = env.maybe_reset(env.step_mdp(roll[:, -1]))
    roll = torch.cat(rolls, dim=1) if len(rolls) > 1 else rolls[0]  # (n, T)
    return _split_episodes(roll, quotas, starts, stride)


def _split_episodes(roll: TensorDictBase, quotas: list[int], starts: list[int], stride: int) -> list[dict]:
    """Cut a (n, T) auto-reset rollout into each worker's first ``quotas[i]`` episodes."""
    n, T = roll.shape[:2]
    done = roll.get(("next", "done")).reshape(n, T)
    succ = roll.get(("next", K.SUCCESS), None)
    succ = succ.reshape(n, T).bool() if succ is not None else torch.zeros_like(done)
    keys = set(roll.keys(True))
    has_ee = K.EE_POS in keys and ("next", K.EE_POS) in keys
    ep_seed = roll.get("episode_seed").reshape(n, T) if "episode_seed" in keys else None
    ee, ee_next = (roll.get(K.EE_POS), roll.get(("next", K.EE_POS))) if has_ee else (None, None)
    action = roll.get(K.ACTION)
    counter = roll.get("counter").reshape(n, T) if "counter" in keys else None  # MultiStepActorWrapper, 1 = new chunk
    out = []
    for i in range(n):
        ends = done[i].nonzero().flatten().tolist()
        begin = 0
        for k, end in enumerate(ends[: quotas[i]]):
            L = end - begin + 1
            s = succ[i, begin:end + 1].nonzero()
            first = int(s[0]) if s.numel() else -1
            path = None
            if has_ee:
                path = torch.cat([ee[i, begin:begin + 1].reshape(1, 3),
                                  ee_next[i, begin:end + 1].reshape(L, 3)]).float()
            seed = int(ep_seed[i, begin]) if ep_seed is not None else starts[i] + k * stride
            calls = int((counter[i, begin:end + 1] == 1).sum()) if counter is not None else -1
            out.append(dict(seed=seed, success=first >= 0, length=L, first_success=first, path=path,
                            action=action[i, begin:end + 1].reshape(L, -1).float(), num_calls=calls))
            begin = end + 1
    return out


def _episode_metrics(path: torch.Tensor | None, dt: float) -> dict:
    names = ("nonsmooth_robust", "nonsmooth_literal", "ldlj", "path_length_m", "nonsmooth_robust_per_m")
    if path is None or path.shape[0] < 3:
        return dict.fromkeys(names)
    p = path.double()
    length = float(M.path_length(p))
    n_rob = int(M.nonsmooth_count_robust(p))
    out = {"nonsmooth_robust": n_rob, "nonsmooth_literal": int(M.nonsmooth_count_literal(p)),
           "path_length_m": length, "nonsmooth_robust_per_m": n_rob / length if length > 0 else None}
    ld = float(M.ldlj(p, dt)) if p.shape[0] >= 5 else float("nan")
    out["ldlj"] = None if not math.isfinite(ld) else ld
    return out


# ---------------------------------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------------------------------
def evaluate(policy: TensorDictModuleBase, task: str, episodes: int = 20, seeds: Sequence[int] | None = None, *,
             obs: str = "state", max_steps: int | None = None, num_envs: int = 1, n_exec: int = 12,
             progress: bool = True, record: bool = True,
             exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
             env_factory: Callable[..., EnvBase] | None = None, dt: float | None = None,
             parallel: bool | None = None, compute_metrics: bool = True, control_upsample: int = 1) -> EvalResult:
    """Roll ``policy`` out for ``episodes`` seeded episodes of ``task`` and record everything.

    Args:
        policy: a :class:`~torchrl_frmd.policy.ChunkPolicy` (or any TensorDict module writing
            ``"action_chunk"`` (B, H, D) in env scale from the env keys).
        task: task id for :func:`torchrl_frmd.envs.make_env` (e.g. ``"metaworld/drawer-open-v3"``).
        episodes: number of episodes (>= 1). Ignored when ``seeds`` is given.
        seeds: explicit episode seeds; defaults to ``tasks.eval_seeds(episodes)`` (100000, 100001, ...).

    Keyword Args:
        obs: observation mode passed to ``make_env``.
        max_steps: episode limit; defaults to the task's evaluation limit.
        num_envs: env workers stepping side by side (the policy then sees batches of up to ``num_envs``).
            More than one uses a ``ParallelEnv`` unless ``parallel=False`` (then an in-process ``SerialEnv``).
        n_exec: actions executed per policy call (``MultiStepActorWrapper(replan_interval=n_exec)``).
        progress: show a tqdm bar. ``record``: keep paths/actions (metrics are computed either way).
        exploration_type: TorchRL interaction type of the rollout (the fixed initial latent under DETERMINISTIC).
        env_factory: ``(seed=..., seed_stride=...) -> unbatched EnvBase`` replacing ``make_env``; the k-th
            reset of the env must play episode ``seed + k * seed_stride`` (tests, custom envs).
        dt: control period for the LDLJ; defaults to the task's.
        compute_metrics: compute the smoothness metrics of every episode path.
        control_upsample: k; run the env's controller k times faster than the task's rate
            (``make_env(..., control_upsample=k)``) for a policy with ``upsample == k``: the episode limit and
            ``dt`` then default to k times the task's limit and its period / k (``n_exec`` counts fine steps).

    Returns:
        :class:`EvalResult` (episodes in the order of ``seeds`` per worker; see ``EvalResult.seeds``).

    Raises:
        ValueError: zero episodes, ``n_exec`` longer than the policy's chunk, or a policy whose
            observation/action sizes differ from the task's.
    """
    from torchrl.modules import MultiStepActorWrapper

    if seeds is None:
        if int(episodes) < 1:
            raise ValueError(f"evaluate needs at least one episode, got episodes={episodes}")
        seeds = eval_seeds(int(episodes))
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one episode, got an empty seed list")
    if len(set(seeds)) != len(seeds):
        raise ValueError("evaluation seeds must be distinct")
    if int(n_exec) < 1:
        raise ValueError(f"n_exec must be >= 1, got {n_exec}")
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    spec = None
    if env_factory is None or max_steps is None or dt is None:
        try:
            spec = get_task(task)
        except ValueError:
            if env_factory is None:
                raise
    k = int(control_upsample)
    if k != int(getattr(policy, "upsample", 1)):
        raise ValueError(f"control_upsample={k} but the policy emits its chunk at upsample="
                         f"{getattr(policy, 'upsample', 1)}: call policy.set_upsample({k}) first")
    max_steps = int(max_steps if max_steps is not None else (k * spec.max_steps if spec is not None else 500))
    dt = float(dt if dt is not None else (spec.dt / k if spec is not None else 1.0))
    if env_factory is None:
        frames = getattr(policy, "obs_frames", None)  # the env stacks the history the policy was trained on
        env_factory = partial(make_env, task, obs=obs, max_steps=max_steps, terminate_on_success=True,
                              control_upsample=k, **({"frame_stack": int(frames)} if frames else {}))
    parallel = num_envs > 1 if parallel is None else parallel

    timed = _TimedPolicy(policy)
    actor = MultiStepActorWrapper(timed, replan_interval=int(n_exec))
    if hasattr(policy, "eval"):
        policy.eval()

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(seeds), desc=f"eval {task}", unit="ep", leave=False)
    records: list[dict] = []
    t_start = time.perf_counter()
    threads = torch.get_num_threads()  # closing a TorchRL batched env resets torch's thread count: restore it
    try:
        for starts, stride, quotas in _seed_plan(seeds, int(num_envs)):
            env = _make_batched(env_factory, starts, stride, parallel)
            try:
                if not records:
                    _check_dims(policy, env)
                records += _run_episodes(env, actor, quotas, starts, stride, max_steps, exploration_type, bar)
            finally:
                try:
                    env.close()
                except RuntimeError:  # a worker that failed to start is already closed
                    pass
            if bar is not None:
                bar.set_postfix(sr=f"{sum(r['success'] for r in records)}/{len(records)}")
    finally:
        if bar is not None:
            bar.close()
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    wall = time.perf_counter() - t_start
    order = {s: i for i, s in enumerate(seeds)}
    records.sort(key=lambda r: order.get(r["seed"], len(order)))

    metrics: dict = {}
    if compute_metrics and records:
        per = [_episode_metrics(r["path"], dt) for r in records]
        metrics = {k: [p[k] for p in per] for k in per[0]}
    has_paths = all(r["path"] is not None for r in records)
    info = {"policy": type(policy).__name__, "wall_s": wall, "num_envs": int(num_envs),
            "exploration_type": str(exploration_type), "max_steps": max_steps}
    nfe = getattr(policy, "nfe", None)
    if isinstance(nfe, int):
        info["nfe"] = nfe
    return EvalResult(task=task, seeds=[r["seed"] for r in records], success=[r["success"] for r in records],
                      lengths=[r["length"] for r in records], first_success=[r["first_success"] for r in records],
                      paths=[r["path"] for r in records] if (record and has_paths) else None,
                      actions=[r["action"] for r in records] if record else [],
                      call_times=list(timed.times), n_exec=int(n_exec), dt=dt, metrics=metrics, info=info,
                      num_calls=[r["num_calls"] for r in records])

# ---------------------------------------------------------------------------------------------------
# checkpoints and CLI
# ---------------------------------------------------------------------------------------------------
def load_policy(path: str, *, kind: str | None = None, num_steps: int | None = None, **overrides):
    """Build the policy stored in checkpoint ``path``; returns ``(policy, checkpoint payload)``.

    The checkpoint's ``kind`` names the stage that wrote it (:func:`torchrl_frmd.registry.stage_for_kind`:
    ``"teacher"``, ``"student"``, ``"dp"``, or a registered plugin's), and that stage names the policy class.
    ``kind`` checks the kind (clear error on mismatch); ``num_steps`` (and ``overrides``) replace the policy's
    sampling options (``None`` keeps the run's).
    """
    ckpt = load_checkpoint(path, kind)
    try:
        stage = stage_for_kind(ckpt["kind"])
    except ValueError as e:
        raise ValueError(f"checkpoint {path} has unknown kind {ckpt['kind']!r}: {e}") from e
    return stage.load_policy(ckpt, num_steps=num_steps, **overrides), ckpt


def _ckpt_task(ckpt) -> str | None:
    meta = ckpt.get("metadata") if isinstance(ckpt, dict) else None
    if isinstance(meta, dict):
        return meta.get("task")
    return None


def cli(argv: list[str] | None = None) -> int:
    """``frmd evaluate CHECKPOINT [--task T] [--episodes 20] [--out results.json]``."""
    p = argparse.ArgumentParser(prog="frmd evaluate", description=cli.__doc__)
    p.add_argument("checkpoint", help="a .pt checkpoint or a run directory (of any registered stage: teacher, ...)")
    p.add_argument("--kind", default=None, help="expected checkpoint kind, e.g. teacher, student, dp (else an error)")
    p.add_argument("--task", default=None, help="task (default: the task the checkpoint was trained on)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (seeds 100000, 100001, ...)")
    p.add_argument("--split", choices=["test", "validation"], default="test",
                   help="episode seeds: test (100000+, for reported numbers) or validation (200000+, the seeds "
                        "that select best.pt and hyper-parameters)")
    p.add_argument("--exploration", choices=["deterministic", "random"], default="deterministic",
                   help="TorchRL exploration type: deterministic (the fixed initial latent) or random (sampled noise)")
    p.add_argument("--num-steps", type=int, default=None,
                   help="sampler steps (teacher, dp; the student's multistep consistency steps); default: the run's")
    p.add_argument("--n-exec", type=int, default=12, help="actions executed per policy call (at the training rate)")
    p.add_argument("--upsample", type=int, default=1,
                   help="run the controller K times faster and the ProDMP chunk at dt/K (ManiSkill absolute "
                        "controllers; docs/design.md, Control-rate upsampling)")
    p.add_argument("--num-envs", type=int, default=1, help="episodes in parallel (ParallelEnv workers)")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=None, help="write the full results as JSON here")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        if a.out:  # before the evaluation: never a user's file, a checkpoint or a directory (results not lost)
            check_writable(a.out, "evaluation", hint="give a new file name for --out")
        policy, ckpt = load_policy(a.checkpoint, kind=a.kind, num_steps=a.num_steps)
        if a.upsample != 1 and hasattr(policy, "set_upsample"):
            policy.set_upsample(a.upsample)  # a policy without it is refused by evaluate, naming the reason
        task = a.task or _ckpt_task(ckpt)
        if task is None:
            p.error("the checkpoint does not name its task: pass --task")
        trained_on = _ckpt_task(ckpt)
        if trained_on is not None and trained_on != task:
            print(f"frmd evaluate: warning: the checkpoint was trained on {trained_on}, evaluating on {task}",
                  file=sys.stderr)
        seeds = (validation_seeds if a.split == "validation" else eval_seeds)(a.episodes)
        exploration = ExplorationType.RANDOM if a.exploration == "random" else ExplorationType.DETERMINISTIC
        res = evaluate(policy, task, a.episodes, seeds=seeds, max_steps=a.max_steps, num_envs=a.num_envs,
                       n_exec=a.n_exec * a.upsample, exploration_type=exploration, progress=not a.no_progress,
                       control_upsample=a.upsample)
    except (CheckpointError, ValueError, FileExistsError) as e:
        print(f"frmd evaluate: error: {e}", file=sys.stderr)
        return 1
    s = res.summary()
    lo, hi = s["ci95"]
    print(f"{task}: success {s['successes']}/{s['episodes']} = {s['success_rate']:.2f} "
          f"(Wilson 95% [{lo:.2f}, {hi:.2f}]), mean length {s['mean_length']:.1f}, "
          f"policy call p50 {s['call_ms']['p50']:.2f} ms")
    m = s["metrics"]
    if "nonsmooth_robust/all" in m:
        print(f"  non-smooth (robust, 5 mm / cm^-1) {m['nonsmooth_robust/all']:.1f}, "
              f"literal (m^-1) {m['nonsmooth_literal/all']:.1f}, LDLJ {m['ldlj/all']:.2f}")
    if a.out:
        res.to_json(a.out)
        print(f"wrote {a.out}")
    return 0
