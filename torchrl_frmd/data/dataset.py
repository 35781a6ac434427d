"""``DemoDataset``: a collected demo directory as a TorchRL replay buffer of training windows.

Windows (``docs/data.md`` §Demo windows: precomputed once, then single steps sampled uniformly).
For step t of an episode with steps 0..T-1:

* ``"observation"`` (m, S): normalised ``o_{t-m+1..t}``, frames before 0 repeat ``o_0`` (what the env's
  ``CatFrames`` yields online);
* ``"pixels"`` (m, 3, h, w) uint8: the same frames, gathered at sample time from the memory-mapped images;
* ``"action_chunk"`` (H, D): normalised ``a_{t..t+H-1}``, past T-1 the last action repeats and
  ``"action_is_pad"`` (H,) is True (Diffusion-Policy padding);
* ``("mp","init_pos")`` = normalised ``a_{t-1}`` (0 at t=0) and ``("mp","init_vel")`` =
  ``(a_{t-1}-a_{t-2})/dt`` on normalised actions (0 for t<=1), via :func:`torchrl_frmd.normalize.init_conditions`
  on the same ``[a_{t-2}, a_{t-1}]``/``num_prev`` the env's ``PreviousActions`` transform gives online;
* ``"episode"``, ``"step"``: where the window comes from.

Sharding for DDP: ``DemoDataset(..., rank=r, world_size=w)`` samples only windows whose index ``i`` has
``i % w == r``, with a ``torch.Generator`` seeded by ``seed + r``; the shards are disjoint and cover the data.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ImmutableDatasetWriter, TensorStorage
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import Sampler

from torchrl_frmd import keys as K
from torchrl_frmd.checkpoint import CHECKPOINT_DIR, is_run_dir
from torchrl_frmd.data.checks import DatasetError, check_complete, check_metadata, check_tensors_only
from torchrl_frmd.data.store import FORMAT_VERSION, content_checksum, file_checksums, table_metadata, write_dataset
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.data.steps import check_fact_names, steps_metadata, steps_to_table, task_mismatches
from torchrl_frmd.files import describe_entries, describe_path, project_contents
from torchrl_frmd.normalize import Normalizer, init_conditions
from torchrl_frmd.prodmp import ProDMPDecoder
from torchrl_frmd.tasks import TaskSpec, get_task

__all__ = ["DemoDataset", "ShardSampler", "load_demos", "window_indices", "DatasetError", "cli_fit_report",
           "check_tensors_only"]


#: keywords of :meth:`DemoDataset.from_tensordict` that go to the dataset, not into the metadata
_WINDOW_ARGS = frozenset({"batch_size", "horizon", "frame_stack", "sampler", "rank", "world_size", "seed", "verify",
                          "normalizer", "use_pixels", "transform", "image_transform", "prefetch", "pin_memory",
                          "allow_partial"})


# ---------------------------------------------------------------------------------------------- loading
def load_demos(path: str | Path, *, verify: bool = True, allow_partial: bool = False) -> tuple[TensorDict, dict]:
    """Open a collected dataset: ``(flat memmap TensorDict, metadata dict)``, after validation.

    ``allow_partial``: accept the demos of a collection that was interrupted or fell short (metadata
    ``interrupted: true`` or ``complete: false``), which are refused by default: a run on them would silently
    learn from fewer demos than it asked for (:func:`~torchrl_frmd.data.checks.check_complete`).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DatasetError: a training run directory or an evaluation result (their own messages), partial (a
            ``*.tmp-*`` directory of an interrupted collection), not a dataset at all (no ``metadata.json``),
            unreadable metadata (not an object, no ``normalizer``, no ``dt``), other ``format_version``, a
            partial collection (unless ``allow_partial``), checksum mismatch (naming the changed files), a
            non-tensor leaf (:func:`check_tensors_only`: nothing is unpickled), or NaN/inf values (naming the file).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset directory {path} does not exist")
    if not path.is_dir():
        what = ("an evaluation result (the --out of `frmd evaluate`)" if project_contents(path) == "evaluation"
                else describe_path(path))
        raise DatasetError(f"{path} is {what}, not a dataset directory (written by `frmd collect --out DIR`)")
    meta_file = path / "metadata.json"
    if is_run_dir(path) or (path.name == CHECKPOINT_DIR and is_run_dir(path.parent)):
        raise DatasetError(f"{path}: this is a training run, not a dataset (it holds {describe_entries(path)}); pass "
                           f"the dataset directory instead (the --out of `frmd collect`)")
    if ".tmp-" in path.name:
        raise DatasetError(f"{path} is a partial dataset: the temporary directory of an interrupted collection "
                           f"(the next `frmd collect` into {path.name.split('.tmp-')[0]} removes it once its writer "
                           f"is gone); collect again")
    if not meta_file.exists():
        raise DatasetError(f"{path} is not a dataset: it has no {meta_file.name} (it holds "
                           f"{describe_entries(path)}); pass a directory written by `frmd collect --out DIR`")
    try:
        with open(meta_file) as f:
            meta = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{meta_file}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_file}: holds a JSON {type(meta).__name__}, not an object of dataset metadata "
                           f"(task, dt, normalizer, ...); re-collect the dataset")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(f"{meta_file}: format_version {version!r}, this torchrl_frmd reads {FORMAT_VERSION}; "
                           f"re-collect the dataset")
    check_complete(meta, path, allow_partial=allow_partial)  # from the metadata alone: before any file is read
    data_dir = path / "data"
    if not data_dir.is_dir():
        raise DatasetError(f"{data_dir} is missing (partial dataset)")
    if verify:
        expected = meta.get("checksum") if isinstance(meta.get("checksum"), dict) else {}
        if not isinstance(expected.get("data"), str):  # nothing to verify against: say so, not "mismatch"
            raise DatasetError(f"{meta_file} has no content checksum ('checksum': {{'data': ...}}), so the files "
                               "cannot be verified: re-collect the dataset (`frmd collect`), or load it with "
                               "DemoDataset(..., verify=False) if you trust its files")
        if content_checksum(data_dir) != expected.get("data"):
            files = file_checksums(data_dir)
            known = expected.get("files", {})
            bad = sorted(k for k in set(files) | set(known) if files.get(k) != known.get(k))
            names = ", ".join(str(data_dir / b) for b in bad) or "unknown"
            raise DatasetError(f"{path}: content checksum mismatch (corrupt or modified files: {names})")
    check_metadata(meta, meta_file)
    check_tensors_only(data_dir)  # before load_memmap, which would unpickle a non-tensor leaf
    try:
        data = TensorDict.load_memmap(data_dir)
    except Exception as err:  # missing/truncated memmap files
        raise DatasetError(f"{data_dir}: cannot load memmap TensorDict ({type(err).__name__}: {err})") from err
    for key in data.keys(include_nested=True, leaves_only=True):
        value = data.get(key)
        if value.is_floating_point() and not torch.isfinite(value).all():
            rel = key if isinstance(key, str) else "/".join(key)
            raise DatasetError(f"{data_dir / (rel + '.memmap')}: contains NaN or inf values (key {key!r})")
    return data, meta


