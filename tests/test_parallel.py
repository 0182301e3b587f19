"""cm_mitsuba.parallel: independent steps side by side, failures handed back whole."""
import threading
import time

import pytest

from cm_mitsuba import parallel
from cm_mitsuba.parallel import Beside, concurrently


def test_the_calls_run_side_by_side_and_come_back_in_order(monkeypatch):
    """Each call waits for the others at a barrier: run one after the other they would time out."""
    monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 2)
    meet = threading.Barrier(3, timeout=20)

    def step(k):
        meet.wait()
        return k, threading.current_thread() is threading.main_thread()

    results = concurrently(*(lambda k=k: step(k) for k in range(3)))
    assert [k for k, _ in results] == [0, 1, 2]
    assert [main for _, main in results] == [True, False, False]      # the first runs in the caller's thread


def test_the_first_failure_in_call_order_is_raised_once_every_call_has_ended(monkeypatch):
    monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 2)
    ended = []

    def slow():
        time.sleep(0.3)
        ended.append("slow")
        return 1

    def fails(exc):
        raise exc

    with pytest.raises(ValueError, match="first"):
        concurrently(slow, lambda: fails(ValueError("first")), lambda: fails(KeyError("second")))
    assert ended == ["slow"]


@pytest.mark.parametrize("env, cores", [("1", 2), (None, 1)])
def test_one_core_runs_the_calls_in_turn(monkeypatch, env, cores):
    """The batch runner gives each case one core (CM_MITSUBA_THREADS=1): no threads then."""
    if env is None:
        monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    else:
        monkeypatch.setenv("CM_MITSUBA_THREADS", env)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: cores)
    order = []
    results = concurrently(*(lambda k=k: order.append((k, threading.current_thread().name)) or k for k in range(3)))
    assert results == [0, 1, 2] and [k for k, _ in order] == [0, 1, 2]
    assert {name for _, name in order} == {threading.main_thread().name}


def test_a_step_started_beside_runs_while_the_caller_works_and_hands_back_its_failure(monkeypatch):
    monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 2)
    meet = threading.Barrier(2, timeout=20)
    started = Beside(lambda: meet.wait() is not None and threading.current_thread().name)
    meet.wait()                                   # the caller's own work, while the step runs
    assert started.result() == "cm-mitsuba-step"
    failing = Beside(lambda: 1 / 0)
    failing.settle()                              # waits, raises nothing
    with pytest.raises(ZeroDivisionError):
        failing.result()


def test_on_one_core_a_step_beside_runs_only_when_its_result_is_asked_for(monkeypatch):
    monkeypatch.setenv("CM_MITSUBA_THREADS", "1")
    ran = []
    step = Beside(lambda: ran.append(threading.current_thread().name) or 7)
    step.settle()                                 # a caller that fails first never starts it
    assert ran == []
    assert step.result() == 7 and step.result() == 7 and ran == [threading.main_thread().name]


def test_a_step_beside_used_as_a_block_has_ended_when_the_block_is_left_and_done_runs_nothing(monkeypatch):
    monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 2)
    ended = []
    with pytest.raises(KeyError):
        with Beside(lambda: time.sleep(0.3) or ended.append(True)):
            raise KeyError("the caller failed first")
    assert ended == [True]
    with Beside.done(5) as step:
        pass
    assert step.result() == 5 and "done" in repr(step)
