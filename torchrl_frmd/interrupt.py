"""Ctrl-C (SIGINT) and SIGTERM as expected events: a stop request that long jobs honour at a safe point.

Both signals are handled alike; only the exit code says which one came (:func:`exit_code`: 130 for SIGINT, 143
for SIGTERM, the shell's 128 + signal number). The ``frmd`` entry point enters :func:`command_guard` on its
first line, before any heavy import (this module imports nothing but the standard library, and ``import
torchrl_frmd`` is lazy), so a signal at any moment of a command is seen. It runs the command through
:meth:`InterruptGuard.call`: there the first signal stops the command at once (nothing has been written yet)
except inside a job's own :func:`sigint_guard`, and the command's closing report is never cut short.

Training and collection run inside :func:`sigint_guard`. The first signal only records a request
(:attr:`InterruptGuard.requested`); the job finishes what it is doing -- a training step, an expert episode --
and stops there cleanly (``frmd train-*``: writes ``last.pt``, prints how to resume, exits 130 or 143). Inside
:meth:`InterruptGuard.interruptible` sections (an evaluation, whose result can be thrown away) the first
signal raises ``KeyboardInterrupt`` at once; inside :meth:`InterruptGuard.critical` sections (a checkpoint or
dataset write) no signal ever raises. A second signal outside a critical section raises ``KeyboardInterrupt``
at once, for a job that does not reach its next safe point. A signal is never lost: where a library swallows
the ``KeyboardInterrupt`` it raised, the request stays recorded and the next safe point honours it.

An exception raised by a signal may reach the caller as another type: a ``KeyboardInterrupt`` inside
tensordict's ``to_module`` context surfaces as ``RuntimeError: Converting a tensordict to boolean value is not
permitted`` (its ``__exit__`` returns a TensorDict). Callers therefore ask :attr:`InterruptGuard.requested`,
not the exception type, whether an error came from a signal.

The guard does nothing outside the main thread, and leaves alone a signal the process was started ignoring (a
job started in the background with ``nohup``/``&`` keeps ignoring SIGINT). Guards nest: an inner
:func:`sigint_guard` reuses the outer one (with its own first-signal-only-records rule while it is entered).
Worker processes started inside :func:`children_ignore_sigint` ignore SIGINT from their first instruction, so
the Ctrl-C a terminal sends to every process of the job reaches only the parent, which decides.

Test hook (:func:`signal_point`): the code calls ``signal_point(name)`` at named moments (``startup``,
``train-step``, ``evaluation``, ``checkpoint-write``, ``policy-call``, ``expert-episode``), and the import of any
module ``M`` is the moment ``import:M``; when the environment variable ``FRMD_TEST_SIGNAL`` is set, the process
signals itself there, so a test hits each moment deterministically (``at=import:torch.nn``: in the middle of
importing torch, whatever the machine's speed). Its value is space-separated ``key=value`` pairs:
``at=POINT[@N][,POINT[@N]...]`` (the N-th time POINT is reached, N default 1, after the earlier points of the
list were reached in order), ``sig=SIGINT`` or ``SIGTERM``, ``times=K`` (K signals, default 1), ``group=1`` (to
the whole process group, as a terminal's Ctrl-C). Counting starts again at each ``startup``. Unset,
``signal_point`` costs one dictionary look-up.

Examples:
    >>> import os, signal
    >>> previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own, as in a terminal
    >>> with sigint_guard() as guard:
    ...     os.kill(os.getpid(), signal.SIGINT)   # the first signal is only recorded here
    ...     work_done = sum(range(10))            # ... so the work goes on to a safe point
    >>> guard.requested, work_done, guard.exit_code
    (True, 45, 130)
    >>> with sigint_guard() as guard:
    ...     try:
    ...         with guard.interruptible():
    ...             os.kill(os.getpid(), signal.SIGTERM)
    ...             for _ in range(10 ** 6):      # the handler raises at the next bytecode
    ...                 pass
    ...     except KeyboardInterrupt:
    ...         print("evaluation abandoned")
    evaluation abandoned
    >>> guard.signal_name, guard.exit_code
    ('SIGTERM', 143)
    >>> _ = signal.signal(signal.SIGINT, previous)
"""

