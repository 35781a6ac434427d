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

On-disk format (``format_version`` :data:`FORMAT_VERSION`), written atomically (``DIR.tmp-*`` then
``os.replace``)::

    DIR/metadata.json      task, tier, seeds, control mode, obs keys/shapes, dt, versions, checksum, norm stats
    DIR/data/              TensorDict.memmap of the flat TED-style trajectory table, T = total steps:
        observation (T, S) f32 raw, action (T, D) f32 env scale, ee_pos (T, 3), pixels (T, 3, h, w) u8,
        episode (T,) i64, step (T,) i64, episode_seed (T,) i64, is_init (T, 1), env_state (T, E) (ManiSkill),
        next/{observation, ee_pos, success, done, terminated, truncated}
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
import uuid
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_frmd.envs import make_env
from torchrl_frmd.envs.common import stack_steps, step_record
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.tasks import DEMO_SEED_BASE, EVAL_SEED_BASE, TaskSpec, get_task

__all__ = ["collect_demos", "cli", "FORMAT_VERSION", "content_checksum", "file_checksums", "write_dataset",
           "run_expert_episode",
           "CollectionShortfall"]

FORMAT_VERSION = 1


class CollectionShortfall(RuntimeWarning):
    """Fewer successful demos than requested within ``max_attempts``."""


# -------------------------------------------------------------------------------------------------- experts
_WORKER_CACHE: dict = {}


def _worker_env(task: TaskSpec, obs: str, max_steps: int, image_size: int):
    key = (task.task_id, task.control_mode, obs, max_steps, image_size)
    if key not in _WORKER_CACHE:
        _WORKER_CACHE.clear()
        _WORKER_CACHE[key] = make_env(task, obs=obs, max_steps=max_steps, image_size=image_size,
                                      terminate_on_success=False, frame_stack=1)
    return _WORKER_CACHE[key]


def run_expert_episode(task: TaskSpec, seed: int, *, obs: str = "state", max_steps: int | None = None,
                       extra_steps: int = 0, image_size: int = 84) -> dict | None:
    """One expert episode at episode seed ``seed``; returns per-step numpy arrays, or ``None`` on failure."""
    max_steps = int(max_steps or task.max_steps)
    env = _worker_env(task, obs, max_steps, image_size)
    if task.simulator == "metaworld":
        return _metaworld_episode(env, task, seed, max_steps, extra_steps)
    if task.simulator == "maniskill":
        from torchrl_frmd.envs.maniskill import run_motion_planner  # lazy: the ManiSkill adapter (simulator extra)

        return run_motion_planner(env, task, seed, max_steps, extra_steps)
    raise ValueError(f"no expert for simulator {task.simulator!r}")  # pragma: no cover


def _metaworld_episode(env, task: TaskSpec, seed: int, max_steps: int, extra_steps: int) -> dict | None:
    from metaworld.policies import ENV_POLICY_MAP

    from torchrl.envs.utils import step_mdp

    policy = ENV_POLICY_MAP[task.name]()
    base = env.base_env
    env.set_seed(seed)
    td = env.reset()
    steps, succeeded_at = [], None
    for t in range(max_steps):
        with warnings.catch_warnings():  # "Constant(s) may be too high": the action is clipped right here
            warnings.simplefilter("ignore", UserWarning)
            action = np.clip(policy.get_action(base.last_raw_obs), -1.0, 1.0).astype(np.float32)
        td["action"] = torch.from_numpy(action)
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
    task, seed, obs, max_steps, extra_steps, image_size = args
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ep = run_expert_episode(task, seed, obs=obs, max_steps=max_steps, extra_steps=extra_steps,
                            image_size=image_size)
    return seed, ep, time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------- format
def episodes_to_tensordict(episodes: list[dict]) -> TensorDict:
    """Concatenate per-episode arrays into the flat TED-style table (module docstring)."""
    cols: dict = {}
    for e, ep in enumerate(episodes):
        n = len(ep["action"])
        done = np.zeros((n, 1), dtype=bool)
        done[-1] = True
        is_init = np.zeros((n, 1), dtype=bool)
        is_init[0] = True
        per = {"action": ep["action"], "ee_pos": ep["ee_pos"], "episode": np.full(n, e, dtype=np.int64),
               "step": np.arange(n, dtype=np.int64), "episode_seed": np.full(n, ep["seed"], dtype=np.int64),
               "is_init": is_init, ("next", "ee_pos"): ep["next_ee_pos"],
               ("next", "success"): ep["next_success"], ("next", "done"): done,
               ("next", "terminated"): ep["next_terminated"] | (done & ep["next_success"]),
               ("next", "truncated"): done & ~ep["next_success"]}
        for key in ("observation", "pixels"):
            if key in ep:
                per[key] = ep[key]
        if "next_observation" in ep:
            per[("next", "observation")] = ep["next_observation"]
        if "env_state" in ep:
            per["env_state"] = ep["env_state"]
        for k, v in per.items():
            cols.setdefault(k, []).append(np.asarray(v))
    flat = {k: torch.from_numpy(np.concatenate(v)) for k, v in cols.items()}
    total = flat["action"].shape[0]
    for k in ("action", "ee_pos", ("next", "ee_pos"), "observation", ("next", "observation"), "env_state"):
        if k in flat:
            flat[k] = flat[k].float()
    return TensorDict(flat, batch_size=[total])