def window_indices(episode: torch.Tensor, frame_stack: int, horizon: int):
    """Index tables of the windows of a flat table whose rows are grouped by ``episode`` (contiguous).

    Returns:
        ``obs_idx`` (N, m), ``act_idx`` (N, H), ``is_pad`` (N, H) bool, ``prev_idx`` (N, 2) and ``num_prev``
        (N, 1) int64 (``min(t, 2)``), ``step`` (N,).

    Examples:
        >>> ep = torch.tensor([0, 0, 0, 1, 1])
        >>> o, a, pad, prev, n, t = window_indices(ep, 3, 2)
        >>> o[3].tolist(), a[2].tolist(), pad[2].tolist(), n[:, 0].tolist()
        ([3, 3, 3], [2, 2], [False, True], [0, 1, 2, 0, 1])
    """
    n = episode.shape[0]
    idx = torch.arange(n)
    new = torch.ones(n, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    start = torch.cummax(torch.where(new, idx, torch.zeros_like(idx)), 0).values  # (N,) first row of episode
    last_new = torch.ones(n, dtype=torch.bool)
    last_new[:-1] = episode[1:] != episode[:-1]
    end = torch.flip(torch.cummin(torch.flip(torch.where(last_new, idx, torch.full_like(idx, n)), [0]), 0).values,
                     [0])  # (N,) last row of episode
    step = idx - start
    back = torch.arange(frame_stack - 1, -1, -1)  # (m,)
    obs_idx = torch.maximum(idx[:, None] - back, start[:, None])  # (N, m)
    fwd = idx[:, None] + torch.arange(horizon)  # (N, H)
    is_pad = fwd > end[:, None]
    act_idx = torch.minimum(fwd, end[:, None])  # (N, H)
    prev_idx = torch.maximum(idx[:, None] - torch.tensor([2, 1]), start[:, None])  # (N, 2): [t-2, t-1]
    num_prev = step.clamp_max(2)[:, None]  # (N, 1)
    return obs_idx, act_idx, is_pad, prev_idx, num_prev, step


class ShardSampler(Sampler):
    """Uniform sampling with replacement from the indices ``i % world_size == rank``.

    Examples:
        >>> from torchrl.data import LazyTensorStorage
        >>> st = LazyTensorStorage(10); st.set(torch.arange(10), TensorDict({"x": torch.arange(10)}, [10]))
        >>> idx, _ = ShardSampler(rank=1, world_size=3, seed=0).sample(st, 100)
        >>> sorted(set(idx.tolist()))
        [1, 4, 7]
    """

    def __init__(self, rank: int = 0, world_size: int = 1, seed: int | None = None):
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
        self.rank, self.world_size = rank, world_size
        self.generator = torch.Generator()
        self.seed = seed
        if seed is not None:
            self.generator.manual_seed(int(seed) + rank)
        else:
            self.generator.seed()

    def sample(self, storage, batch_size: int):
        n = len(storage)
        count = (n - self.rank + self.world_size - 1) // self.world_size
        if count <= 0:
            raise RuntimeError(f"shard {self.rank}/{self.world_size} of a storage of {n} windows is empty")
        pick = torch.randint(count, (batch_size,), generator=self.generator)
        return pick * self.world_size + self.rank, {}

    def _empty(self):
        pass

    def dumps(self, path):
        pass

    def loads(self, path):
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])


