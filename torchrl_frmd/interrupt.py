"""Ctrl-C as an expected event: SIGINT becomes a request that long jobs honour at a safe point.

Training and collection run inside :func:`sigint_guard`. The first Ctrl-C only records a request
(:attr:`InterruptGuard.requested`); the job finishes what it is doing -- a training step, an expert episode --
and stops there cleanly (``frmd train-*``: writes ``last.pt``, prints how to resume, exits 130). Inside
:meth:`InterruptGuard.interruptible` sections (an evaluation, whose result can be thrown away) the first press
raises ``KeyboardInterrupt`` at once; inside :meth:`InterruptGuard.critical` sections (a checkpoint or dataset
write) no press ever raises. A second press outside a critical section raises ``KeyboardInterrupt`` at once,
for a job that does not reach its next safe point.

An exception raised by a press may reach the caller as another type: a ``KeyboardInterrupt`` inside
tensordict's ``to_module`` context surfaces as ``RuntimeError: Converting a tensordict to boolean value is not
permitted`` (its ``__exit__`` returns a TensorDict). Callers therefore ask :attr:`InterruptGuard.requested`,
not the exception type, whether an error came from Ctrl-C.

The guard does nothing outside the main thread, or where SIGINT is ignored (a job started in the background
with ``nohup``/``&`` keeps ignoring it). Guards nest: an inner :func:`sigint_guard` reuses the outer one.

Examples:
    >>> import os, signal
    >>> previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own, as in a terminal
    >>> with sigint_guard() as guard:
    ...     os.kill(os.getpid(), signal.SIGINT)   # the first press is only recorded here
    ...     work_done = sum(range(10))            # ... so the work goes on to a safe point
    >>> guard.requested, work_done
    (True, 45)
    >>> with sigint_guard() as guard:
    ...     try:
    ...         with guard.interruptible():
    ...             os.kill(os.getpid(), signal.SIGINT)
    ...             for _ in range(10 ** 6):      # the handler raises at the next bytecode
    ...                 pass
    ...     except KeyboardInterrupt:
    ...         print("evaluation abandoned")
    evaluation abandoned
    >>> _ = signal.signal(signal.SIGINT, previous)
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

__all__ = ["InterruptGuard", "sigint_guard"]


class InterruptGuard:
    """SIGINT handler state: how many presses arrived, and whether the current section may be cut short."""

    def __init__(self):
        self.presses = 0
        self._interruptible = 0
        self._critical = 0
        self._previous = None
        self.installed = False

    @property
    def requested(self) -> bool:
        """Whether Ctrl-C was pressed (or :meth:`request` called) since the guard was entered."""
        return self.presses > 0

    def request(self) -> None:
        """Record a stop request, as one Ctrl-C press would (never raises)."""
        self.presses += 1

    def _handle(self, signum, frame) -> None:
        self.presses += 1
        if self._critical:
            return
        if self._interruptible or self.presses >= 2:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """A section that a press cuts short at once (a request made before it raises on entry)."""
        if self.requested and not self._critical:
            raise KeyboardInterrupt
        self._interruptible += 1
        try:
            yield
        finally:
            self._interruptible -= 1

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """A section no press interrupts (presses are still counted)."""
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1

    def __enter__(self) -> "InterruptGuard":
        if threading.current_thread() is threading.main_thread():
            previous = signal.getsignal(signal.SIGINT)
            if previous not in (signal.SIG_IGN, None):
                self._previous = previous
                signal.signal(signal.SIGINT, self._handle)
                self.installed = True
        return self

    def __exit__(self, *exc) -> bool:
        if self.installed:
            signal.signal(signal.SIGINT, self._previous)
            self.installed = False
        return False


_ACTIVE: list[InterruptGuard] = []


@contextlib.contextmanager
def sigint_guard() -> Iterator[InterruptGuard]:
    """Enter an :class:`InterruptGuard` (or reuse the one already active in this process)."""
    if _ACTIVE:
        yield _ACTIVE[-1]
        return
    guard = InterruptGuard()
    with guard:
        _ACTIVE.append(guard)
        try:
            yield guard
        finally:
            _ACTIVE.pop()
