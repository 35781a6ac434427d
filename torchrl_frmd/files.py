"""What the project may write over or delete: paths it can prove it wrote, and temporaries that name their writer.

**The one rule for every path the project writes.** A command writes to a new path (missing, or an empty
directory), or to a path it can prove it wrote: a directory or file carrying the project's *marker*
(:func:`marker`: ``"written_by": "torchrl_frmd"`` and ``"contents"``, one of :data:`CONTENTS`) in the JSON file
that describes it -- a dataset's ``metadata.json``, a run's ``config.json``, an evaluation's or a report's results
JSON -- or in the file itself: a markdown report ends with the marker as an HTML comment (:func:`marker_comment`,
invisible when rendered), a PNG figure carries it as text chunks (:func:`figure_metadata`)
(:func:`project_contents` tells which, also for the layouts written before the marker existed). Anything else
is refused by :func:`check_writable` with a ``FileExistsError`` that names what is there, before any work
starts; nothing the project did not write is ever replaced or deleted.

Every temporary file or directory the project writes (a dataset being collected, a checkpoint being saved, a
hard link being swapped in) carries a *writer tag* ``<host>-<pid>-<rand>`` in its name
(:func:`writer_tag`): six hex digits of the host name's hash, the writing process id, and six random hex
digits. A process killed mid-write (SIGKILL, power loss) leaves such a temporary behind. A later run into the
same place removes it only when it can prove it is an orphan (:func:`is_orphan`): the name carries a tag, the
tag's host is this host, and no process with that pid is alive. Anything else -- a temporary of a live writer,
one written on another host of a shared file system, or an untagged name from an older version -- is left
alone.

Examples:
    >>> import os, tempfile
    >>> d = tempfile.mkdtemp()
    >>> live = os.path.join(d, f".last.pt.{writer_tag()}.tmp")          # this process: alive
    >>> dead = os.path.join(d, f".last.pt.{writer_tag(pid=2**22 + 7)}.tmp")  # above Linux's pid_max: dead
    >>> for p in (live, dead):
    ...     open(p, "w").close()
    >>> [os.path.basename(p) == os.path.basename(dead) for p in remove_orphans(d)]
    [True]
    >>> sorted(os.listdir(d)) == [os.path.basename(live)]
    True
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import re
import shutil
import socket
import uuid
from pathlib import Path
from typing import Callable

__all__ = ["writer_tag", "writer_of", "pid_alive", "is_orphan", "is_mine", "remove_orphans", "describe_entries",
           "WRITTEN_BY", "CONTENTS", "LAYOUT", "marker", "read_json_object", "project_contents", "describe_path",
           "check_writable", "check_writable_arg", "marker_comment", "figure_metadata", "png_text", "json_text"]

#: the ``"written_by"`` entry of every JSON file that marks what this project wrote
WRITTEN_BY = "torchrl_frmd"
#: what a marker may name: a dataset directory, a training run directory, an evaluation results file, a report
#: file (a results JSON or markdown table of a comparison or a suite), a figure (PNG)
CONTENTS = ("dataset", "run", "evaluation", "report", "figure")
#: the file of a marked directory that carries its marker
MARKER_FILE = {"dataset": "metadata.json", "run": "config.json"}
_NAMES = {"dataset": "a torchrl_frmd dataset", "run": "a torchrl_frmd training run",
          "evaluation": "a torchrl_frmd evaluation result", "report": "a torchrl_frmd report file",
          "figure": "a torchrl_frmd figure"}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: the sub-directories a marked directory has (a run's ``checkpoints/``, ``checkpoint.CHECKPOINT_DIR``, and logs)
LAYOUT = {"run": ("checkpoints", "logs")}

_TAG = re.compile(r"(?<![0-9a-f])([0-9a-f]{6})-(\d+)-([0-9a-f]{6})(?![0-9a-f])")


def _host_id() -> str:
    """Six hex digits identifying this host (a pid means nothing on another host of a shared file system)."""
    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:6]


def writer_tag(pid: int | None = None) -> str:
    """``<host>-<pid>-<rand>`` for a temporary's name; ``pid`` defaults to this process."""
    return f"{_host_id()}-{os.getpid() if pid is None else int(pid)}-{uuid.uuid4().hex[:6]}"


