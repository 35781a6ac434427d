"""Checkpoint files: atomic writes, versioned payloads, clear errors on load.

A training run ``RUN_DIR`` keeps its checkpoints in ``RUN_DIR/checkpoints/``::

    step_0001000.pt   periodic (every ``ckpt_every`` steps)
    last.pt           the newest periodic checkpoint (what ``--resume`` continues from)
    best.pt           the checkpoint with the best rollout success so far (the one to export/evaluate)

Every file is written by :func:`save_checkpoint` to a temporary file in the same directory
(``.<name>.<writer>.tmp``, the writer tag of :mod:`torchrl_frmd.files`), flushed and fsync'ed, then moved over
the destination with ``os.replace`` (atomic on POSIX): a crash mid-write leaves the previous file intact, and
the next run in that directory removes the orphaned temporary. :func:`load_checkpoint` turns every way a file
can be wrong (missing, truncated, not a checkpoint, refused by weights-only loading, wrong ``kind``,
unsupported ``format_version``) into a :class:`CheckpointError` that names the file and the problem; it never
returns a half-read payload, and never unpickles arbitrary objects.

Payload written by the training engine (:mod:`torchrl_frmd.engine.state`); policies' ``from_checkpoint``
(the template :meth:`torchrl_frmd.restore.RestoreTemplate.from_checkpoint_dict`) read the inference part
(``kind``, ``model_config``, ``ema``, ``normalizer``, ``metadata``, ``config``):

================  ==================================================================================
key               content
================  ==================================================================================
kind              the writing stage's kind: ``"teacher"`` | ``"frmd"`` | ``"dp"`` | a plugin's
format_version    :data:`FORMAT_VERSION`
step              optimizer steps taken
config            the run's config dataclass as a plain dict (``dataclasses.asdict``)
model_config      ``model.config`` (kwargs for ``Model.from_config``), when the model has one
model             ``model.state_dict()``: the raw (online) weights
ema               ``state_dict()`` of the EMA copy (same keys as ``model``): **use these for inference**
ema_n_averaged    number of EMA updates (drives the EMA warm-up)
normalizer        ``Normalizer.state_dict()`` (obs_loc, obs_scale, action_min, action_max)
metadata          dataset metadata (task, dt, obs_dim, action_dim, frame_stack, control_mode, obs mode, checksum:
                  with the task, what a resume checks it continues on the same dataset)
optimizer         ``optimizer.state_dict()``
scheduler         ``scheduler.state_dict()``
loss              ``loss_module.state_dict()`` (includes TorchRL target params ``target_*_params``)
target_updater    ``SoftUpdate.state_dict()`` or ``None``
rng               list (one entry per DDP rank) of {global: ``GlobalRNGState``, sampler} RNG states
best              ``{"step": int, "success_rate": float}`` of the best evaluation so far (or ``None``)
world_size        number of DDP processes that wrote it
extra             builder-specific entries (``checkpoint_extra``), e.g. the teacher path of a student
evaluated_step    the step of the newest evaluation this run had finished (a resume redoes a missing one)
================  ==================================================================================

Examples:
    >>> import os, tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> p = save_checkpoint(os.path.join(d, "last.pt"), {"kind": "teacher", "step": 3, "w": torch.ones(2)})
    >>> ckpt = load_checkpoint(p, expected_kind="teacher")
    >>> ckpt["step"], ckpt["format_version"] == FORMAT_VERSION, ckpt["w"].tolist()
    (3, True, [1.0, 1.0])
    >>> _ = open(p, "r+b").truncate(40)  # a torn write
    >>> try:
    ...     load_checkpoint(p)
    ... except CheckpointError as e:
    ...     "truncated or corrupt" in str(e)
    True
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import pickle
import re
import warnings
from typing import Any, Mapping

import torch

from torchrl_frmd.files import project_contents, remove_orphans, writer_tag

__all__ = ["FORMAT_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint", "resolve_checkpoint",
           "atomic_torch_save", "atomic_write_text", "to_plain", "CHECKPOINT_DIR", "is_run_dir",
           "weights_fingerprint"]

#: bumped whenever the payload layout changes incompatibly
FORMAT_VERSION = 1
#: sub-directory of a run directory holding the checkpoint files
CHECKPOINT_DIR = "checkpoints"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable, truncated, or not what the caller expected."""


