"""A flat TensorDict of steps with TorchRL keys -> the dataset table and metadata ``frmd collect`` writes.

:meth:`~torchrl_frmd.data.dataset.DemoDataset.from_tensordict` and the importers (:mod:`.importers`) go
through here, so a dataset made from steps has the columns, metadata, normaliser and windows of a collected
one (``docs/data.md`` §4, §6).

Input (``[T]`` rows, grouped by episode, in time order): ``"action"`` (T, D), ``"observation"`` (T, S) and/or
``"pixels"`` (T, 3, h, w) uint8, and the episode boundaries as episode ids (``"episode"``, or
``("collector", "traj_ids")`` as TorchRL's collectors write them) or as ``("next", "done")`` (a new episode
starts after each done step). Optional columns of the format are kept: ``"ee_pos"``, ``"episode_seed"``,
``"env_state"``, ``("next", "observation" | "ee_pos" | "success" | "terminated" | "truncated")``. Everything
else (rewards, TorchRL's own ``"done"``/``"step_count"``, ...) is left out and listed in the metadata as
``"ignored_keys"``. Derived: ``"episode"`` renumbered 0..E-1, ``"step"``, ``"is_init"``, and ``("next",
"done")`` on the last step of each episode.
"""

from __future__ import annotations

import datetime
import difflib
import json
import math

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from torchrl_frmd.data.store import package_versions
from torchrl_frmd.keys import is_proprio, parse_obs_mode
from torchrl_frmd.tasks import EVAL_SEED_BASE, get_task

__all__ = ["steps_to_table", "steps_metadata", "task_mismatches", "DERIVED_FACTS", "GIVEN_FACTS",
           "check_fact_names"]

#: column order of the table (that of ``store.episodes_to_tensordict``, so the memmap files are the same)
_COLUMNS = ("action", "ee_pos", "episode", "step", "episode_seed", "is_init", ("next", "ee_pos"),
            ("next", "success"), ("next", "done"), ("next", "terminated"), ("next", "truncated"), "observation",
            "pixels", ("next", "observation"), "env_state")
_FLOAT = {"action", "ee_pos", ("next", "ee_pos"), "observation", ("next", "observation"), "env_state"}
_FLAGS = {("next", "success"), ("next", "done"), ("next", "terminated"), ("next", "truncated")}
_EPISODE_KEYS = ("episode", ("collector", "traj_ids"))
#: metadata entries the table fixes; a fact may not override them
DERIVED_FACTS = ("action_dim", "checksum", "contents", "episode_lengths", "format_version", "normalizer",
                 "num_episodes", "num_steps", "obs_dim", "obs_keys", "shapes", "written_by")
#: the facts a caller may give :func:`steps_metadata` (those of ``frmd collect`` the steps cannot tell, and
#: ``source``, a JSON object of the caller's own facts); any other name is refused, so that a typo
#: (``contol_mode=``) is an error rather than a fact nobody reads
GIVEN_FACTS = ("camera", "collection", "complete", "control_mode", "dt", "expert", "expert_success_rate",
               "extra_steps", "image_size", "interrupted", "max_steps", "name", "num_requested", "obs_mode",
               "recorded_obs", "seeds", "simulator", "source", "task", "tier", "versions")


def check_fact_names(names, *, also=(), where: str = "steps_metadata") -> None:
    """Refuse names outside :data:`GIVEN_FACTS`, :data:`DERIVED_FACTS` and ``also`` (a caller's own keywords).

    Raises:
        TypeError: naming each unknown name, with its closest match among the names taken.
    """
    taken = [*GIVEN_FACTS, *also]
    unknown = sorted(set(names) - set(taken) - set(DERIVED_FACTS))
    if not unknown:
        return
    near = {n: difflib.get_close_matches(n, taken, n=1) for n in unknown}
    hint = "".join(f" (did you mean {m[0]!r} for {n!r}?)" for n, m in near.items() if m)
    own = f"the keywords {sorted(also)} and " if also else ""
    raise TypeError(f"{where}: unknown keyword(s) {unknown}{hint}; it takes {own}the metadata facts "
                    f"{list(GIVEN_FACTS)} (facts of your own go in source={{...}})")


