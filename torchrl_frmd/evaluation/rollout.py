"""The rollout harness: deterministic TorchRL rollouts of a chunk policy, success, paths and in-loop timings.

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
Wilson 95 % interval (:func:`~torchrl_frmd.evaluation.results.wilson_interval`) because 10-20 episodes give wide
binomial errors.

The engine's in-training evaluation callback, :func:`rollout_evaluator`, lives here too: it rolls a model out
through :func:`evaluate` on the validation seeds.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from functools import partial
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_frmd import keys as K, metrics as M
from torchrl_frmd.encoders import ImageEncoder
from torchrl_frmd.keys import parse_obs_mode
from torchrl_frmd.envs import batched_env, make_env
from torchrl_frmd.evaluation.results import EvalResult
from torchrl_frmd.interrupt import children_ignore_sigint, signal_point
from torchrl_frmd.tasks import eval_seeds, get_task, validation_seeds

__all__ = ["evaluate", "rollout_evaluator", "policy_env_kwargs", "chunk_length", "default_n_exec"]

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
    if getattr(policy, "use_pixels", False):
        spec = env.observation_spec.get(K.PIXELS, None)
        if spec is None:
            raise ValueError("the policy reads pixels but the env emits none: build it with an observation mode "
                             "that has pixels (make_env(..., obs='proprio+pixels'))")
        shape = network_image_shape(policy)
        if shape is not None and tuple(spec.shape[-3:]) != shape:
            raise ValueError(f"the policy was trained on {shape[-2]}x{shape[-1]} images but the env renders "
                             f"{spec.shape[-2]}x{spec.shape[-1]} ones")
    if getattr(policy, "use_state", True):
        spec = env.observation_spec.get(K.OBSERVATION, None)
        if spec is not None and spec.shape[-1] != norm.obs_dim:
            raise ValueError(f"policy was trained on {norm.obs_dim}-D observations but the env emits "
                             f"{spec.shape[-1]}-D ones: the checkpoint was trained on another task")


def _task_id(task: str) -> str:
    """The registered id of ``task`` (an alias or slug resolved), or ``task`` itself when it is not registered."""
    try:
        return get_task(task).task_id
    except ValueError:
        return task


def policy_env_kwargs(policy, obs: str | None = None, image_size: int | None = None,
                      camera: str | None = None) -> dict:
    """The ``make_env`` arguments for ``policy``: its ``env_kwargs`` (observations and controller,
    :func:`~torchrl_frmd.keys.env_setup`) with the given observation values on top.

    Raises ``ValueError`` when a given value differs from the one the policy was trained on (its
    ``env_kwargs``: a checkpoint's training data), naming both.

    Examples:
        >>> class P:
        ...     env_kwargs = {"obs": "proprio+pixels", "image_size": 64, "camera": "corner2"}
        >>> policy_env_kwargs(P())
        {'obs': 'proprio+pixels', 'image_size': 64, 'camera': 'corner2'}
        >>> try:
        ...     policy_env_kwargs(P(), camera="topview")
        ... except ValueError as e:
        ...     str(e).startswith("the policy was trained on camera 'corner2', not 'topview'")
        True
    """
    trained = dict(getattr(policy, "env_kwargs", None) or {})
    asked = {"obs": obs, "image_size": image_size, "camera": camera}
    for name, value in asked.items():
        if value is not None and name in trained and trained[name] != value:
            raise ValueError(f"the policy was trained on {name.replace('_', ' ')} {trained[name]!r}, not {value!r}: a "
                             "pixel policy sees only the camera and image size of its training data (collect demos "
                             "with that camera and size to train one for it)")
    if "obs" not in trained:  # a policy built in code: what it reads, at its network's image size
        pixels, state = getattr(policy, "use_pixels", False), getattr(policy, "use_state", True)
        trained["obs"] = ("state+pixels" if state else "pixels") if pixels else "state"
        shape = network_image_shape(policy)
        if shape is not None:
            trained["image_size"] = int(shape[-1])
    if (image_size is not None or camera is not None) and not parse_obs_mode(obs or trained["obs"])[1]:
        raise ValueError(f"a camera or image size was given, but the policy reads no images (observations "
                         f"{trained['obs']!r})")
    return {**trained, **{k: v for k, v in asked.items() if v is not None}}


def network_image_shape(policy) -> tuple[int, ...] | None:
    """``(3, h, w)`` of the images the policy's network was built for (its first image encoder), or ``None``."""
    modules = policy.modules() if isinstance(policy, nn.Module) else ()
    return next((tuple(m.image_shape) for m in modules if isinstance(m, ImageEncoder)), None)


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
             obs: str | None = None, image_size: int | None = None, camera: str | None = None,
             max_steps: int | None = None, num_envs: int = 1, n_exec: int | None = None,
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
        obs, image_size, camera: the observations of the env (``make_env`` arguments). Default: the policy's
            ``env_kwargs`` (a loaded checkpoint's training data; else ``"state"``, or pixels for a pixel policy).
            A value that differs from the policy's is refused: a pixel policy sees only the camera and image size
            it was trained on.
        max_steps: episode limit; defaults to the task's evaluation limit.
        num_envs: env workers stepping side by side (the policy then sees batches of up to ``num_envs``).
            More than one uses a ``ParallelEnv`` unless ``parallel=False`` (then an in-process ``SerialEnv``).
        n_exec: actions executed per policy call (``MultiStepActorWrapper(replan_interval=n_exec)``); default
            the whole chunk, ``policy.upsample * policy.horizon`` (12 for the built-in presets), as a policy
            trained on H-step windows is meant to be run; :data:`DEFAULT_N_EXEC` (12) for a policy without a
            ``horizon`` attribute. It may not exceed the chunk.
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
        ValueError: zero episodes, ``max_steps`` < 1, ``n_exec`` longer than the policy's chunk, a policy whose
            observation/action sizes differ from the task's, or an observation mode, camera or image size other
            than the policy was trained on.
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
    k = int(control_upsample)
    if k != int(getattr(policy, "upsample", 1)):
        raise ValueError(f"control_upsample={k} but the policy emits its chunk at upsample="
                         f"{getattr(policy, 'upsample', 1)}: call policy.set_upsample({k}) first")
    chunk = chunk_length(policy)
    if n_exec is None:
        n_exec = default_n_exec(policy)
    if int(n_exec) < 1:
        raise ValueError(f"n_exec must be >= 1, got {n_exec}")
    if chunk is not None and int(n_exec) > chunk:
        raise ValueError(f"n_exec={n_exec} exceeds the policy's chunk of {chunk} actions (upsample "
                         f"{getattr(policy, 'upsample', 1)} x horizon {policy.horizon}): the wrapper would replay "
                         f"stale actions; execute at most {chunk}")
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    trained_on = getattr(policy, "task", None)
    if trained_on is not None and _task_id(trained_on) != _task_id(task):  # legal (transfer), rarely meant
        warnings.warn(f"the policy was trained on {trained_on} demos and is evaluated on {task}", stacklevel=2)
    if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"max_steps (the episode limit) must be an integer >= 1, got {max_steps!r}")
    spec = None
    if env_factory is None or max_steps is None or dt is None:
        try:
            spec = get_task(task)
        except ValueError:
            if env_factory is None:
                raise
    max_steps = int(max_steps if max_steps is not None else (k * spec.max_steps if spec is not None else 500))
    dt = float(dt if dt is not None else (spec.dt / k if spec is not None else 1.0))
    if env_factory is None:
        frames = getattr(policy, "obs_frames", None)  # the env stacks the history the policy was trained on
        env_factory = partial(make_env, task, max_steps=max_steps, terminate_on_success=True,
                              control_upsample=k, **policy_env_kwargs(policy, obs, image_size, camera),
                              **({"frame_stack": int(frames)} if frames else {}))
    else:
        policy_env_kwargs(policy, obs, image_size, camera)  # a refused camera or size fails before any rollout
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


#: actions per call for a policy that states no ``horizon`` (TorchRL's wrapper refuses a shorter chunk when it runs)
DEFAULT_N_EXEC = 12


def chunk_length(policy) -> int | None:
    """Actions per emitted chunk (upsample x horizon) of a policy that says, else ``None``."""
    horizon = getattr(policy, "horizon", None)
    return None if horizon is None else int(getattr(policy, "upsample", 1)) * int(horizon)


def default_n_exec(policy) -> int:
    """Actions executed per call unless told otherwise: the whole chunk (:func:`chunk_length`), or
    :data:`DEFAULT_N_EXEC` for a policy that states no horizon. :func:`evaluate` runs it and the latency
    benchmarks (:mod:`torchrl_frmd.bench`) divide by it for the per-step numbers."""
    chunk = chunk_length(policy)
    return DEFAULT_N_EXEC if chunk is None else chunk


def rollout_evaluator(policy_factory: Callable[[nn.Module], nn.Module], task: str, *, episodes: int,
                      frame_stack: int = 3, env_kwargs: dict | None = None, max_steps: int | None = None,
                      seeds: Sequence[int] | None = None, **eval_kwargs) -> Callable[[nn.Module, int], dict]:
    """An ``evaluate(model, step)`` callback of the engine: build the policy around ``model`` and roll it out.

    The rollouts go through :func:`evaluate`. Episodes use the task's validation seeds
    (:func:`torchrl_frmd.tasks.validation_seeds`, disjoint from the demo and the final evaluation seeds, since
    these rollouts pick ``best.pt``) unless ``seeds`` is given, so every evaluation of a run sees the same
    episodes. The env is :func:`~torchrl_frmd.envs.make_env` with ``frame_stack`` and ``env_kwargs``, the
    dataset's :attr:`~torchrl_frmd.data.info.DatasetInfo.env_kwargs` (observation mode, image size, camera,
    controller), so that it produces the windows the model was trained on; ``eval_kwargs`` go to :func:`evaluate`.
    """
    env_kw = {"obs": "state", **(env_kwargs or {}), "frame_stack": frame_stack, "max_steps": max_steps,
              "terminate_on_success": True}
    ep_seeds = list(seeds) if seeds is not None else list(validation_seeds(episodes))

    def evaluate_model(model: nn.Module, step: int) -> dict:
        res = evaluate(policy_factory(model), task, len(ep_seeds), seeds=ep_seeds, obs=env_kw["obs"],
                       max_steps=max_steps, progress=False, record=False,
                       env_factory=functools.partial(make_env, task, **env_kw), **eval_kwargs)
        out = {"success_rate": float(res.success_rate)}
        if res.lengths:
            out["episode_length"] = float(sum(res.lengths) / len(res.lengths))
        return out

    return evaluate_model