from __future__ import annotations

import contextlib
import importlib.abc
import os
import signal
import sys
import threading
from typing import Callable, Iterator

__all__ = ["SIGNALS", "InterruptGuard", "sigint_guard", "command_guard", "requested", "exit_code", "signal_name",
           "children_ignore_sigint", "signal_point", "run_script"]

#: the signals a guard handles
SIGNALS = (signal.SIGINT, signal.SIGTERM)
_RAISE, _DEFER, _CRITICAL = "raise", "defer", "critical"


class InterruptGuard:
    """Signal handler state: how many signals arrived, the first one's number, and what the current section
    does with one."""

    def __init__(self):
        self.presses = 0
        self.signum: int | None = None
        self._modes: list[str] = []
        self._previous: dict = {}
        self.installed = False

    @property
    def requested(self) -> bool:
        """Whether a signal arrived (or :meth:`request` was called) since the guard was entered."""
        return self.presses > 0

    @property
    def signal_name(self) -> str:
        """``"SIGINT"`` or ``"SIGTERM"``: the first signal received (SIGINT when none came)."""
        return signal.Signals(self.signum or signal.SIGINT).name

    @property
    def exit_code(self) -> int:
        """The exit code of a command stopped by the first signal: 128 + its number (130 SIGINT, 143 SIGTERM)."""
        return 128 + int(self.signum or signal.SIGINT)

    def request(self, signum: int = signal.SIGINT) -> None:
        """Record a stop request, as one signal would (never raises)."""
        self._record(signum)

    def _record(self, signum: int) -> None:
        global _LAST_SIGNAL
        self.presses += 1
        if self.signum is None:
            self.signum = int(signum)
        _LAST_SIGNAL = self.signum

    def _handle(self, signum, frame) -> None:
        self._record(signum)
        if _CRITICAL in self._modes:
            return
        if (self._modes and self._modes[-1] == _RAISE) or self.presses >= 2:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def _mode(self, mode: str) -> Iterator[None]:
        self._modes.append(mode)
        try:
            yield
        finally:
            self._modes.pop()

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """A section that a signal cuts short at once (a request made before it raises on entry)."""
        if self.requested and _CRITICAL not in self._modes:
            raise KeyboardInterrupt
        with self._mode(_RAISE):
            yield

    def critical(self):
        """A section no signal interrupts (signals are still counted)."""
        return self._mode(_CRITICAL)

    def deferred(self):
        """A section where the first signal is only recorded (the job stops at its next safe point)."""
        return self._mode(_DEFER)

    def call(self, fn, *args):
        """``fn(*args)`` (a whole command) with the first signal raising ``KeyboardInterrupt`` at once outside its
        jobs' own sections, also one recorded before the call. After it (returned or raised) no signal raises any
        more: what the caller does next, reporting the outcome, is never cut short."""
        try:
            with self._mode(_RAISE):
                if self.requested:
                    raise KeyboardInterrupt
                return fn(*args)
        finally:
            self._modes.append(_CRITICAL)

    def __enter__(self) -> "InterruptGuard":
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                previous = signal.getsignal(sig)
                if previous not in (signal.SIG_IGN, None):
                    self._previous[sig] = previous
                    signal.signal(sig, self._handle)
            self.installed = bool(self._previous)
        return self

    def __exit__(self, *exc) -> bool:
        self._modes.clear()
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()
        self.installed = False
        return False


_ACTIVE: list[InterruptGuard] = []
_LAST_SIGNAL: int | None = None


@contextlib.contextmanager
def _entered(guard: InterruptGuard) -> Iterator[InterruptGuard]:
    with guard:
        _ACTIVE.append(guard)
        try:
            yield guard
        finally:
            _ACTIVE.pop()


@contextlib.contextmanager
def sigint_guard() -> Iterator[InterruptGuard]:
    """Enter an :class:`InterruptGuard` for a job with safe points (SIGINT and SIGTERM), or reuse the one active
    in this process; either way the first signal outside a section is only recorded while it is entered."""
    if _ACTIVE:
        with _ACTIVE[-1].deferred():
            yield _ACTIVE[-1]
        return
    with _entered(InterruptGuard()) as guard:
        yield guard


