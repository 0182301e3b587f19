"""Independent steps side by side: the one helper that puts a second core to work outside Dr.Jit's loop.

Outside the optimisation loop the geometry stage ran on one core: its steps are numpy, libigl
and Dr.Jit calls made from Python one after the other. Most of them release the GIL while they
work, so two steps that need nothing from each other (binding the two candidate bands, judging
them, a report's figures of two meshes) run in two threads in ~0.6 of the time they take in turn
(docs/geometry_fidelity.md, finding 47).
"""
from __future__ import annotations

import os
import threading
from typing import Callable, Generic, TypeVar

T = TypeVar("T")


def serial() -> bool:
    """Whether this process has one core to use: ``CM_MITSUBA_THREADS=1`` (what the batch runner
    sets when it gives each case one core) or a one-core machine."""
    return os.environ.get("CM_MITSUBA_THREADS", "").strip() == "1" or (os.cpu_count() or 1) < 2


class Beside(Generic[T]):
    """``call()`` started now in a thread of its own, for a step whose result is needed only later.

    :meth:`result` waits for it and returns its value or raises its exception. Where :func:`serial`,
    nothing runs until :meth:`result` is asked for. :meth:`settle` waits for a call that is running
    and never starts one: what a caller that fails before it needs the result does, so no step is
    left running behind it; ``with Beside(call) as step:`` settles it when the block is left, however.
    :meth:`done` is a step that has its value already. Ctrl-C while waiting raises at once (the
    thread is a daemon).
    """

    def __init__(self, call: Callable[[], T]):
        self._call = call
        self._value: T | None = None
        self._error: BaseException | None = None
        self._done = False
        self._thread: threading.Thread | None = None
        if not serial():
            self._thread = threading.Thread(target=self._run, name="cm-mitsuba-step", daemon=True)
            self._thread.start()

    @classmethod
    def done(cls, value: T) -> "Beside[T]":
        """A step that has ended with ``value``: nothing runs (for callers with nothing to look for)."""
        step = cls.__new__(cls)
        step._call, step._value, step._error, step._done, step._thread = (lambda: value), value, None, True, None
        return step

    def __enter__(self) -> "Beside[T]":
        return self

    def __exit__(self, *exc) -> None:
        self.settle()

    def _run(self) -> None:
        try:
            self._value = self._call()
        except BaseException as exc:  # noqa: BLE001  (handed to the caller's thread by result())
            self._error = exc
        self._done = True

    def settle(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def result(self) -> T:
        if self._thread is None and not self._done:
            self._run()
        self.settle()
        if self._error is not None:
            raise self._error
        return self._value

    def __repr__(self) -> str:
        state = "done" if self._done else "running" if self._thread is not None else "not started"
        return f"Beside({getattr(self._call, '__name__', 'call')}, {state})"


def concurrently(*calls: Callable[[], T]) -> list[T]:
    """Each call's result, in order. The first call runs in this thread, each other one in a thread
    of its own beside it (one after the other where :func:`serial`). Every call has ended when
    this returns or raises, and the first exception in call order is the one raised: a step that
    fails never leaves another still running behind the caller. Ctrl-C while waiting raises at
    once; the others' threads are daemons and do not hold the process up."""
    if len(calls) < 2 or serial():
        return [call() for call in calls]
    others = [Beside(call) for call in calls[1:]]
    try:
        first = calls[0]()
    finally:
        for other in others:
            other.settle()
    return [first] + [other.result() for other in others]
