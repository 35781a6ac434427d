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

On-disk format (``format_version`` :data:`FORMAT_VERSION`), written atomically (``DIR.tmp-<writer>`` then
``os.replace``; the writer tag names this host and process, see :mod:`torchrl_frmd.files`)::

    DIR/metadata.json      task, tier, seeds, control mode, obs keys/shapes, dt, versions, checksum, norm stats
    DIR/data/              TensorDict.memmap of the flat TED-style trajectory table, T = total steps:
        observation (T, S) f32 raw, action (T, D) f32 env scale, ee_pos (T, 3), pixels (T, 3, h, w) u8,
        episode (T,) i64, step (T,) i64, episode_seed (T,) i64, is_init (T, 1), env_state (T, E) (ManiSkill),
        next/{observation, ee_pos, success, done, terminated, truncated}

What may be replaced (``overwrite=True`` / ``--overwrite``, the rule of :mod:`torchrl_frmd.files`): only a
dataset this project wrote (its ``metadata.json`` carries the dataset marker ``"written_by": "torchrl_frmd",
"contents": "dataset"``, or has the full layout of an older one) or a partial one (a ``*.tmp-*`` directory),
holding nothing but ``data/`` and ``metadata.json``, and below ``data/`` nothing its checksum does not list.
Anything else is refused, naming what is there (a training run directory: its own message). ``.`` is never an
``--out``, even empty (the dataset is renamed into place). Orphans of ``DIR`` (``DIR.tmp-*``/``DIR.old-*``) are removed.

Ctrl-C or SIGTERM: the current episode is finished (a second signal, or any with several workers, abandons the
episodes in progress), then the demos so far are written as a valid dataset with ``"interrupted": true`` when
``keep_on_interrupt`` is set (``frmd collect`` does); :class:`CollectionInterrupted` says whether anything was.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import hashlib
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_frmd.checkpoint import is_run_dir
from torchrl_frmd.envs import make_env
from torchrl_frmd.envs.common import stack_steps, step_record
from torchrl_frmd.files import (WRITTEN_BY, describe_entries, is_orphan, marker, project_contents, read_json_object,
                                writer_of, writer_tag)
from torchrl_frmd.interrupt import children_ignore_sigint, exit_code, signal_point, sigint_guard
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.tasks import DEMO_SEED_BASE, EVAL_SEED_BASE, TaskSpec, get_task

__all__ = ["collect_demos", "cli", "FORMAT_VERSION", "content_checksum", "file_checksums", "write_dataset",
           "run_expert_episode", "CollectionShortfall", "CollectionInterrupted", "is_project_dataset",
           "check_out_dir", "foreign_entries", "WRITTEN_BY", "package_versions", "table_metadata"]

FORMAT_VERSION = 1
#: the only entries of a dataset directory
DATASET_ENTRIES = frozenset({"data", "metadata.json"})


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