def _name(key) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _episode_ids(steps: TensorDictBase, n: int, where: str) -> torch.Tensor:
    """Episode ids 0..E-1 (T,) from the id column or from ``("next", "done")``; refuses split episodes."""
    keys = set(steps.keys(include_nested=True, leaves_only=True))
    id_key = next((k for k in _EPISODE_KEYS if k in keys), None)
    if id_key is None:
        if ("next", "done") not in keys:
            raise ValueError(f"{where}: no episode boundaries: give episode ids ('episode' or ('collector', "
                             f"'traj_ids')) or ('next', 'done')")
        done = steps.get(("next", "done")).reshape(n).bool()
        new = torch.zeros(n, dtype=torch.long)
        new[1:] = done[:-1].long()
        return torch.cumsum(new, 0)
    ids = steps.get(id_key)
    if ids.is_floating_point() or ids.dtype == torch.bool or ids.numel() != n:
        raise ValueError(f"{where}: {_name(id_key)!r} must hold one integer id per step, got {ids.dtype} of shape "
                         f"{tuple(ids.shape)}")
    ids = ids.reshape(n).long()
    change = torch.ones(n, dtype=torch.bool)
    change[1:] = ids[1:] != ids[:-1]
    run_ids = ids[change]
    if run_ids.unique().numel() != run_ids.numel():
        dup = next(int(i) for i in run_ids if int((run_ids == i).sum()) > 1)
        rows = (ids == dup).nonzero().squeeze(-1).tolist()
        raise ValueError(f"{where}: the steps of episode id {dup} are not contiguous (rows {rows[0]}..{rows[-1]} "
                         f"hold other episodes too); sort the steps by episode, in time order")
    return torch.cumsum(change.long(), 0) - 1


def steps_to_table(steps: TensorDictBase, *, where: str = "steps") -> tuple[TensorDict, list[str]]:
    """The dataset table (module docstring) of ``steps``, and the keys it left out.

    Args:
        steps: flat ``[T]`` TensorDict of steps.
        where: names the source in error messages (a file, a dataset id).

    Raises:
        TypeError: ``steps`` is not a TensorDict.
        ValueError: not flat, no action or observation, wrong shapes or dtypes, a ``next`` entry of another width
            than the step's, an end-effector position that is not (x, y, z), NaN/inf, no episode boundaries,
            episodes not contiguous or a ``("next", "done")`` inside an episode (each names the key).

    Examples:
        >>> steps = TensorDict({"observation": torch.randn(5, 3), "action": torch.randn(5, 2),
        ...                     ("next", "done"): torch.tensor([0, 0, 1, 0, 1]).bool()[:, None]}, [5])
        >>> table, ignored = steps_to_table(steps)
        >>> table["episode"].tolist(), table["step"].tolist(), ignored
        ([0, 0, 0, 1, 1], [0, 1, 2, 0, 1], [])
    """
    if not isinstance(steps, TensorDictBase):
        raise TypeError(f"{where}: expected a TensorDict of steps, got {type(steps).__name__}")
    if steps.batch_dims != 1 or steps.shape[0] == 0:
        raise ValueError(f"{where}: expected a flat, non-empty TensorDict [T] of steps, got batch_size "
                         f"{list(steps.batch_size)} (a [B, T] rollout: steps.reshape(-1), with its "
                         f"('collector', 'traj_ids') or ('next', 'done') marking the episodes)")
    n = steps.shape[0]
    keys = set(steps.keys(include_nested=True, leaves_only=True))
    if "action" not in keys:
        raise ValueError(f"{where}: no 'action' entry (it has {sorted(map(_name, keys))})")
    if "observation" not in keys and "pixels" not in keys:
        raise ValueError(f"{where}: neither 'observation' nor 'pixels' (it has {sorted(map(_name, keys))})")
    episode = _episode_ids(steps, n, where)
    first = torch.ones(n, dtype=torch.bool)
    first[1:] = episode[1:] != episode[:-1]
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = first[1:]
    if ("next", "done") in keys:
        done = steps.get(("next", "done")).reshape(n).bool()
        inside = (done & ~last).nonzero().squeeze(-1)
        if inside.numel():
            raise ValueError(f"{where}: ('next', 'done') is set at row {int(inside[0])}, inside an episode (its "
                             f"episode id goes on); the ids and the done flags disagree")
    start = torch.cummax(torch.where(first, torch.arange(n), 0), 0).values
    cols = {"episode": episode, "step": torch.arange(n) - start, "is_init": first[:, None],
            ("next", "done"): last[:, None],
            "episode_seed": steps.get("episode_seed").reshape(n).long() if "episode_seed" in keys
            else torch.full((n,), -1, dtype=torch.long)}
    for key in _COLUMNS:
        if key in cols or key not in keys:
            continue
        value = steps.get(key)
        if key in _FLAGS:
            if value.numel() != n:
                raise ValueError(f"{where}: {_name(key)!r} must hold one flag per step, got shape {tuple(value.shape)}")
            value = value.reshape(n, 1).bool()
        elif key == "pixels":
            if value.dtype != torch.uint8 or value.ndim != 4 or value.shape[1] != 3:
                raise ValueError(f"{where}: 'pixels' must be uint8 (T, 3, h, w), got {value.dtype} of shape "
                                 f"{tuple(value.shape)} (float images in [0, 1]: (x * 255).round().to(torch.uint8))")
        elif key in _FLOAT:
            if not value.is_floating_point() or value.ndim != 2:
                stacked = " (frame-stacked by CatFrames? pass the last frame, [:, -1])" if value.ndim == 3 else ""
                raise ValueError(f"{where}: {_name(key)!r} must be a float (T, dim) per-step entry, got {value.dtype} "
                                 f"of shape {tuple(value.shape)}{stacked}")
            value = value.float()
            bad = (~torch.isfinite(value)).any(-1).nonzero().squeeze(-1)
            if bad.numel():
                raise ValueError(f"{where}: {_name(key)!r} has NaN or inf values (first at row {int(bad[0])})")
        cols[key] = value
    _check_widths(cols, where)
    # plain tensors: a memory-mapped input (another dataset's table) cannot be memory-mapped to a new place
    table = TensorDict({k: cols[k].clone() if isinstance(cols[k], MemoryMappedTensor) else cols[k]
                        for k in _COLUMNS if k in cols}, batch_size=[n])
    ignored = sorted(_name(k) for k in keys if k not in cols and k not in _EPISODE_KEYS)
    return table, ignored


