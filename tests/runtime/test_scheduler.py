"""Admission control: a running robot's step never waits behind other robots' episode starts."""

from __future__ import annotations

import threading
import time

import pytest

from dexknot.runtime.scheduler import InferenceScheduler, Overloaded


@pytest.fixture
def scheduler():
    scheduler = InferenceScheduler(threads=2, max_pending_starts=3)
    yield scheduler
    scheduler.shutdown()


def test_an_episode_start_on_an_idle_scheduler_runs(scheduler) -> None:
    # Reproduces a lost wake-up: notify() woke the step-only thread and the start waited forever.
    for i in range(20):
        assert scheduler.submit(lambda i=i: i, episode_start=True).result(timeout=5) == i
        time.sleep(0.01)


def test_steps_pass_running_and_waiting_starts_and_excess_starts_are_refused(scheduler) -> None:
    release = threading.Event()
    order: list[str] = []
    running = scheduler.submit(lambda: (release.wait(10), order.append("start 0")), episode_start=True)
    time.sleep(0.1)
    waiting = [scheduler.submit(lambda i=i: order.append(f"start {i}"), episode_start=True) for i in (1, 2, 3)]
    with pytest.raises(Overloaded, match="3 episode starts already waiting"):
        scheduler.submit(lambda: None, episode_start=True)
    start = time.perf_counter()
    steps = [scheduler.submit(lambda i=i: order.append(f"step {i}"), episode_start=False) for i in range(5)]
    for step in steps:
        step.result(timeout=5)
    assert time.perf_counter() - start < 1.0  # while a start still blocks one thread
    assert scheduler.pending() == {"steps": 0, "episode_starts": 3, "running_episode_starts": 1}
    release.set()
    running.result(timeout=5)
    for future in waiting:
        future.result(timeout=5)
    assert order == [f"step {i}" for i in range(5)] + [f"start {i}" for i in range(4)]


def test_a_failing_job_reports_its_exception_and_the_thread_goes_on(scheduler) -> None:
    def fail() -> None:
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        scheduler.submit(fail, episode_start=True).result(timeout=5)
    assert scheduler.submit(lambda: 7, episode_start=True).result(timeout=5) == 7


def test_one_thread_runs_both_kinds() -> None:
    scheduler = InferenceScheduler(threads=1, max_pending_starts=1)
    try:
        assert scheduler.submit(lambda: 1, episode_start=True).result(timeout=5) == 1
        assert scheduler.submit(lambda: 2, episode_start=False).result(timeout=5) == 2
    finally:
        scheduler.shutdown()