class DemoDataset(BaseDatasetExperienceReplay):
    """Training windows of a collected demo dataset (module docstring), as a TorchRL replay buffer.

    Args:
        path: dataset directory written by ``frmd collect`` (or ``frmd import-demos``); steps held in memory (a
            TensorDict, a replay buffer's ``rb[:]``) go through :meth:`from_tensordict`.
        batch_size: windows per :meth:`sample`.
        horizon: chunk length H.
        frame_stack: observation history m.
        sampler: a TorchRL sampler; default :class:`ShardSampler` (uniform, this rank's shard).
        rank, world_size: DDP shard (ignored when ``sampler`` is given).
        seed: sampler seed (the generator is seeded with ``seed + rank``); ``None`` = random.
        verify: check the content checksum (reads every file once).
        allow_partial: use the demos of an interrupted or short collection, refused by default (:func:`load_demos`).
        normalizer: use these statistics instead of the dataset's (e.g. a policy checkpoint's).

    Attributes:
        info: the :class:`~torchrl_frmd.data.info.DatasetInfo` of the windows (task, dims, dt, obs mode, image
            shape, frame stack, horizon), read once here.
        use_pixels: include ``"pixels"`` windows (default: when the dataset has them).
        image_transform: applied to every sampled batch once its ``"pixels"`` are gathered (the images are read
            at sample time, after the replay buffer's ``transform``), e.g.
            :class:`~torchrl_frmd.data.augment.RandomShift`: training-time augmentation, never seen by an env.
        transform, prefetch, pin_memory: forwarded to the replay buffer.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_frmd.data.store import episodes_to_tensordict, write_dataset
        >>> eps = [{"action": torch.randn(n, 2).numpy(), "observation": torch.randn(n, 5).numpy(),
        ...         "next_observation": torch.randn(n, 5).numpy(), "ee_pos": torch.zeros(n, 3).numpy(),
        ...         "next_ee_pos": torch.zeros(n, 3).numpy(),
        ...         "next_success": torch.ones(n, 1, dtype=torch.bool).numpy(),
        ...         "next_terminated": torch.zeros(n, 1, dtype=torch.bool).numpy(),
        ...         "next_truncated": torch.zeros(n, 1, dtype=torch.bool).numpy(), "seed": s}
        ...        for s, n in enumerate([7, 9])]
        >>> d = write_dataset(tempfile.mkdtemp() + "/demo", episodes_to_tensordict(eps),
        ...                   {"task": "toy", "dt": 0.1, "tier": None})
        >>> ds = DemoDataset(d, batch_size=4, horizon=12, seed=0)
        >>> b = ds.sample()
        >>> b["observation"].shape, b["action_chunk"].shape, b["action_is_pad"].shape, b["mp", "init_vel"].shape
        (torch.Size([4, 3, 5]), torch.Size([4, 12, 2]), torch.Size([4, 12]), torch.Size([4, 2]))
        >>> len(ds), ds.num_episodes
        (16, 2)
    """

    def __init__(self, path: str | Path, *, batch_size: int = 256, horizon: int = 12, frame_stack: int = 3,
                 sampler: Sampler | None = None, rank: int = 0, world_size: int = 1, seed: int | None = None,
                 verify: bool = True, normalizer: Normalizer | None = None, use_pixels: bool | None = None,
                 transform=None, image_transform=None, prefetch: int | None = None, pin_memory: bool = False,
                 allow_partial: bool = False):
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"DemoDataset(path) reads a dataset directory (frmd collect --out DIR), got a "
                            f"{type(path).__name__}; for a TensorDict of steps use DemoDataset.from_tensordict(steps, "
                            f"task=...) (a replay buffer: DemoDataset.from_tensordict(rb[:], task=...))")
        self.root = Path(path)
        raw, meta = load_demos(self.root, verify=verify, allow_partial=allow_partial)
        self._setup(raw, meta, batch_size=batch_size, horizon=horizon, frame_stack=frame_stack, sampler=sampler,
                    rank=rank, world_size=world_size, seed=seed, normalizer=normalizer, use_pixels=use_pixels,
                    transform=transform, image_transform=image_transform, prefetch=prefetch, pin_memory=pin_memory)

    @classmethod
    def from_tensordict(cls, steps: TensorDictBase, *, task: str, out: str | Path | None = None,
                        overwrite: bool = False, **kwargs) -> "DemoDataset":
        """A dataset of a flat TensorDict of steps with TorchRL keys (:mod:`torchrl_frmd.data.steps`).

        The steps become the table ``frmd collect`` writes, with its metadata and normaliser, so the windows are
        those of a collected dataset of the same steps. With ``out`` the table is written there in the on-disk
        format (atomically, :func:`~torchrl_frmd.data.store.write_dataset`; ``overwrite`` as in ``frmd
        collect``) and loaded back, checksum included; without it the dataset stays in memory (``root`` is
        ``None`` and its metadata has no checksum, there being no files to check).

        Args:
            steps: flat ``[T]`` TensorDict: ``"action"``, ``"observation"`` and/or ``"pixels"``, and episode ids
                (``"episode"`` or ``("collector", "traj_ids")``) or ``("next", "done")``.
            task: task id; a registered one gives dt and the task facts, any other needs ``dt=``.
            out: dataset directory to write, or ``None`` (in memory).
            kwargs: the window and sampler arguments of :class:`DemoDataset` (``batch_size``, ``horizon``,
                ``frame_stack``, ``seed``, ...) or metadata facts (``dt=``, ``source=``, ``expert=``, ...;
                :data:`~torchrl_frmd.data.steps.GIVEN_FACTS`); any other name is a ``TypeError``.

        Raises:
            ValueError: steps or facts that cannot make a dataset (the message names the key).
            TypeError: a keyword that is neither (a typo: named, with its closest match).
            FileExistsError: ``out`` cannot receive a dataset (``frmd collect``'s rules).

        Examples:
            >>> steps = TensorDict({"observation": torch.randn(20, 5), "action": torch.randn(20, 2),
            ...                     "episode": torch.arange(2).repeat_interleave(10)}, [20])
            >>> ds = DemoDataset.from_tensordict(steps, task="toy/line", dt=0.1, batch_size=4, seed=0)
            >>> ds.sample()["action_chunk"].shape, ds.num_episodes, ds.root
            (torch.Size([4, 12, 2]), 2, None)
        """
        check_fact_names(kwargs, also=_WINDOW_ARGS, where="DemoDataset.from_tensordict")  # a typo is no fact
        window_kw = {k: kwargs.pop(k) for k in _WINDOW_ARGS & set(kwargs)}
        table, ignored = steps_to_table(steps)
        meta = table_metadata(table, steps_metadata(table, task, kwargs, ignored=ignored))
        # facts saying complete=False / interrupted=True: refused as load_demos would, before anything is written
        check_complete(meta, out or "the steps", allow_partial=window_kw.get("allow_partial", False))
        if out is not None:
            return cls(write_dataset(out, table, meta, overwrite=overwrite), **window_kw)
        self = cls.__new__(cls)
        self.root = None
        for checked in ("verify", "allow_partial"):  # no files to verify; a partial collection was checked above
            window_kw.pop(checked, None)
        self._setup(table, meta, **window_kw)
        return self

    def _setup(self, raw: TensorDict, meta: dict, *, batch_size: int = 256, horizon: int = 12,
               frame_stack: int = 3, sampler: Sampler | None = None, rank: int = 0, world_size: int = 1,
               seed: int | None = None, normalizer: Normalizer | None = None, use_pixels: bool | None = None,
               transform=None, image_transform=None, prefetch: int | None = None, pin_memory: bool = False) -> None:
        """Precompute the windows of the table ``raw`` and build the replay buffer on them."""
        if horizon < 1 or frame_stack < 1:
            raise ValueError(f"horizon and frame_stack must be >= 1, got {horizon}, {frame_stack}")
        self._raw, self._meta = raw, meta
        self.horizon, self.frame_stack = horizon, frame_stack
        self.dt = float(meta["dt"])
        where = "the metadata of the steps" if self.root is None else self.root / "metadata.json"
        if normalizer is None:
            try:
                normalizer = Normalizer.from_state_dict(meta["normalizer"])
            except (ValueError, TypeError, RuntimeError) as e:
                raise DatasetError(f"{where}: its 'normalizer' cannot be used ({e}): the metadata was edited or is "
                                   "corrupt; re-collect the dataset") from None
        pairs = (("obs", normalizer.obs_dim, "observation"), ("action", normalizer.action_dim, "action"))
        sizes = [(name, size, raw[key].shape[-1]) for name, size, key in pairs if key in raw.keys()]
        bad = [f"{name}_dim {size} against {have} in the data" for name, size, have in sizes if size != have]
        if bad:
            raise DatasetError(f"{where}: the normaliser does not fit the data ({'; '.join(bad)}): the metadata was "
                               "edited or belongs to another dataset")
        self._normalizer = normalizer
        has_state = "observation" in raw.keys()
        has_pixels = "pixels" in raw.keys()
        if use_pixels and not has_pixels:
            raise DatasetError(f"{self.root or 'the steps'} has no pixels (obs_mode {meta.get('obs_mode')!r})")
        self.use_pixels = has_pixels if use_pixels is None else bool(use_pixels)
        self._pixels = raw["pixels"] if self.use_pixels else None
        self.image_transform = image_transform

        obs_idx, act_idx, is_pad, prev_idx, num_prev, step = window_indices(raw["episode"], frame_stack, horizon)
        if bool(is_pad[:, -1].all()):  # legal (the padding repeats the last action) but almost surely a mistake
            warnings.warn(f"{self.root or 'the steps'}: no chunk of horizon {horizon} fits inside an episode (the "
                          f"longest has {int(step.max()) + 1} steps): every training chunk ends in padding; give a "
                          "smaller horizon", stacklevel=2)
        actions_n = normalizer.normalize_action(raw["action"].float())  # (T, D)
        prev = actions_n[prev_idx]  # (N, 2, D)
        init_pos, init_vel = init_conditions(prev, num_prev, self.dt)  # (N, D) each
        windows = {K.ACTION_CHUNK: actions_n[act_idx], K.ACTION_IS_PAD: is_pad, K.INIT_POS: init_pos,
                   K.INIT_VEL: init_vel, K.EPISODE: raw["episode"].clone(), "step": step,
                   "action": actions_n.clone()}
        if has_state:
            windows[K.OBSERVATION] = normalizer.normalize_obs(raw["observation"].float())[obs_idx]  # (N, m, S)
        if self.use_pixels:
            windows["pixels_index"] = obs_idx
        data = TensorDict(windows, batch_size=[raw.shape[0]])
        mode = meta.get("obs_mode") or "state"
        if not self.use_pixels and "pixels" in mode and has_state:
            # pixels recorded but not windowed: the windows carry the state (or proprioception) only
            mode = "state" if mode == "pixels" else mode.replace("+pixels", "")
        self.info = DatasetInfo.from_metadata({**meta, "obs_mode": mode}, normalizer=normalizer, horizon=horizon,
                                              frame_stack=frame_stack)
        if sampler is None:
            sampler = ShardSampler(rank, world_size, seed)
        self.rank, self.world_size = rank, world_size
        super().__init__(storage=TensorStorage(data), sampler=sampler, writer=ImmutableDatasetWriter(),
                         batch_size=batch_size, transform=transform, prefetch=prefetch, pin_memory=pin_memory)

    @property
    def image_transform(self):
        """The transform of every sampled batch's gathered ``"pixels"`` (``image_transform`` argument); settable."""
        return self._image_transform

    @image_transform.setter
    def image_transform(self, transform) -> None:
        if transform is not None and not self.use_pixels:
            raise DatasetError(f"image_transform={transform!r} needs pixels, but the windows of "
                               f"{self.root or 'the steps'} carry none (obs_mode {self._meta.get('obs_mode')!r})")
        self._image_transform = transform

    # -- BaseDatasetExperienceReplay --------------------------------------------------------------------
    @property
    def data_path(self) -> Path | None:
        return None if self.root is None else self.root / "data"

    @property
    def data_path_root(self) -> Path | None:
        return self.root

    def _is_downloaded(self) -> bool:
        return self.root is None or (self.root / "metadata.json").exists()

    # -- sampling ---------------------------------------------------------------------------------------
    def sample(self, batch_size: int | None = None, return_info: bool = False, **kwargs):
        out = super().sample(batch_size, return_info=return_info, **kwargs)
        td = out[0] if return_info else out
        if self.use_pixels and "pixels_index" in td.keys():
            td.set(K.PIXELS, self._pixels[td.get("pixels_index")])  # (B, m, 3, h, w) uint8
            if self.image_transform is not None:
                td = self.image_transform(td)
                out = (td, out[1]) if return_info else td
        return out

    def extend(self, data, *args, **kwargs):
        """Refused: the windows are a dataset on disk. Say so, and what a ``torchrl.trainers.Trainer`` needs."""
        raise RuntimeError(f"DemoDataset {self.root or '(in memory)'} is read-only: it does not allow writing. With "
                           "torchrl's Trainer, "
                           f"register torchrl_frmd.data.OfflineReplayBufferTrainer(dataset) instead of "
                           f"ReplayBufferTrainer: it samples the dataset at every optimiser step and writes nothing")

    # -- info ---------------------------------------------------------------------------------------------
    def task_spec(self, hint: str = "") -> TaskSpec:
        """The registered task the demos were collected on, checked against the data (what an evaluation of a run
        trained on them rolls out).

        Raises:
            DatasetError: the metadata names no task, an unknown one, or one that does not fit the data (its
                observation/action sizes, the metadata's ``simulator``/``name``, ``dt``): an edited
                ``metadata.json``. ``hint`` is appended (e.g. how to train without evaluation).
        """
        meta_file = "the metadata of the steps" if self.root is None else self.root / "metadata.json"
        task = self._meta.get("task")
        tail = f"; {hint}" if hint else ""
        if task is None:
            raise DatasetError(f"{meta_file} names no task, so nothing can be evaluated on this dataset{tail}")
        try:
            spec = get_task(task, control_mode=self._meta.get("control_mode"))
        except (ValueError, TypeError) as e:
            raise DatasetError(f"{meta_file}: 'task' = {task!r} is not a task this torchrl_frmd can roll out ({e})"
                               f"{tail}") from None
        raw = self._raw
        diff = task_mismatches(spec, obs_dim=raw["observation"].shape[-1] if "observation" in raw.keys() else None,
                               action_dim=raw["action"].shape[-1], dt=self.dt, obs_mode=self._meta.get("obs_mode"))
        bad = [f"{n}: the task has {diff[n][0]}, the data {diff[n][1]}" for n in ("obs_dim", "action_dim") if n in diff]
        bad += [f"{n}: the task has {getattr(spec, n)!r}, the metadata {self._meta[n]!r}" for n in ("simulator", "name")
                if self._meta.get(n) is not None and self._meta[n] != getattr(spec, n)]
        if "dt" in diff:
            bad.append(f"dt: the task has {spec.dt}, the metadata {self.dt}")
        if bad:
            raise DatasetError(f"{meta_file}: 'task' = {task!r} does not fit the data ({'; '.join(bad)}): the metadata "
                               f"was edited or belongs to another dataset; restore its task or re-collect the dataset")
        return spec

    @property
    def normalizer(self) -> Normalizer:
        """The dataset's :class:`~torchrl_frmd.normalize.Normalizer` (stored in ``metadata.json``)."""
        return self._normalizer

    @property
    def metadata(self) -> dict:
        """``metadata.json`` plus the window settings (frame_stack, horizon) and dims."""
        meta = dict(self._meta)
        meta.update(frame_stack=self.frame_stack, horizon=self.horizon, obs_dim=self._meta.get("obs_dim"),
                    action_dim=self._meta.get("action_dim"), dt=self.dt, control_mode=self._meta.get("control_mode"),
                    obs_mode=self._meta.get("obs_mode"), use_pixels=self.use_pixels)
        return meta

    @property
    def raw(self) -> TensorDict:
        """The flat, memory-mapped per-step table as stored (raw observation/action scale)."""
        return self._raw

    @property
    def num_episodes(self) -> int:
        return int(self._meta.get("num_episodes", int(self._raw["episode"].max()) + 1))

    def episode(self, i: int) -> TensorDict:
        """Raw steps of episode ``i`` (a view on the memmap table)."""
        where = (self._raw["episode"] == i).nonzero().squeeze(-1)
        if where.numel() == 0:
            raise IndexError(f"episode {i} not in dataset (0..{self.num_episodes - 1})")
        return self._raw[int(where[0]): int(where[-1]) + 1]

    @property
    def episodes(self) -> list[TensorDict]:
        """All raw episodes, in order."""
        return [self.episode(i) for i in range(self.num_episodes)]

    def windows(self) -> TensorDict:
        """All precomputed windows (without pixels), one row per step."""
        return self._storage._storage

    def fixed_windows(self, limit: int, *, seed: int = 0) -> TensorDict:
        """At most ``limit`` windows, chosen by ``seed`` alone (the same ones at every call), with their
        ``"pixels"`` gathered and no ``image_transform``: the fixed set a held-out loss is measured on."""
        windows = self.windows()
        if windows.shape[0] > limit:
            order = torch.randperm(windows.shape[0], generator=torch.Generator().manual_seed(seed))
            windows = windows[order[:limit]]
        else:
            windows = windows.clone()
        if self.use_pixels:
            windows.set(K.PIXELS, self._pixels[windows.get("pixels_index")])
        return windows