def to_plain(obj: Any) -> Any:
    """Recursively convert ``obj`` to types ``torch.load(weights_only=True)`` accepts.

    numpy arrays become tensors, numpy scalars become python numbers, paths become strings, dataclasses
    become dicts; tensors, dicts, lists, tuples, str/int/float/bool/None pass through.

    Examples:
        >>> import numpy as np, pathlib
        >>> to_plain({"a": np.float32(1.5), "p": pathlib.Path("/x"), "v": np.arange(2)})
        {'a': 1.5, 'p': '/x', 'v': tensor([0, 1])}
    """
    import dataclasses

    import numpy as np

    if isinstance(obj, torch.Tensor) or obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {to_plain(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(to_plain(v) for v in obj)
    if isinstance(obj, list):
        return [to_plain(v) for v in obj]
    if isinstance(obj, torch.dtype):
        return str(obj)
    raise TypeError(f"cannot store an object of type {type(obj).__name__} in a checkpoint: {obj!r:.80}")


def _atomic_write(path: str | os.PathLike, mode: str, write) -> pathlib.Path:
    """Open a temp file ``.<name>.<writer>.tmp`` beside ``path`` (``mode`` "wb"/"w"), ``write(f)``, fsync and
    ``os.replace`` it onto ``path``; the temp file is removed on any failure, Ctrl-C included. The orphaned
    temporaries of ``path`` that killed writers left (:func:`torchrl_frmd.files.remove_orphans`) go first."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    remove_orphans(path.parent, lambda n: n.startswith(prefix) and n.endswith(".tmp"))
    tmp = path.parent / f".{path.name}.{writer_tag()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the usual permissions (umask applies)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> pathlib.Path:
    """``torch.save(obj, path)`` through a temp file ``.<name>.<writer>.tmp`` beside it and ``os.replace``."""
    return _atomic_write(path, "wb", lambda f: torch.save(obj, f))


def atomic_write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` through a temp file ``.<name>.<writer>.tmp`` beside it and ``os.replace``."""
    return _atomic_write(path, "w", lambda f: f.write(text))


def save_checkpoint(path: str | os.PathLike, payload: Mapping[str, Any]) -> pathlib.Path:
    """Write ``payload`` atomically to ``path`` (temp file + fsync + ``os.replace``).

    Args:
        path: destination file (parent directories are created).
        payload: a mapping with at least ``"kind"`` (str); ``"format_version"`` is added. Values must be
            tensors, state dicts or plain python data (see :func:`to_plain`).

    Returns:
        The path written.

    Raises:
        ValueError: ``payload`` has no string ``"kind"``.
        TypeError: a value cannot be stored (e.g. an arbitrary object).
    """
    if not isinstance(payload.get("kind"), str):
        raise ValueError("a checkpoint payload needs a string 'kind' (e.g. 'teacher', 'frmd', 'dp')")
    data = to_plain(dict(payload))
    data["format_version"] = FORMAT_VERSION
    return atomic_torch_save(data, path)


def is_run_dir(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a training run directory: it has ``checkpoints/``, or a ``config.json`` naming a kind."""
    p = pathlib.Path(path)
    if (p / CHECKPOINT_DIR).is_dir():
        return True
    try:
        import json

        return "kind" in json.loads((p / "config.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def resolve_checkpoint(path: str | os.PathLike, which: str = "best") -> pathlib.Path:
    """Turn a run directory or a checkpoint file into a checkpoint file path.

    Args:
        path: a ``.pt`` file, a run directory (``RUN_DIR`` containing ``checkpoints/``), or a
            ``checkpoints/`` directory itself.
        which: for directories, ``"best"`` (falls back to ``"last"`` when no evaluation ran) or ``"last"``.

    Raises:
        CheckpointError: nothing to load at ``path``, or a dataset or an evaluation result (its own message).
    """
    p = pathlib.Path(path)
    found = project_contents(p)  # a dataset or an evaluation result where a checkpoint belongs: its own message
    if found in ("dataset", "evaluation"):
        what = ("a dataset (the --out of `frmd collect`)" if found == "dataset" else
                "an evaluation result (the --out of `frmd evaluate`)")
        raise CheckpointError(f"{p} is {what}, not a checkpoint: pass a training run directory or one of its .pt "
                              f"files (the --out of `frmd train-*`)")
    if p.is_file():
        return p
    if not p.exists():
        raise CheckpointError(f"checkpoint path {str(p)!r} does not exist")
    ckdir = p / CHECKPOINT_DIR if (p / CHECKPOINT_DIR).is_dir() else p
    order = {"best": ["best.pt", "last.pt"], "last": ["last.pt"]}.get(which)
    if order is None:
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    for name in order:
        if (ckdir / name).is_file():
            return ckdir / name
    raise CheckpointError(f"no {' or '.join(order)} in {str(ckdir)!r}: is this a run directory?")


def load_checkpoint(path: str | os.PathLike, expected_kind: str | None = None, *,
                    map_location: str | torch.device = "cpu", which: str = "best") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`, validating it.

    Args:
        path: a checkpoint file or a run directory (see :func:`resolve_checkpoint`).
        expected_kind: when given, the payload's ``"kind"`` must equal it.
        map_location: forwarded to ``torch.load``.
        which: for directories: ``"best"`` or ``"last"``.

    Returns:
        The payload dict (with ``"path"`` set to the file read).

    Raises:
        CheckpointError: missing, truncated/corrupt, not a checkpoint, wrong kind or format version.
    """
    file = resolve_checkpoint(path, which)
    if file.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {str(file)!r} is empty (0 bytes): truncated or corrupt write")
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": the refusal below says it all
            warnings.simplefilter("ignore", UserWarning)
            data = torch.load(file, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:  # the weights-only unpickler refused an object (or random bytes)
        raise CheckpointError(
            f"checkpoint {str(file)!r}: this file is not a torchrl_frmd checkpoint or contains objects that "
            f"weights-only loading refuses; it is not loaded for your safety ({_refusal_detail(e)}). A checkpoint "
            f"written by torchrl_frmd never holds such objects: if this was one, it is truncated or corrupt (load an "
            f"older step_N.pt of the run)") from None
    except Exception as e:  # torch raises RuntimeError / EOFError / zipfile errors
        raise CheckpointError(
            f"checkpoint {str(file)!r} could not be read: the file is truncated or corrupt "
            f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    if not isinstance(data, dict) or "format_version" not in data or "kind" not in data:
        raise CheckpointError(f"{str(file)!r} is not a torchrl_frmd checkpoint (no 'kind'/'format_version')")
    if data["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {str(file)!r} has format_version {data['format_version']}, this "
                              f"version of torchrl_frmd reads {FORMAT_VERSION}")
    if expected_kind is not None and data["kind"] != expected_kind:
        raise CheckpointError(f"checkpoint {str(file)!r} holds a {data['kind']!r}, expected a {expected_kind!r}")
    bad = _nonfinite_entry(data)
    if bad is not None:  # the engine never saves a NaN step: this file was corrupted after it was written
        raise CheckpointError(f"checkpoint {str(file)!r} holds NaN or inf values in {bad}: it is corrupt (load an "
                              f"older step_N.pt of the run)")
    data["path"] = str(file)
    return data


def weights_fingerprint(state: Mapping) -> str:
    """The sha256 of a state dict's tensors (names, dtypes, shapes and bytes, in name order): what identifies the
    weights a run was built from wherever their file lies (a distillation's teacher, for ``--resume``)."""
    h = hashlib.sha256()
    for name in sorted(state):
        value = state[name]
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _nonfinite_entry(data: dict) -> str | None:
    """The first ``"<section>/<name>"`` of the weights and normaliser of a checkpoint payload holding a NaN/inf,
    or ``None``: what a policy built from it would compute with."""
    for section in ("model", "ema", "normalizer"):
        state = data.get(section)
        if not isinstance(state, Mapping):
            continue
        for name, value in state.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                return f"{section}/{name}"
    return None


def _refusal_detail(err: Exception) -> str:
    """What the weights-only unpickler refused, without torch's advice to turn the protection off."""
    found = re.search(r"WeightsUnpickler error:\s*(.+?)(?: was not an allowed global|\.? Please use|\n\n|$)",
                      str(err), re.S)
    detail = " ".join(found.group(1).split()) if found else type(err).__name__
    return detail[:200]