def command_guard() -> contextlib.AbstractContextManager[InterruptGuard]:
    """The guard of a whole command (the ``frmd`` entry point), which runs the command through
    :meth:`InterruptGuard.call` and exits with its :attr:`~InterruptGuard.exit_code` when a signal came."""
    return _entered(InterruptGuard())


def requested() -> bool:
    """Whether the guard active in this process has recorded a signal (``False`` without one): where an error
    may have been caused by a signal (see the module docstring), this says whether it was."""
    return bool(_ACTIVE) and _ACTIVE[-1].requested


def exit_code() -> int:
    """130 or 143: the exit code for the last signal any guard of this process received (130 when none came)."""
    return 128 + int(_LAST_SIGNAL or signal.SIGINT)


def run_script(main: Callable[[], int], prog: str) -> int:
    """``main()``'s exit code; after Ctrl-C or SIGTERM instead one line on stderr and 130 / 143, no traceback.

    For scripts (the examples) whose training stages save ``last.pt`` when a signal stops them
    (:class:`~torchrl_frmd.engine.TrainingInterrupted`) and resume it when started again, so the line says to run
    the same command again.
    """
    try:
        return main()
    except KeyboardInterrupt as stop:
        print(f"{prog}: stopped ({stop or 'interrupted'}); run the same command again to continue", file=sys.stderr)
        return exit_code()


def signal_name() -> str:
    """``"SIGINT"`` or ``"SIGTERM"``: the last signal any guard of this process received (SIGINT when none came)."""
    return signal.Signals(_LAST_SIGNAL or signal.SIGINT).name


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes started inside (``multiprocessing`` spawn workers) ignore SIGINT from their first instruction.

    An ignored signal stays ignored across ``exec`` and a Python started that way keeps it so, while a handler
    set later (a pool initializer) comes after the worker's imports, where a Ctrl-C prints a traceback. SIGINT is
    blocked meanwhile, so one that arrives here is delivered to this process's handler afterwards, not lost.
    SIGTERM stays at its default in the children: it ends them silently (``Pool.terminate`` relies on it).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, handler)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


# -- the test hook (module docstring) ------------------------------------------------------------------------------
_PLAN: dict = {"spec": None}


def _parse(spec: str) -> dict:
    opts = dict(item.partition("=")[::2] for item in spec.split())
    steps = []
    for part in opts.get("at", "").split(","):
        name, _, n = part.partition("@")
        steps.append((name, int(n or 1)))
    return {"spec": spec, "steps": steps, "index": 0, "count": 0, "sig": signal.Signals[opts.get("sig", "SIGINT")],
            "times": int(opts.get("times", 1)), "group": opts.get("group") == "1"}


class _ImportPoints(importlib.abc.MetaPathFinder):
    """Makes the start of every import the moment ``import:<module>`` (it finds nothing itself)."""

    def find_spec(self, fullname, path, target=None):
        signal_point("import:" + fullname)
        return None


def signal_point(name: str) -> None:
    """A named moment of a command: signal this process here when ``FRMD_TEST_SIGNAL`` asks (module docstring)."""
    spec = os.environ.get("FRMD_TEST_SIGNAL")
    if not spec:
        return
    if name == "startup" or _PLAN["spec"] != spec:  # a command starts: count from here
        _PLAN.update(_parse(spec))
        if any(point.startswith("import:") for point, _ in _PLAN["steps"]) and not any(
                isinstance(finder, _ImportPoints) for finder in sys.meta_path):
            sys.meta_path.insert(0, _ImportPoints())
    plan = _PLAN
    if plan["index"] >= len(plan["steps"]) or plan["steps"][plan["index"]][0] != name:
        return
    plan["count"] += 1
    if plan["count"] < plan["steps"][plan["index"]][1]:
        return
    plan["index"], plan["count"] = plan["index"] + 1, 0
    if plan["index"] < len(plan["steps"]):
        return
    for _ in range(plan["times"]):
        if plan["group"]:
            os.killpg(os.getpgid(0), plan["sig"])
        else:
            os.kill(os.getpid(), plan["sig"])