# ------------------------------------------------------------------------------------------------ fit report
def fit_report(path: str | Path, num_basis=(4, 6, 8, 10, 12, 16), *, horizon: int = 12, max_windows: int = 4096,
               seed: int = 0, auto_scale_basis: bool = False) -> list[dict]:
    """ProDMP fit error of the dataset's normalised action chunks per ``num_basis``.

    Fits every (sub-sampled) non-padded window's chunk with ``ProDMPDecoder.fit`` from its own initial
    conditions and reports RMSE and max error of the reconstruction in normalised action units.

    Raises:
        ValueError: ``horizon``, ``max_windows`` or a ``num_basis`` below 1, or no window of ``horizon`` steps
            without padding (every episode is shorter). DatasetError: ``path`` cannot be used (:func:`load_demos`).
    """
    bad = [f"{name} {v}" for name, v in (("horizon", horizon), ("max_windows", max_windows),
                                         *(("num_basis", n) for n in num_basis)) if int(v) != v or v < 1]
    if bad or not num_basis:
        raise ValueError(f"fit_report needs horizon, max_windows and every num_basis to be integers >= 1 (and at "
                         f"least one num_basis), got {', '.join(bad) or 'no num_basis'}")
    with warnings.catch_warnings():  # a horizon no episode holds is this function's own error, below
        warnings.filterwarnings("ignore", message=".*no chunk of horizon")
        ds = DemoDataset(path, batch_size=1, horizon=horizon)
    w = ds.windows()
    keep = (~w[K.ACTION_IS_PAD].any(-1)).nonzero().squeeze(-1)
    if keep.numel() == 0:
        raise ValueError(f"{path}: no chunk of horizon {horizon} fits inside an episode (the longest has "
                         f"{max(ds.metadata.get('episode_lengths') or [0])} steps); give a smaller --horizon")
    if keep.numel() > max_windows:
        g = torch.Generator().manual_seed(seed)
        keep = keep[torch.randperm(keep.numel(), generator=g)[:max_windows]]
    chunk = w[K.ACTION_CHUNK][keep].double()  # (B, H, D)
    p0, v0 = w[K.INIT_POS][keep].double(), w[K.INIT_VEL][keep].double()  # (B, D)
    rows = []
    for n in num_basis:
        dec = ProDMPDecoder(chunk.shape[-1], n, ds.dt, traj_steps=horizon, auto_scale_basis=auto_scale_basis).double()
        params = dec.fit(chunk, p0, v0)
        err = dec(params, p0, v0) - chunk  # (B, H, D)
        rows.append({"num_basis": n, "rmse": float(err.pow(2).mean().sqrt()), "max_abs": float(err.abs().max()),
                     "windows": int(keep.numel())})
    return rows