def package_versions() -> dict:
    """Versions of Python and of the packages a dataset depends on (its ``metadata["versions"]``)."""
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for pkg in ("torch", "torchrl", "tensordict", "numpy", "metaworld", "mujoco", "mani-skill", "sapien",
                "mplib", "torchrl-frmd"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def table_metadata(data: TensorDict, metadata: dict) -> dict:
    """``metadata`` plus what the table fixes: normaliser, step count, format version, dataset marker (no checksum)."""
    obs = data["observation"] if "observation" in data.keys() else torch.zeros(data.shape[0], 1)
    norm = Normalizer.from_data(obs, data["action"])
    return {**metadata, "normalizer": {k: v.tolist() for k, v in norm.state_dict().items()},
            "num_steps": int(data.shape[0]), "format_version": FORMAT_VERSION, **marker("dataset")}


def write_dataset(out_dir: str | Path, data: TensorDict, metadata: dict, *, overwrite: bool = False) -> Path:
    """Write ``data`` (memmap) + ``metadata.json`` into ``out_dir`` atomically.

    Everything goes into a sibling ``<out_dir>.tmp-<writer>`` first; ``metadata.json`` (with the content checksum
    and normalisation statistics) is written last, then the directory is renamed into place. On any error the
    temp dir is removed and ``out_dir`` is untouched. ``overwrite`` replaces only what :func:`check_out_dir`
    allows (a dataset this project wrote); the check is repeated right before the swap.
    """
    out_dir = Path(os.path.abspath(out_dir))
    check_out_dir(out_dir, overwrite)
    _remove_orphans(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tag = writer_tag()
    tmp = out_dir.parent / f"{out_dir.name}.tmp-{tag}"
    old = out_dir.parent / f"{out_dir.name}.old-{tag}"
    try:
        tmp.mkdir()
        data.memmap(tmp / "data")
        meta = table_metadata(data, metadata)
        meta["checksum"] = {"algorithm": "sha256", "data": content_checksum(tmp / "data"),
                            "files": file_checksums(tmp / "data")}
        with open(tmp / "metadata.json", "w") as f:
            json.dump(meta, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        check_out_dir(out_dir, overwrite)  # again: a collection takes long, the directory may have changed
        if out_dir.exists():  # an empty directory, or overwrite=True on our own dataset: move it aside, swap
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not out_dir.exists():  # interrupted between the two renames: put it back
            os.replace(old, out_dir)
        raise
    return out_dir


def is_project_dataset(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a dataset this project wrote (:func:`torchrl_frmd.files.project_contents`: its
    ``metadata.json`` carries the dataset marker, or has every entry an older :func:`write_dataset` wrote)."""
    return project_contents(path) == "dataset"


def foreign_entries(path: str | os.PathLike) -> list[str]:
    """The entries of a dataset directory its writer did not write: anything beside ``data/`` and
    ``metadata.json``, and every file below ``data/`` that its ``metadata.json`` checksum does not list."""
    path = Path(path)
    extra = sorted(e.name + ("/" if e.is_dir() else "") for e in path.iterdir() if e.name not in DATASET_ENTRIES)
    data = path / "data"
    if data.is_dir() and not data.is_symlink():
        checksum = (read_json_object(path / "metadata.json") or {}).get("checksum")
        listed = (checksum.get("files") if isinstance(checksum, dict) else None) or {}
        extra += sorted(f"data/{p.relative_to(data)}" for p in data.rglob("*")
                        if (p.is_file() or p.is_symlink()) and str(p.relative_to(data)) not in listed)
    elif data.exists():
        extra.append("data (not a directory)")
    return extra


def check_out_dir(out_dir: str | os.PathLike, overwrite: bool) -> None:
    """Raise ``FileExistsError`` unless ``out_dir`` may receive a dataset (module docstring: what may be replaced).

    Free: a missing or empty directory (not the current one: the dataset is renamed into place, which would pull
    the directory away from under the shell). With ``overwrite``: also a dataset this project wrote, or a partial
    one (``*.tmp-*``), when it holds nothing its writer did not write (:func:`foreign_entries`). Never: a file, a
    symbolic link, the current directory or one above it, a training run, or anything else -- the message names
    what is there and suggests nothing that would delete it.
    """
    out_dir = Path(os.path.abspath(out_dir))
    if out_dir.is_symlink():
        raise FileExistsError(f"{out_dir} is a symbolic link; write the dataset to a real directory")
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    cwd = Path(os.getcwd())
    if cwd == out_dir or out_dir in cwd.parents:
        raise FileExistsError(f"{out_dir} is the current directory (or holds it): the dataset is renamed into place, "
                              f"which would replace the shell's directory; give a new directory name, e.g. --out "
                              f"{Path(os.path.relpath(out_dir / 'data', cwd))}")
    entries = {e.name for e in out_dir.iterdir()}
    if not entries:
        return
    if is_run_dir(out_dir):
        raise FileExistsError(f"{out_dir} is a training run directory ({describe_entries(out_dir)}), not a dataset; "
                              f"it is never replaced: choose another --out directory")
    ours = is_project_dataset(out_dir) or (".tmp-" in out_dir.name and entries <= DATASET_ENTRIES)
    if not ours:
        raise FileExistsError(f"{out_dir} is not empty and is not a dataset written by torchrl_frmd (it holds: "
                              f"{describe_entries(out_dir)}); --overwrite only replaces such datasets, so it is left "
                              f"untouched: choose another --out directory")
    extra = foreign_entries(out_dir) if is_project_dataset(out_dir) else []
    if extra:
        raise FileExistsError(f"{out_dir} holds a torchrl_frmd dataset plus files it did not write "
                              f"({', '.join(extra[:8])}{' ...' * (len(extra) > 8)}); move them out before replacing "
                              f"it, or choose another --out directory")
    if not overwrite:
        meta = read_json_object(out_dir / "metadata.json") or {}
        what = (f" ({meta.get('task', '?')}, {meta.get('num_episodes', '?')} demos"
                f"{', interrupted' if meta.get('interrupted') else ''})") if meta else ""
        raise FileExistsError(f"{out_dir} already holds a dataset{what}; pass overwrite=True (--overwrite) to replace "
                              f"it, or choose another --out directory")


def _remove_orphans(out_dir: Path) -> list[Path]:
    """Remove ``<out_dir>.tmp-*`` / ``.old-*`` siblings whose writer is gone; report them (and untagged ones)."""
    parent, name = out_dir.parent, out_dir.name
    if not parent.is_dir():
        return []
    removed = []
    for entry in sorted(parent.iterdir()):
        kind = "tmp" if entry.name.startswith(f"{name}.tmp-") else "old" if entry.name.startswith(f"{name}.old-") \
            else None
        if kind is None or not entry.is_dir() or entry.is_symlink():
            continue
        if writer_of(entry.name) is None:
            print(f"note: {entry} looks like a temporary of an older torchrl_frmd without a writer tag; it is not "
                  f"removed automatically (delete it yourself if no collection into {out_dir} is running)",
                  file=sys.stderr)
            continue
        if not is_orphan(entry.name):
            continue  # a live writer, or another host's
        if kind == "old" and not out_dir.exists():
            print(f"note: {entry} holds the previous dataset of {out_dir}, whose replacement was interrupted; it is "
                  f"left for you to rename back", file=sys.stderr)
            continue
        shutil.rmtree(entry, ignore_errors=True)
        what = "an interrupted collection" if kind == "tmp" else "an interrupted replacement"
        print(f"removed {entry}: a temporary of {what} whose process (pid {writer_of(entry.name)[1]}) is gone",
              file=sys.stderr)
        removed.append(entry)
    return removed


# ----------------------------------------------------------------------------------------------- collection
def collect_demos(task: str | TaskSpec, num_demos: int, out_dir: str | Path, *, obs: str = "state",
                  workers: int = 1, max_attempts: int | None = None, seed_base: int = DEMO_SEED_BASE,
                  progress: bool = True, max_steps: int | None = None, extra_steps: int = 0,
                  image_size: int = 84, control_mode: str | None = None, overwrite: bool = False,
                  keep_on_interrupt: bool = False) -> Path:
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
    out_dir = Path(os.path.abspath(out_dir))
    check_out_dir(out_dir, overwrite)
    _remove_orphans(out_dir)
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

    with sigint_guard() as guard:
        episodes, failed, attempts, interrupted, t0, ep_time = _run_episodes(jobs, spec, num_demos, workers,
                                                                             progress, guard)
        info = dict(obs=obs, record_obs=record_obs, max_steps=max_steps, image_size=image_size,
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
    p.add_argument("--obs", default="state", choices=["state", "pixels", "state+pixels"])
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--max-attempts", type=int, default=None, help="episode budget (default 3*num_demos+20)")
    p.add_argument("--seed-base", type=int, default=DEMO_SEED_BASE)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--extra-steps", type=int, default=0, help="steps recorded after the first success")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--control-mode", default=None, help="ManiSkill controller (default pd_joint_pos)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --out when it holds a dataset written by frmd collect (nothing else is replaced)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        out = collect_demos(a.task, a.num_demos, a.out, obs=a.obs, workers=a.workers, max_attempts=a.max_attempts,
                            seed_base=a.seed_base, progress=not a.no_progress, max_steps=a.max_steps,
                            extra_steps=a.extra_steps, image_size=a.image_size, control_mode=a.control_mode,
                            overwrite=a.overwrite, keep_on_interrupt=True)
    except (ValueError, ImportError, FileExistsError, RuntimeError) as err:
        print(f"frmd collect: error: {err}", file=sys.stderr)
        return 2
    except CollectionInterrupted as err:
        nxt = "use it, or run the command again with --overwrite to replace it" if err.path else "run it again"
        print(f"frmd collect: {err}; {nxt}", file=sys.stderr)
        return exit_code()
    except KeyboardInterrupt:  # before the collection started
        print(f"frmd collect: interrupted; nothing was written to {a.out}; run the same command again", file=sys.stderr)
        return exit_code()
    with open(Path(out) / "metadata.json") as f:
        meta = json.load(f)
    return 0 if meta["complete"] else 3