def writer_of(name: str) -> tuple[str, int] | None:
    """``(host, pid)`` of the writer tag in ``name`` (the last one), or ``None`` for an untagged name."""
    found = _TAG.findall(name)
    if not found:
        return None
    host, pid, _ = found[-1]
    return host, int(pid)


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (a process of another user counts as alive)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:  # not a pid at all
        return False
    return True


def is_orphan(name: str) -> bool:
    """True when ``name`` carries a writer tag of this host whose process is gone (see the module docstring)."""
    writer = writer_of(name)
    return writer is not None and writer[0] == _host_id() and not pid_alive(writer[1])


def is_mine(name: str) -> bool:
    """True when ``name`` carries a writer tag of this very process (this host, this pid)."""
    return writer_of(name) == (_host_id(), os.getpid())


def remove_orphans(directory: str | os.PathLike, match: Callable[[str], bool] | None = None) -> list[Path]:
    """Remove the orphaned temporaries directly inside ``directory``; returns what was removed.

    Args:
        directory: where to look (nothing happens when it does not exist).
        match: which names are this caller's temporaries (default: hidden names ending in ``.tmp``). Only
            names for which ``match`` is true *and* :func:`is_orphan` holds are removed.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    match = match or (lambda n: n.startswith(".") and n.endswith(".tmp"))
    removed = []
    for entry in sorted(directory.iterdir()):
        if not match(entry.name) or not is_orphan(entry.name):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except FileNotFoundError:  # removed meanwhile by someone else
            continue
        removed.append(entry)
    return removed


def describe_entries(path: str | os.PathLike, limit: int = 6) -> str:
    """The names inside directory ``path`` for an error message: ``"a, b/, c (+4 more)"``.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> (d / "notes.txt").write_text("x"); (d / "sub").mkdir()
        1
        >>> describe_entries(d)
        'notes.txt, sub/'
    """
    names = sorted(e.name + ("/" if e.is_dir() else "") for e in Path(path).iterdir())
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more if names else "nothing"


# ----------------------------------------------------------------------------------------- what we wrote
def json_text(obj, **kwargs) -> str:
    """``obj`` as strict JSON text (``json.dumps`` keywords pass through): every non-finite float becomes ``null``.

    Python's ``json`` writes NaN and infinities as the bare tokens ``NaN`` / ``Infinity``, which RFC 8259 does not
    have and other JSON readers (``jq``, browsers, most languages) refuse. An undefined value -- the LDLJ of a path
    under five samples, the quantiles of no policy call -- is written ``null``, which every reader of this project
    already takes as missing. Scalars of numpy or torch are written as the numbers they hold.

    Examples:
        >>> json_text({"ldlj": [float("nan"), -3.5], "p50": float("inf"), "n": 2})
        '{"ldlj": [null, -3.5], "p50": null, "n": 2}'
    """
    return json.dumps(_finite_or_null(obj), allow_nan=False, **kwargs)


def _finite_or_null(x):
    if x is None or isinstance(x, (bool, int, str)):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_null(v) for v in x]
    if isinstance(x, numbers.Integral):
        return int(x)
    if callable(getattr(x, "item", None)) and getattr(x, "shape", None) == ():  # a numpy or torch scalar
        return _finite_or_null(x.item())
    try:  # anything else that converts to a float (a one-element array, a Fraction), as default=float did
        return _finite_or_null(float(x))
    except (TypeError, ValueError):
        return x  # json.dumps names what it cannot write


def marker(contents: str) -> dict:
    """The entries that mark a JSON file (or the directory it describes) as written by this project.

    Examples:
        >>> marker("run")
        {'written_by': 'torchrl_frmd', 'contents': 'run'}
    """
    if contents not in CONTENTS:
        raise ValueError(f"contents must be one of {CONTENTS}, got {contents!r}")
    return {"written_by": WRITTEN_BY, "contents": contents}


def marker_comment(contents: str = "report") -> str:
    """The marker as the last line of a markdown file: an HTML comment, which renders as nothing.

    Examples:
        >>> marker_comment()
        '<!-- {"written_by": "torchrl_frmd", "contents": "report"} -->'
    """
    return f"<!-- {json.dumps(marker(contents))} -->"


def figure_metadata() -> dict:
    """The marker as the text chunks of a PNG (matplotlib's ``savefig(..., metadata=figure_metadata())``)."""
    return {"Software": WRITTEN_BY, **marker("figure")}


def png_text(path: str | os.PathLike, limit: int = 1 << 16) -> dict:
    """The ``tEXt`` chunks of the PNG file ``path`` before its image data (``{}`` for anything else): the chunk
    layout of the PNG specification, read without decoding the image."""
    out = {}
    try:
        with open(path, "rb") as f:
            if f.read(8) != _PNG_SIGNATURE:
                return {}
            while f.tell() < limit:
                head = f.read(8)
                if len(head) < 8:
                    break
                size, kind = int.from_bytes(head[:4], "big"), head[4:]
                if kind in (b"IDAT", b"IEND") or size > limit:
                    break
                data = f.read(size)
                f.seek(4, os.SEEK_CUR)  # the chunk's CRC
                if kind == b"tEXt" and b"\0" in data:
                    key, value = data.split(b"\0", 1)
                    out[key.decode("latin-1")] = value.decode("latin-1")
    except OSError:
        return {}
    return out


def _marked_markdown(path: Path) -> bool:
    """Whether the markdown file ends with :func:`marker_comment` (of a report)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 512))
            tail = f.read().decode("utf-8", errors="replace")
    except OSError:
        return False
    return tail.rstrip().endswith(marker_comment("report"))


def read_json_object(path: str | os.PathLike) -> dict | None:
    """The JSON object in file ``path``, or ``None`` (missing, unreadable, not JSON, not an object)."""
    try:
        with open(path) as f:
            obj = json.load(f)
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def _older_layout(contents: str, obj: dict) -> bool:
    """The unmarked JSON of what earlier versions wrote: a dataset's ``metadata.json`` (format version, sha256
    checksum, normaliser, step count), a run's ``config.json`` (its stage kind and config class), an evaluation's
    results (per-episode successes and lengths, task, summary)."""
    if contents == "dataset":
        checksum = obj.get("checksum")
        return (isinstance(obj.get("format_version"), int) and isinstance(checksum, dict)
                and checksum.get("algorithm") == "sha256" and isinstance(obj.get("normalizer"), dict)
                and isinstance(obj.get("num_steps"), int))
    if contents == "run":
        return isinstance(obj.get("kind"), str) and isinstance(obj.get("config_class"), str)
    return {"format_version", "summary", "task", "seeds", "success", "lengths"} <= set(obj)


def project_contents(path: str | os.PathLike) -> str | None:
    """What this project wrote at ``path``: one of :data:`CONTENTS`, or ``None``.

    A directory is a dataset or a run when its :data:`MARKER_FILE` carries the marker naming it (or the
    older layout); a file is an evaluation or a report when it is a JSON object with that marker (an evaluation
    also in the older layout), a report when it is markdown ending with :func:`marker_comment`, a figure when it
    is a PNG whose text chunks carry the marker (:func:`png_text`).
    A hand-made ``metadata.json`` saying only ``"written_by"`` names no ``contents``: not ours.

    Examples:
        >>> import tempfile, pathlib, json
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "config.json").write_text(json.dumps({**marker("run"), "steps": 3}))
        >>> project_contents(d), project_contents(d / "config.json")
        ('run', None)
    """
    p = Path(path)
    if p.is_symlink():
        return None
    if p.is_dir():
        for contents, name in MARKER_FILE.items():
            obj = read_json_object(p / name)
            if obj is not None and (_marked(obj, contents) or _older_layout(contents, obj)):
                return contents
        return None
    if not p.is_file():
        return None
    if p.suffix == ".json":
        obj = read_json_object(p)
        if obj is not None and (_marked(obj, "evaluation") or _older_layout("evaluation", obj)):
            return "evaluation"
        if obj is not None and _marked(obj, "report"):
            return "report"
    elif p.suffix == ".md" and _marked_markdown(p):
        return "report"
    elif p.suffix == ".png" and _marked(png_text(p), "figure"):
        return "figure"
    return None


def _marked(obj: dict, contents: str) -> bool:
    return obj.get("written_by") == WRITTEN_BY and obj.get("contents") == contents


def _only_temporaries(directory: Path, layout: tuple = ()) -> bool:
    """Whether ``directory`` holds nothing but temporaries carrying a writer tag, in directories so named or named
    by ``layout`` (the sub-directories the contents has, :data:`LAYOUT`), holding only such: empty, or the remains
    of a write of this project killed before it wrote anything else. A user's empty sub-directory (``photos/``) is
    not a temporary: the directory is not new."""
    for entry in directory.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            if (writer_of(entry.name) is None and entry.name not in layout) or not _only_temporaries(entry):
                return False
        elif not (entry.name.startswith(".") and entry.name.endswith(".tmp") and writer_of(entry.name)):
            return False
    return True


def describe_path(path: str | os.PathLike) -> str:
    """What is at ``path``, for an error message: a project dataset/run/evaluation, a checkpoint, a file, or the
    entries of a directory."""
    p = Path(path)
    found = project_contents(p)
    if found:
        return _NAMES[found]
    if p.is_symlink():
        return "a symbolic link"
    if p.is_dir():
        if p.name == "checkpoints" or (p / "checkpoints").is_dir():
            return f"a training run's checkpoints (it holds {describe_entries(p)})"
        return f"a directory holding {describe_entries(p)}"
    if p.is_file():
        what = "a checkpoint" if p.suffix == ".pt" else "a file"
        return f"{what} of {p.stat().st_size} bytes"
    return "nothing"


def check_writable(path: str | os.PathLike, contents: str, *, hint: str = "") -> Path:
    """Refuse, before any work, to write ``contents`` (one of :data:`CONTENTS`) to ``path`` unless the rule allows
    it (module docstring): ``path`` is new (missing; for a directory also an empty one) or already holds what this
    project wrote of the same ``contents``. Returns the absolute path.

    Raises:
        FileExistsError: naming what is there (a user file, a checkpoint, another kind of project output, a
            non-empty directory with its entries, a symbolic link, the current directory).

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "notes.txt").write_text("mine")
        >>> try:
        ...     check_writable(d / "notes.txt", "evaluation")
        ... except FileExistsError as e:
        ...     print(str(e).split(": ")[1].split(";")[0])
        it is a file of 4 bytes, not a torchrl_frmd evaluation result
    """
    p = Path(os.path.abspath(path))
    name = _NAMES[contents]
    tail = f"; {hint}" if hint else ""
    if p.is_symlink():
        raise FileExistsError(f"{p} is a symbolic link; it is left untouched{tail}")
    for parent in p.parents:  # the nearest existing ancestor must be a directory, or nothing can be made inside it
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise FileExistsError(f"{p}: {parent} is {describe_path(parent)}, not a directory, so nothing can be "
                                      f"written inside it; it is left untouched{tail}")
            break
    if not p.exists():
        return p
    directory = contents in MARKER_FILE
    if directory and not p.is_dir():
        raise FileExistsError(f"{p}: it is {describe_path(p)}, not a directory for {name}; it is left untouched"
                              f"{tail}")
    if not directory and p.is_dir():
        raise FileExistsError(f"{p}: it is a directory, not a file for {name}; give a file name inside it (e.g. "
                              f"{p / 'results.json'}){tail}")
    if directory and _only_temporaries(p, LAYOUT.get(contents, ())):
        return p
    found = project_contents(p)
    if found == contents:
        return p
    raise FileExistsError(f"{p}: it is {describe_path(p)}, not {name}; it was not written by this command, so "
                          f"it is left untouched{tail}")


def check_writable_arg(parser, path: str | os.PathLike, contents: str, *, hint: str = "") -> Path:
    """:func:`check_writable` for a script's output flag: a refusal is ``parser.error`` (usage, one line naming
    what is there, exit 2, no traceback), raised before any work. Returns the absolute path."""
    try:
        return check_writable(path, contents, hint=hint)
    except FileExistsError as e:
        parser.error(str(e))