def _check_widths(cols: dict, where: str) -> None:
    """A step's ``next`` entry has the width of the step's own, and an end-effector position is (x, y, z)."""
    for key in ("observation", "ee_pos"):
        now, nxt = cols.get(key), cols.get(("next", key))
        if now is not None and nxt is not None and nxt.shape[-1] != now.shape[-1]:
            raise ValueError(f"{where}: ('next', {key!r}) has {nxt.shape[-1]} columns, {key!r} has "
                             f"{now.shape[-1]}: the next step's entry must have the width of the step's own")
    for key in ("ee_pos", ("next", "ee_pos")):
        if key in cols and cols[key].shape[-1] != 3:
            raise ValueError(f"{where}: {_name(key)!r} has {cols[key].shape[-1]} columns, expected 3: the "
                             "end-effector position (x, y, z) the smoothness metrics read")


def task_mismatches(spec, *, obs_dim: int | None, action_dim: int | None, dt: float, obs_mode: str | None) -> dict:
    """``{field: (the task's, the data's)}`` for each of ``obs_dim``, ``action_dim`` and ``dt`` in which data of
    ``obs_mode`` differ from the registered task ``spec``. The observation size is compared only for privileged
    state (not proprioception, whose size is not the task's); a size the task or the data leaves ``None`` is not
    compared. The one comparison behind :func:`steps_metadata` and ``DemoDataset.task_spec``."""
    have = {"obs_dim": None if is_proprio(obs_mode) else obs_dim, "action_dim": action_dim}
    out = {n: (getattr(spec, n), v) for n, v in have.items()
           if getattr(spec, n) is not None and v is not None and int(getattr(spec, n)) != int(v)}
    if abs(float(dt) - float(spec.dt)) > 1e-9:
        out["dt"] = (spec.dt, dt)
    return out


def _check_task_fit(meta: dict, spec, task: str) -> None:
    """The steps fit the task: a finite, positive ``dt`` (the task's own for a registered task) and, for a
    registered task, its action size and (privileged-state observations) its observation size."""
    dt = meta.get("dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt={dt!r}: the control period must be a finite number of seconds > 0")
    if spec is None:
        return
    diff = task_mismatches(spec, obs_dim=meta.get("obs_dim"), action_dim=meta["action_dim"], dt=dt,
                           obs_mode=meta.get("obs_mode"))
    bad = [f"dt: the task's is {spec.dt}, given {dt}"] if "dt" in diff else []
    if "action_dim" in diff:
        bad.append(f"action: the task's has {spec.action_dim} dims, the steps' {meta['action_dim']}")
    if "obs_dim" in diff:
        bad.append(f"observation: the task's state has {spec.obs_dim} dims, the steps' {meta['obs_dim']} (for "
                   "proprioception only, give obs_mode='proprio')")
    if bad:
        raise ValueError(f"the steps do not fit task {task!r} ({'; '.join(bad)}): give the task they were "
                         "recorded on")


