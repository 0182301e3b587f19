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
from typing import Callable, TypeVar

T = TypeVar("T")


def serial() -> bool:
    """Whether this process has one core to use: ``CM_MITSUBA_THREADS=1`` (what the batch runner
    sets when it gives each case one core) or a one-core machine."""
    return os.environ.get("CM_MITSUBA_THREADS", "").strip() == "1" or (os.cpu_count() or 1) < 2


def concurrently(*calls: Callable[[], T]) -> list[T]:
    """Each call's result, in order. The first call runs in this thread, each other one in a thread
    of its own beside it (one after the other where :func:`serial`). Every call has ended when
    this returns or raises, and the first exception in call order is the one raised: a step that
    fails never leaves another still running behind the caller. Ctrl-C while waiting raises at
    once; the others' threads are daemons and do not hold the process up."""
    if len(calls) < 2 or serial():
        return [call() for call in calls]
    results: list = [None] * len(calls)
    errors: list[BaseException | None] = [None] * len(calls)

    def run(k: int) -> None:
        try:
            results[k] = calls[k]()
        except BaseException as exc:  # noqa: BLE001  (handed to the caller's thread below)
            errors[k] = exc

    threads = [threading.Thread(target=run, args=(k,), name=f"cm-mitsuba-step-{k}", daemon=True)
               for k in range(1, len(calls))]
    for thread in threads:
        thread.start()
    run(0)
    for thread in threads:
        thread.join()
    for exc in errors:
        if exc is not None:
            raise exc
    return results