def cli_fit_report(argv: list[str] | None = None) -> int:
    """``frmd fit-report --data DIR``: ProDMP fit RMSE of the dataset's chunks per number of basis functions."""
    p = argparse.ArgumentParser(prog="frmd fit-report", description=cli_fit_report.__doc__)
    p.add_argument("--data", required=True, help="dataset directory (frmd collect --out)")
    p.add_argument("--num-basis", type=int, nargs="+", default=[4, 6, 8, 10, 12, 16])
    p.add_argument("--horizon", type=int, default=12)
    p.add_argument("--max-windows", type=int, default=4096, help="fit at most this many chunks (a random subset)")
    p.add_argument("--auto-scale-basis", action="store_true")
    a = p.parse_args(argv)
    for flag, values in (("--num-basis", a.num_basis), ("--horizon", [a.horizon]), ("--max-windows", [a.max_windows])):
        if min(values) < 1:
            p.error(f"{flag} must be >= 1, got {min(values)}")
    try:
        rows = fit_report(a.data, a.num_basis, horizon=a.horizon, max_windows=a.max_windows,
                          auto_scale_basis=a.auto_scale_basis)
    except (ValueError, FileNotFoundError) as err:  # DatasetError is a ValueError
        print(f"frmd fit-report: error: {err}", file=sys.stderr)
        return 2
    print(f"ProDMP fit of {rows[0]['windows']} normalised action chunks (H={a.horizon}) from {a.data}")
    print(f"{'num_basis':>9}  {'rmse':>10}  {'max_abs':>10}")
    for r in rows:
        print(f"{r['num_basis']:>9}  {r['rmse']:>10.2e}  {r['max_abs']:>10.2e}")
    return 0
