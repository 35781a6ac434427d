"""Expert demonstration collection: ``frmd collect --task T --num-demos 100 --out DIR``.

Experts (``docs/protocol.md`` §MetaWorld, §ManiSkill):

* MetaWorld: ``metaworld.policies.ENV_POLICY_MAP[name]()`` reading the raw float64 observation, actions
  clipped to [-1, 1]; recorded until the first success (plus ``extra_steps``).
* ManiSkill: the motion-planning solutions ``mani_skill.examples.motionplanning.panda.run.MP_SOLUTIONS``
  in ``pd_joint_pos`` on the CPU backend. The planner does not get a raw gym env: it drives the TorchRL env of
  :func:`make_env` through a gym-like adapter (``envs.maniskill._PlannerDriver``), so every commanded action
  goes through the same base env and transforms a policy uses online, and the stored observations are the
  ones that run produced (no replay step, hence no replay drift). The flat sim state before each action is
  stored as ``"env_state"`` for exact state replay or re-rendering later.

Every episode runs through :func:`torchrl_frmd.envs.make_env`'s base env and transforms, so the stored
per-step observation ``o_t`` is exactly the last frame of the online ``"observation"`` (m, S) at step t, and
windows built from the stored episodes equal online inputs (``tests/test_data.py`` checks it).

Seeds: candidate episode seeds are ``seed_base, seed_base+1, ...`` (all below ``tasks.EVAL_SEED_BASE``); only
successful episodes are kept; with several workers the kept set is still the first ``num_demos`` successful
seeds in seed order for deterministic experts (MetaWorld). ManiSkill's planner carries RNG state across
episodes in one process, so its results can depend on the worker split; the seeds used are recorded.

On-disk format and what may be replaced: :mod:`torchrl_frmd.data.store`.

Ctrl-C or SIGTERM: the current episode is finished (a second signal, or any with several workers, abandons the
episodes in progress), then the demos so far are written as a valid dataset with ``"interrupted": true`` when
``keep_on_interrupt`` is set (``frmd collect`` does); :class:`CollectionInterrupted` says whether anything was.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import datetime
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from torchrl_frmd.envs import make_env
from torchrl_frmd.data.store import (check_out_dir, episodes_to_tensordict, package_versions, remove_dataset_orphans,
                                     write_dataset)
from torchrl_frmd.envs.common import stack_steps, step_record
from torchrl_frmd.interrupt import children_ignore_sigint, exit_code, signal_point, sigint_guard
from torchrl_frmd.keys import OBS_MODES
from torchrl_frmd.tasks import DEFAULT_CAMERA, DEMO_SEED_BASE, EVAL_SEED_BASE, TaskSpec, get_task

__all__ = ["collect_demos", "cli", "run_expert_episode", "metaworld_expert", "expert_action", "CollectionShortfall",
           "CollectionInterrupted"]

class CollectionInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`collect_demos`; ``path`` is the dataset written from the demos so far, or ``None``.

    Attributes:
        path: the dataset directory written (``metadata["interrupted"] = True``), or ``None`` when nothing was.
        kept: successful demos collected before the interruption. attempts: episodes tried.
    """

    def __init__(self, message: str, path: Path | None, kept: int, attempts: int):
        super().__init__(message)
        self.path, self.kept, self.attempts = path, kept, attempts

    def __str__(self) -> str:
        return str(self.args[0])


class CollectionShortfall(RuntimeWarning):
    """Fewer successful demos than requested within ``max_attempts``."""


# -------------------------------------------------------------------------------------------------- experts
_WORKER_CACHE: dict = {}  # this process's expert env, reused across episodes (one key at a time)


def _close_worker_envs() -> None:
    """Close this process's cached expert env (its simulator and renderer)."""
    while _WORKER_CACHE:
        _WORKER_CACHE.popitem()[1].close(raise_if_closed=False)


def _worker_env(task: TaskSpec, obs: str, max_steps: int, image_size: int, camera: str | None):
    key = (task.task_id, task.control_mode, obs, max_steps, image_size, camera)
    if key not in _WORKER_CACHE:
        _close_worker_envs()
        _WORKER_CACHE[key] = make_env(task, obs=obs, max_steps=max_steps, image_size=image_size, camera=camera,
                                      terminate_on_success=False, frame_stack=1)
    return _WORKER_CACHE[key]