def _json_fact(name: str, value):
    try:
        json.dumps(value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"fact {name}={value!r} cannot be stored in metadata.json ({err})") from err
    return value


def steps_metadata(table: TensorDict, task: str, facts: dict, *, ignored: list[str] = ()) -> dict:
    """The ``metadata.json`` entries of :func:`steps_to_table`'s table (those of ``frmd collect``, in its order).

    A registered task (``metaworld/...``, ``maniskill/...``) gives simulator, name, tier, dt, max_steps and
    control mode; any other id (``"minari/door-human"``) needs ``dt``. The collection facts the steps cannot tell
    (expert, seeds tried, wall time, ...) are ``None`` unless given. ``facts`` override every entry except
    :data:`DERIVED_FACTS`; ``source`` (where the data came from, any JSON object) is added as given. The names
    a caller may give are :data:`GIVEN_FACTS`.

    Raises:
        ValueError: a fact in :data:`DERIVED_FACTS`, an unregistered task without ``dt``, a ``dt`` that is not a
            finite number > 0, a bad ``obs_mode``, or steps whose sizes (or ``dt``) are not the registered task's.
        TypeError: a fact that JSON cannot store, or a name outside :data:`GIVEN_FACTS` and
            :data:`DERIVED_FACTS` (a typo, named with its closest match).
    """
    fixed = sorted(set(DERIVED_FACTS) & set(facts))
    if fixed:
        raise ValueError(f"facts {fixed} are determined by the steps themselves and cannot be given")
    check_fact_names(facts)
    facts = {k: _json_fact(k, v) for k, v in facts.items()}
    namespace = task.split("/", 1)[0].lower() if "/" in task else None
    spec = None
    if namespace in (None, "metaworld", "maniskill"):
        try:
            spec = get_task(task, control_mode=facts.get("control_mode"))
        except ValueError as err:
            hint = " (a task of no simulator here needs a namespace, e.g. 'mydata/<name>', and dt=)" if not namespace \
                else ""
            raise ValueError(f"{err}{hint}") from err
    if spec is None and facts.get("dt") is None:
        raise ValueError(f"task {task!r} is not a registered task: give its control period, dt=<seconds per step>")
    keys = table.keys()
    mode = "state+pixels" if {"observation", "pixels"} <= set(keys) else "pixels" if "pixels" in keys else "state"
    lengths = torch.bincount(table["episode"]).tolist()
    starts = table["is_init"].squeeze(-1)
    shapes = {_name(k): list(table[k].shape[1:]) for k in table.keys(include_nested=True, leaves_only=True)}
    meta = {
        "task": spec.task_id if spec else task, "simulator": spec.simulator if spec else None,
        "name": spec.name if spec else task, "tier": spec.tier if spec else None, "dt": spec.dt if spec else None,
        "max_steps": spec.max_steps if spec else None, "control_mode": spec.control_mode if spec else None,
        "obs_mode": mode, "recorded_obs": mode, "obs_keys": [k for k in ("observation", "pixels") if k in keys],
        "shapes": shapes, "obs_dim": int(table["observation"].shape[-1]) if "observation" in keys else None,
        "action_dim": int(table["action"].shape[-1]),
        "image_size": int(table["pixels"].shape[-1]) if "pixels" in keys else None,
        "num_episodes": len(lengths), "num_requested": len(lengths), "complete": True, "interrupted": False,
        "episode_lengths": lengths, "expert": None, "extra_steps": None,
        "seeds": {"demo": table["episode_seed"][starts].tolist(), "failed": None, "seed_base": None,
                  "attempts": None, "eval_seed_base": EVAL_SEED_BASE},
        "expert_success_rate": None,
        "collection": {"created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "versions": package_versions(),
    }
    meta.update(facts)
    parse_obs_mode(meta["obs_mode"])  # validates a given obs_mode
    _check_task_fit(meta, spec, task)
    if ignored:
        meta["ignored_keys"] = list(ignored)
    return meta