def content_checksum(data_dir: str | Path) -> str:
    """sha256 over every file below ``data_dir`` (relative path + bytes, sorted by path)."""
    data_dir = Path(data_dir)
    h = hashlib.sha256()
    for path in sorted(p for p in data_dir.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(data_dir)).encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def file_checksums(data_dir: str | Path) -> dict[str, str]:
    """sha256 of each file below ``data_dir``, keyed by relative path (to name corrupt files)."""
    data_dir = Path(data_dir)
    out = {}
    for path in sorted(p for p in data_dir.rglob("*") if p.is_file()):
        out[str(path.relative_to(data_dir))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for pkg in ("torch", "torchrl", "tensordict", "numpy", "metaworld", "mujoco", "mani-skill", "sapien",
                "mplib", "torchrl-frmd"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def write_dataset(out_dir: str | Path, data: TensorDict, metadata: dict, *, overwrite: bool = False) -> Path:
    """Write ``data`` (memmap) + ``metadata.json`` into ``out_dir`` atomically.

    Everything goes into a sibling ``<out_dir>.tmp-<id>`` first; ``metadata.json`` (with the content checksum
    and normalisation statistics) is written last, then the directory is renamed into place. On any error the
    temp dir is removed and ``out_dir`` is untouched.
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f"{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
        data.memmap(tmp / "data")
        meta = dict(metadata)
        if "observation" in data.keys():
            obs = data["observation"]
        else:  # pixel-only: no state statistics
            obs = torch.zeros(data.shape[0], 1)
        norm = Normalizer.from_data(obs, data["action"])
        meta["normalizer"] = {k: v.tolist() for k, v in norm.state_dict().items()}
        meta["num_steps"] = int(data.shape[0])
        meta["format_version"] = FORMAT_VERSION
        meta["checksum"] = {"algorithm": "sha256", "data": content_checksum(tmp / "data"),
                            "files": file_checksums(tmp / "data")}
        with open(tmp / "metadata.json", "w") as f:
            json.dump(meta, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        if out_dir.exists():  # overwrite=True: move the old one aside, then swap
            old = out_dir.parent / f"{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _check_out_dir(out_dir: Path, overwrite: bool):
    if out_dir.exists():
        if not out_dir.is_dir():
            raise FileExistsError(f"{out_dir} exists and is not a directory")
        if any(out_dir.iterdir()) and not overwrite:
            raise FileExistsError(f"{out_dir} exists and is not empty; pass overwrite=True (--overwrite) to "
                                  f"replace it")


# ----------------------------------------------------------------------------------------------- collection
def collect_demos(task: str | TaskSpec, num_demos: int, out_dir: str | Path, *, obs: str = "state",
                  workers: int = 1, max_attempts: int | None = None, seed_base: int = DEMO_SEED_BASE,
                  progress: bool = True, max_steps: int | None = None, extra_steps: int = 0,
                  image_size: int = 84, control_mode: str | None = None, overwrite: bool = False) -> Path:
    """Collect ``num_demos`` successful expert episodes of ``task`` into ``out_dir``.

    Args:
        task: task id or spec.
        num_demos: successful episodes to keep.
        out_dir: dataset directory (must not exist or be empty unless ``overwrite``).
        obs: ``"state"``, ``"pixels"`` or ``"state+pixels"`` (state is always needed by MetaWorld's expert
            and is recorded for ``"pixels"`` too when the simulator gives it cheaply).
        workers: parallel processes.
        max_attempts: episode budget; default ``3 * num_demos + 20``. Stops early with a report and keeps what
            it got (``metadata["complete"] = False``) when the expert cannot reach ``num_demos``.
        seed_base: first candidate episode seed (seeds stay below ``EVAL_SEED_BASE``).
        progress: tqdm bar with success/attempt counts.
        max_steps: episode limit (default the task's).
        extra_steps: steps recorded after the first success.
        image_size: render size for pixels.
        control_mode: ManiSkill controller (default ``pd_joint_pos``).
        overwrite: replace a non-empty ``out_dir``.

    Returns:
        ``out_dir``.

    Raises:
        FileExistsError: ``out_dir`` is non-empty and ``overwrite`` is false (checked before any work).
        RuntimeError: no successful episode at all (nothing written).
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
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    record_obs = obs
    if spec.simulator == "metaworld" and obs == "pixels":
        record_obs = "state+pixels"  # the scripted expert reads the state; keep it (it is tiny)
    max_attempts = int(max_attempts or 3 * num_demos + 20)
    max_steps = int(max_steps or spec.max_steps)
    seeds = list(range(seed_base, seed_base + max_attempts))
    if seed_base < 0 or seeds[-1] >= EVAL_SEED_BASE:
        raise ValueError(f"demo seeds [{seed_base}, {seed_base + max_attempts}) would reach the evaluation seeds "
                         f"(>= {EVAL_SEED_BASE})")
    jobs = [(spec, s, record_obs, max_steps, extra_steps, image_size) for s in seeds]

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_demos, desc=f"collect {spec.task_id}", unit="demo", dynamic_ncols=True)
    episodes, failed, attempts, t0, ep_time = [], [], 0, time.perf_counter(), 0.0
    pool = None
    try:
        if workers == 1:
            results = map(_episode_job, jobs)
        else:
            pool = mp.get_context("spawn").Pool(workers)
            results = pool.imap(_episode_job, jobs, chunksize=1)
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
            if len(episodes) >= num_demos:
                break
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if not episodes:
        raise RuntimeError(f"{spec.task_id}: the expert succeeded in 0 of {attempts} attempts (seeds "
                           f"{seed_base}..{seed_base + attempts - 1}); nothing written to {out_dir}")
    complete = len(episodes) >= num_demos
    if not complete:
        warnings.warn(f"{spec.task_id}: only {len(episodes)}/{num_demos} successful demos in {attempts} attempts "
                      f"(max_attempts={max_attempts}); keeping them in {out_dir}", CollectionShortfall)
    data = episodes_to_tensordict(episodes)
    shapes = {k if isinstance(k, str) else "/".join(k): list(data[k].shape[1:])
              for k in data.keys(include_nested=True, leaves_only=True)}
    lengths = [len(e["action"]) for e in episodes]
    meta = {
        "task": spec.task_id, "simulator": spec.simulator, "name": spec.name, "tier": spec.tier,
        "dt": spec.dt, "max_steps": max_steps, "control_mode": spec.control_mode,
        "obs_mode": obs, "recorded_obs": record_obs,
        "obs_keys": [k for k in ("observation", "pixels") if k in data.keys()],
        "shapes": shapes, "obs_dim": int(data["observation"].shape[-1]) if "observation" in data.keys() else None,
        "action_dim": int(data["action"].shape[-1]), "image_size": image_size if "pixels" in record_obs else None,
        "num_episodes": len(episodes), "num_requested": num_demos, "complete": complete,
        "episode_lengths": lengths, "expert": spec.expert, "extra_steps": extra_steps,
        "seeds": {"demo": [int(e["seed"]) for e in episodes], "failed": failed, "seed_base": seed_base,
                  "attempts": attempts, "eval_seed_base": EVAL_SEED_BASE},
        "expert_success_rate": len(episodes) / attempts,
        "collection": {"workers": workers, "wall_s": round(wall, 3), "episode_s_sum": round(ep_time, 3),
                       "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "versions": _versions(),
    }
    write_dataset(out_dir, data, meta, overwrite=overwrite)
    if progress:
        print(f"{spec.task_id}: kept {len(episodes)}/{num_demos} demos, expert success {len(episodes)}/{attempts}"
              f" attempts, mean length {np.mean(lengths):.1f}, {wall:.1f} s -> {out_dir}", file=sys.stderr)
    return out_dir


def cli(argv: list[str] | None = None) -> int:
    """``frmd collect``: see ``--help``. Exit code 0 on success, 3 when fewer demos than requested were kept."""
    p = argparse.ArgumentParser(prog="frmd collect", description="Collect expert demonstrations into a dataset.")
    p.add_argument("--task", required=True, help="task id, e.g. metaworld/drawer-open-v3 or maniskill/PlugCharger-v1")
    p.add_argument("--num-demos", type=int, default=100)
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--obs", default="state", choices=["state", "pixels", "state+pixels"])
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--max-attempts", type=int, default=None, help="episode budget (default 3*num_demos+20)")
    p.add_argument("--seed-base", type=int, default=DEMO_SEED_BASE)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--extra-steps", type=int, default=0, help="steps recorded after the first success")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--control-mode", default=None, help="ManiSkill controller (default pd_joint_pos)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        out = collect_demos(a.task, a.num_demos, a.out, obs=a.obs, workers=a.workers, max_attempts=a.max_attempts,
                            seed_base=a.seed_base, progress=not a.no_progress, max_steps=a.max_steps,
                            extra_steps=a.extra_steps, image_size=a.image_size, control_mode=a.control_mode,
                            overwrite=a.overwrite)
    except (ValueError, ImportError, FileExistsError, RuntimeError) as err:
        print(f"frmd collect: error: {err}", file=sys.stderr)
        return 2
    with open(Path(out) / "metadata.json") as f:
        meta = json.load(f)
    return 0 if meta["complete"] else 3