atexit.register(_close_worker_envs)  # the simulator and its renderer close before interpreter exit


def run_expert_episode(task: TaskSpec, seed: int, *, obs: str = "state", max_steps: int | None = None,
                       extra_steps: int = 0, image_size: int = 84, camera: str | None = None) -> dict | None:
    """One expert episode at episode seed ``seed``; returns per-step numpy arrays, or ``None`` on failure."""
    max_steps = int(max_steps or task.max_steps)
    env = _worker_env(task, obs, max_steps, image_size, camera)
    if task.simulator == "metaworld":
        return _metaworld_episode(env, task, seed, max_steps, extra_steps)
    if task.simulator == "maniskill":
        from torchrl_frmd.envs.maniskill import run_motion_planner  # lazy: the ManiSkill adapter (simulator extra)

        return run_motion_planner(env, task, seed, max_steps, extra_steps)
    raise ValueError(f"no expert for simulator {task.simulator!r}")  # pragma: no cover


def metaworld_expert(task: TaskSpec):
    """MetaWorld's scripted policy of ``task`` (``metaworld.policies``), the expert behind its demos."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task.name]()


def expert_action(policy, raw_obs: np.ndarray) -> np.ndarray:
    """The scripted ``policy``'s action at the observation ``raw_obs``, clipped to [-1, 1] as the demos record it."""
    with warnings.catch_warnings():  # "Constant(s) may be too high": the action is clipped right here
        warnings.simplefilter("ignore", UserWarning)
        return np.clip(policy.get_action(raw_obs), -1.0, 1.0).astype(np.float32)


def _metaworld_episode(env, task: TaskSpec, seed: int, max_steps: int, extra_steps: int) -> dict | None:
    from torchrl.envs.utils import step_mdp

    policy = metaworld_expert(task)
    base = env.base_env
    env.set_seed(seed)
    td = env.reset()
    steps, succeeded_at = [], None
    for t in range(max_steps):
        td["action"] = torch.from_numpy(expert_action(policy, base.last_raw_obs))
        td = env.step(td)
        steps.append(step_record(td))
        if succeeded_at is None and bool(td["next", "success"]):
            succeeded_at = t
        if succeeded_at is not None and t >= succeeded_at + extra_steps:
            break
        if bool(td["next", "done"]):
            break
        td = step_mdp(td)
    if succeeded_at is None:
        return None
    return stack_steps(steps, seed)


def _episode_job(args):
    task, seed, obs, max_steps, extra_steps, image_size, camera = args
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ep = run_expert_episode(task, seed, obs=obs, max_steps=max_steps, extra_steps=extra_steps,
                            image_size=image_size, camera=camera)
    return seed, ep, time.perf_counter() - t0


