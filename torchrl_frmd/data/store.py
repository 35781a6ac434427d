"""The on-disk format of a demo dataset: the flat step table, its checksums and metadata, the atomic write, and
the rule of what a write may replace (:mod:`torchrl_frmd.files`). :mod:`torchrl_frmd.data.collect` writes datasets
through it, :mod:`torchrl_frmd.data.dataset` reads them.

On-disk format (``format_version`` :data:`FORMAT_VERSION`), written atomically (``DIR.tmp-<writer>`` then
``os.replace``; the writer tag names this host and process, see :mod:`torchrl_frmd.files`)::

    DIR/metadata.json      task, tier, seeds, control mode, obs keys/shapes, dt, versions, checksum, norm stats
    DIR/data/              TensorDict.memmap of the flat TED-style trajectory table, T = total steps:
        observation (T, S) f32 raw, action (T, D) f32 env scale, ee_pos (T, 3), pixels (T, 3, h, w) u8,
        episode (T,) i64, step (T,) i64, episode_seed (T,) i64, is_init (T, 1), env_state (T, E) (ManiSkill),
        next/{observation, ee_pos, success, done, terminated, truncated}

What may be replaced (``overwrite=True`` / ``--overwrite``, the rule of :mod:`torchrl_frmd.files`): only a
dataset this project wrote (its ``metadata.json`` carries the dataset marker ``"written_by": "torchrl_frmd",
"contents": "dataset"``, or has the full layout of an older one) or a partial one (a ``*.tmp-<writer tag>``
directory whose writer is provably gone),
holding nothing but ``data/`` and ``metadata.json``, and below ``data/`` nothing its checksum does not list.
Anything else is refused, naming what is there (a training run directory: its own message). ``.`` is never an
``--out``, even empty (the dataset is renamed into place). Orphans of ``DIR`` (``DIR.tmp-*``/``DIR.old-*``) are removed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_frmd.checkpoint import is_run_dir
from torchrl_frmd.files import (describe_entries, is_mine, is_orphan, json_text, marker, project_contents,
                                read_json_object, writer_of, writer_tag)
from torchrl_frmd.normalize import Normalizer

__all__ = ["FORMAT_VERSION", "DATASET_ENTRIES", "episodes_to_tensordict", "content_checksum", "file_checksums",
           "package_versions", "table_metadata", "write_dataset", "is_project_dataset", "foreign_entries",
           "check_out_dir", "remove_dataset_orphans"]

FORMAT_VERSION = 1
#: the only entries of a dataset directory
DATASET_ENTRIES = frozenset({"data", "metadata.json"})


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
    remove_dataset_orphans(out_dir)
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
            f.write(json_text(meta, indent=1))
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
    one (``*.tmp-<writer tag>`` of a writer provably gone), when it holds nothing its writer did not write
    (:func:`foreign_entries`). Never: a file, a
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
    # a partial dataset: named <out>.tmp-<writer tag> by write_dataset, its writer provably gone (or this process),
    # nothing else inside
    partial = ".tmp-" in out_dir.name and (is_orphan(out_dir.name) or is_mine(out_dir.name))
    ours = is_project_dataset(out_dir) or (partial and entries <= DATASET_ENTRIES)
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


def remove_dataset_orphans(out_dir: Path) -> list[Path]:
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
