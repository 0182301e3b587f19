"""The package's errors: one base, two kinds that the command line maps to exit codes.

:class:`BadInput` (exit 2) means the user can fix the input: the message names the
problem and the fix. :class:`Failure` (exit 1) means the run could not produce a
result it can stand behind; the message says what failed and what to try.
"""
from __future__ import annotations

import contextlib
import signal
import threading


class CMError(Exception):
    """Base of every error cm_mitsuba raises on purpose."""


class BadInput(CMError, ValueError):
    """An input (file, mesh, spec, option) cannot be used as given."""


class Failure(CMError, RuntimeError):
    """A stage ran but its result is not good enough to hand to the user."""


class InvalidResult(Failure):
    """The fused output would be invalid (open, non-manifold, self-intersecting) or worse than
    the plain Boolean; what was written instead is named in the message."""


_CTRL_C = 0


def ctrl_c_count() -> int:
    """How many Ctrl-Cs :func:`ctrl_c_stops` has seen: a second one raised inside a Dr.Jit
    operation comes out wrapped in another error, and the CLI still reports it as an interruption."""
    return _CTRL_C


class StopRequest:
    """What :func:`ctrl_c_stops` hands the loop: whether Ctrl-C asked it to stop."""

    def __init__(self) -> None:
        self.requested = False

    def __bool__(self) -> bool:
        return self.requested

    def __repr__(self) -> str:
        return f"StopRequest(requested={self.requested})"


@contextlib.contextmanager
def ctrl_c_stops():
    """Within: the first Ctrl-C only sets the yielded :class:`StopRequest`, which an optimisation
    loop polls between iterations (so it never lands inside a Dr.Jit operation, which would wrap
    it in another error); a second Ctrl-C raises KeyboardInterrupt at once. Outside the main
    thread, where handlers cannot be set, Ctrl-C behaves as usual."""
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        global _CTRL_C
        _CTRL_C += 1
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