# ----------------------------------------------------------------------------------------------- collection
def collect_demos(task: str | TaskSpec, num_demos: int, out_dir: str | Path, *, obs: str = "state",
                  workers: int = 1, max_attempts: int | None = None, seed_base: int = DEMO_SEED_BASE,
                  progress: bool = True, max_steps: int | None = None, extra_steps: int = 0,
                  image_size: int = 84, camera: str | None = None, control_mode: str | None = None,
                  overwrite: bool = False,
                  keep_on_interrupt: bool = False) -> Path:
    """Collect ``num_demos`` successful expert episodes of ``task`` into ``out_dir``.

    Args:
        task: task id or spec.
        num_demos: successful episodes to keep.
        out_dir: dataset directory (must not exist or be empty unless ``overwrite``).
        obs: an observation mode of :data:`~torchrl_frmd.keys.OBS_MODES` (``"proprio+pixels"``: RGB images and
            the robot's proprioception, no object or goal state). MetaWorld's scripted expert reads the full state
            whatever is recorded; for ``"pixels"`` the state is recorded too (it is tiny).
        workers: parallel processes.
        max_attempts: episode budget; default ``3 * num_demos + 20``. Stops early with a report and keeps what
            it got (``metadata["complete"] = False``) when the expert cannot reach ``num_demos``.
        seed_base: first candidate episode seed (seeds stay below ``EVAL_SEED_BASE``).
        progress: tqdm bar with success/attempt counts.
        max_steps: episode limit (default the task's).
        extra_steps: steps recorded after the first success.
        image_size: render size for pixels.
        camera: render camera for pixels (default :data:`~torchrl_frmd.tasks.DEFAULT_CAMERA` of the simulator);
            recorded in the metadata, so a policy trained on the data is evaluated from the same camera.
        control_mode: ManiSkill controller (default ``pd_joint_pos``).
        overwrite: replace ``out_dir`` when it holds a dataset this project wrote (:func:`check_out_dir`).
        keep_on_interrupt: on Ctrl-C, write the demos collected so far (``metadata["interrupted"] = True``)
            before raising :class:`CollectionInterrupted` -- unless ``out_dir`` already holds a dataset, which
            an interrupted collection never replaces.

    Returns:
        ``out_dir``.

    Raises:
        FileExistsError: ``out_dir`` cannot receive the dataset (:func:`check_out_dir`; checked before any work).
        RuntimeError: no successful episode at all (nothing written).
        CollectionInterrupted: Ctrl-C (module docstring); says whether anything was written.
    """
    spec = task if isinstance(task, TaskSpec) else get_task(task, control_mode=control_mode)
    if spec.expert is None:
        raise ValueError(f"task {spec.task_id} has no expert (ManiSkill motion planning covers: "
                         f"PickCube, StackCube, PegInsertionSide, PlugCharger, PlaceSphere, PushCube, PullCube, "
                         f"PullCubeTool, LiftPegUpright, StackPyramid, DrawTriangle, DrawSVG)")
    if spec.simulator == "maniskill" and spec.control_mode != "pd_joint_pos":
        raise ValueError(f"ManiSkill's motion planner commands pd_joint_pos; collecting in {spec.control_mode!r} is "
                         f"not supported (converting demos is lossy on insertion tasks, docs/protocol.md §ManiSkill)")
    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    for name, value, low in (("max_attempts", max_attempts, 1), ("max_steps", max_steps, 1),
                             ("extra_steps", extra_steps, 0), ("seed_base", seed_base, 0)):
        if value is not None and (isinstance(value, bool) or int(value) != value or value < low):
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if "pixels" in obs and not 16 <= int(image_size) <= 512:
        raise ValueError(f"image_size must be in [16, 512] pixels, got {image_size!r}")
    out_dir = Path(os.path.abspath(out_dir))
    check_out_dir(out_dir, overwrite)
    remove_dataset_orphans(out_dir)
    record_obs = obs
    if spec.simulator == "metaworld" and obs == "pixels":
        record_obs = "state+pixels"  # the scripted expert reads the state; keep it (it is tiny)
    max_attempts = int(3 * num_demos + 20 if max_attempts is None else max_attempts)
    max_steps = int(spec.max_steps if max_steps is None else max_steps)
    seeds = list(range(seed_base, seed_base + max_attempts))
    if seeds[-1] >= EVAL_SEED_BASE:
        raise ValueError(f"demo seeds [{seed_base}, {seed_base + max_attempts}) would reach the evaluation seeds "
                         f"(>= {EVAL_SEED_BASE})")
    jobs = [(spec, s, record_obs, max_steps, extra_steps, image_size, camera) for s in seeds]

    with sigint_guard() as guard:
        episodes, failed, attempts, interrupted, t0, ep_time = _run_episodes(jobs, spec, num_demos, workers,
                                                                             progress, guard)
        info = dict(obs=obs, record_obs=record_obs, max_steps=max_steps, image_size=image_size,
                    camera=camera or DEFAULT_CAMERA[spec.simulator],
                    extra_steps=extra_steps, seed_base=seed_base, workers=workers, wall=time.perf_counter() - t0,
                    ep_time=ep_time)
        if interrupted:
            _interrupted(spec, episodes, failed, attempts, num_demos, out_dir, overwrite, keep_on_interrupt, guard,
                         info)  # raises CollectionInterrupted
        if not episodes:
            raise RuntimeError(f"{spec.task_id}: the expert succeeded in 0 of {attempts} attempts (seeds "
                               f"{seed_base}..{seed_base + attempts - 1}); nothing written to {out_dir}")
        if len(episodes) < num_demos:
            warnings.warn(f"{spec.task_id}: only {len(episodes)}/{num_demos} successful demos in {attempts} attempts "
                          f"(max_attempts={max_attempts}); keeping them in {out_dir}", CollectionShortfall)
        data, meta = _dataset(spec, episodes, failed, attempts, num_demos, info)
        with guard.critical():  # a Ctrl-C now cannot tear the write (the collection is complete anyway)
            write_dataset(out_dir, data, meta, overwrite=overwrite)
    wall = info["wall"]
    if progress:
        print(f"{spec.task_id}: kept {len(episodes)}/{num_demos} demos, expert success {len(episodes)}/{attempts}"
              f" attempts, mean length {np.mean(meta['episode_lengths']):.1f}, {wall:.1f} s -> {out_dir}",
              file=sys.stderr)
    return out_dir


