"""What the project may delete: temporaries that name their writer, and the clean-up of orphaned ones.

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
import os
import re
import shutil
import socket
import uuid
from pathlib import Path
from typing import Callable

__all__ = ["writer_tag", "writer_of", "pid_alive", "is_orphan", "remove_orphans", "describe_entries"]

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