def _run_episodes(jobs: list, spec: TaskSpec, num_demos: int, workers: int, progress: bool, guard):
    """Run expert episodes until ``num_demos`` succeed, the budget ends, or a signal (after the current episode; a
    second one, or any with workers, abandons it). Returns ``(episodes, failed, attempts, interrupted, t0, ep_s)``."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_demos, desc=f"collect {spec.task_id}", unit="demo", dynamic_ncols=True)
    episodes, failed, attempts, t0, ep_time = [], [], 0, time.perf_counter(), 0.0
    pool, waiting, interrupted = None, contextlib.nullcontext(), False
    try:
        if workers == 1:
            results = map(_episode_job, jobs)
        else:  # the workers ignore SIGINT (a terminal sends it to them too): this process decides, and stops
            with children_ignore_sigint():  # at once -- the episodes in progress run elsewhere. An executor, not a
                pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))  # Pool: a worker killed by
                results, waiting = pool.map(_episode_job, jobs), guard.interruptible()  # a group SIGTERM breaks it
        with waiting:
            for seed, ep, dt_ep in results:
                attempts += 1
                ep_time += dt_ep
                if ep is None:
                    failed.append(seed)
                else:
                    episodes.append(ep)
                if bar is not None:
                    bar.set_postfix(success=f"{len(episodes)}/{attempts}", refresh=False)
                    bar.update(0 if ep is None else 1)
                signal_point("expert-episode")  # the test hook of torchrl_frmd.interrupt
                if len(episodes) >= num_demos or guard.requested:
                    interrupted = guard.requested and len(episodes) < num_demos
                    break
    except BaseException:
        if not guard.requested:
            raise
        interrupted = True  # a second signal (or the first where it raised directly): episode abandoned
    finally:
        with guard.critical():
            if pool is not None:  # abandon the episodes in progress (Pool.terminate hangs on a worker killed
                for proc in list((pool._processes or {}).values()):  # while holding its queue lock), cancel the rest
                    proc.terminate()
                pool.shutdown(cancel_futures=True)
            if bar is not None:
                bar.close()
    return episodes, failed, attempts, interrupted, t0, ep_time


def _interrupted(spec, episodes, failed, attempts, num_demos, out_dir: Path, overwrite: bool,
                 keep: bool, guard, info: dict):
    """Ctrl-C: write the demos so far (``keep`` and nothing to replace) or nothing; raise CollectionInterrupted."""
    had_dataset = out_dir.exists() and any(out_dir.iterdir())
    reason = ("no demo was complete" if not episodes else
              f"{out_dir} already holds a dataset, which an interrupted collection does not replace" if had_dataset
              else None if keep else "keep_on_interrupt=False")
    if reason is not None:
        raise CollectionInterrupted(f"{spec.task_id}: interrupted by {guard.signal_name} after {len(episodes)} demo(s) "
                                    f"in {attempts} attempt(s); nothing was written to {out_dir} ({reason})", None,
                                    len(episodes), attempts)
    data, meta = _dataset(spec, episodes, failed, attempts, num_demos, info)
    meta["interrupted"] = True
    with guard.critical():
        write_dataset(out_dir, data, meta, overwrite=overwrite)
    raise CollectionInterrupted(f"{spec.task_id}: interrupted by {guard.signal_name}; the {len(episodes)} demo(s) "
                                f"collected so far were written to {out_dir} (metadata: interrupted=true, "
                                f"complete=false; {len(episodes)}/{num_demos} demos)", out_dir, len(episodes), attempts)


def _dataset(spec: TaskSpec, episodes: list, failed: list, attempts: int, num_demos: int, info: dict):
    """The flat table and the metadata of a collection."""
    data = episodes_to_tensordict(episodes)
    shapes = {k if isinstance(k, str) else "/".join(k): list(data[k].shape[1:])
              for k in data.keys(include_nested=True, leaves_only=True)}
    lengths = [len(e["action"]) for e in episodes]
    record_obs = info["record_obs"]
    meta = {
        "task": spec.task_id, "simulator": spec.simulator, "name": spec.name, "tier": spec.tier,
        "dt": spec.dt, "max_steps": info["max_steps"], "control_mode": spec.control_mode,
        "obs_mode": info["obs"], "recorded_obs": record_obs,
        "obs_keys": [k for k in ("observation", "pixels") if k in data.keys()],
        "shapes": shapes, "obs_dim": int(data["observation"].shape[-1]) if "observation" in data.keys() else None,
        "action_dim": int(data["action"].shape[-1]),
        "image_size": info["image_size"] if "pixels" in record_obs else None,
        "camera": info["camera"] if "pixels" in record_obs else None,
        "num_episodes": len(episodes), "num_requested": num_demos, "complete": len(episodes) >= num_demos,
        "interrupted": False, "episode_lengths": lengths, "expert": spec.expert, "extra_steps": info["extra_steps"],
        "seeds": {"demo": [int(e["seed"]) for e in episodes], "failed": failed, "seed_base": info["seed_base"],
                  "attempts": attempts, "eval_seed_base": EVAL_SEED_BASE},
        "expert_success_rate": len(episodes) / attempts,
        "collection": {"workers": info["workers"], "wall_s": round(info["wall"], 3),
                       "episode_s_sum": round(info["ep_time"], 3),
                       "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "versions": package_versions(),
    }
    return data, meta


def cli(argv: list[str] | None = None) -> int:
    """``frmd collect``: see ``--help``. Exit code 0 on success, 3 when fewer demos than requested were kept,
    130 on SIGINT, 143 on SIGTERM (the demos so far are kept as a dataset marked ``interrupted``, or nothing is
    written)."""
    p = argparse.ArgumentParser(prog="frmd collect", description="Collect expert demonstrations into a dataset.")
    p.add_argument("--task", required=True, help="task id, e.g. metaworld/drawer-open-v3 or maniskill/PlugCharger-v1")
    p.add_argument("--num-demos", type=int, default=100)
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--obs", default="state", choices=OBS_MODES,
                   help="what the policy will see: state (privileged simulator state), proprio (the robot's own "
                        "sensing), either with +pixels (RGB images), or pixels")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--max-attempts", type=int, default=None, help="episode budget (default 3*num_demos+20)")
    p.add_argument("--seed-base", type=int, default=DEMO_SEED_BASE)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--extra-steps", type=int, default=0, help="steps recorded after the first success")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--camera", default=None, help="render camera (default: "
                   + ", ".join(f"{c} on {sim}" for sim, c in DEFAULT_CAMERA.items())
                   + "); recorded in the dataset's metadata")
    p.add_argument("--control-mode", default=None, help="ManiSkill controller (default pd_joint_pos)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --out when it holds a dataset written by frmd collect (nothing else is replaced)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        out = collect_demos(a.task, a.num_demos, a.out, obs=a.obs, workers=a.workers, max_attempts=a.max_attempts,
                            seed_base=a.seed_base, progress=not a.no_progress, max_steps=a.max_steps,
                            extra_steps=a.extra_steps, image_size=a.image_size, camera=a.camera,
                            control_mode=a.control_mode,
                            overwrite=a.overwrite, keep_on_interrupt=True)
    except (ValueError, ImportError, FileExistsError, RuntimeError) as err:
        print(f"frmd collect: error: {err}", file=sys.stderr)
        return 2
    except CollectionInterrupted as err:
        nxt = ("run the command again with --overwrite to replace it (training refuses a partial dataset unless "
               "given --allow-partial-data / allow_partial=True)" if err.path else "run it again")
        print(f"frmd collect: {err}; {nxt}", file=sys.stderr)
        return exit_code()
    except KeyboardInterrupt:  # before the collection started
        print(f"frmd collect: interrupted; nothing was written to {a.out}; run the same command again", file=sys.stderr)
        return exit_code()
    with open(Path(out) / "metadata.json") as f:
        meta = json.load(f)
    return 0 if meta["complete"] else 3
