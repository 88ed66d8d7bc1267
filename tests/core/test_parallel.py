"""The episode pools: results in argument order and equal on every backend; a task's error is the caller's."""

from __future__ import annotations

import logging
import os
import threading

import pytest

from dexknot.core.parallel import ParallelError, lower_thread_priority, n_workers, run_tasks

THREADS_ENV = "DEXKNOT_TEST_INITIALIZED"


def square_with_pid(x: int) -> tuple[int, int, str | None]:
    return x * x, os.getpid(), os.environ.get(THREADS_ENV)


def mark_initialized() -> None:
    os.environ[THREADS_ENV] = "yes"


def log_task(x: int) -> int:
    logging.getLogger("dexknot.test_worker").info("task %d done in pid %d", x, os.getpid())
    logging.getLogger("dexknot.test_worker").debug("task %d debug", x)
    return x


def fail_on_three(x: int) -> int:
    if x == 3:
        raise KeyError(f"task {x}")
    return x


def test_worker_count_is_bounded_by_tasks_and_cores() -> None:
    assert n_workers(0, 1) == 1 and n_workers(8, 3) == 3 and n_workers(2, 10) == 2
    assert n_workers(0, 1000) == (os.cpu_count() or 1)
    assert n_workers(4, 0) == 1


def test_in_process_and_process_pool_agree_and_run_the_initializer_in_each_worker() -> None:
    args = [(i,) for i in range(6)]
    local = run_tasks(square_with_pid, args, workers=1, initializer=mark_initialized, progress=False)
    pool = run_tasks(square_with_pid, args, workers=2, initializer=mark_initialized, progress=False)
    assert [r[0] for r in local] == [r[0] for r in pool] == [i * i for i in range(6)]
    assert {r[1] for r in local} == {os.getpid()}
    assert os.getpid() not in {r[1] for r in pool}
    assert all(r[2] == "yes" for r in local + pool)


def test_spawned_workers_log_to_stderr_at_the_callers_level(capfd) -> None:
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.INFO)
    try:
        run_tasks(log_task, [(i,) for i in range(4)], workers=2, progress=False)
    finally:
        root.setLevel(level)
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if "dexknot.test_worker" in line]
    assert sorted(int(line.split("task ")[1].split()[0]) for line in lines) == [0, 1, 2, 3]
    assert all(" INFO " in line and str(os.getpid()) not in line.split("pid ")[1] for line in lines)
    assert "debug" not in err


def test_a_failing_task_raises_its_own_exception_from_the_pool() -> None:
    with pytest.raises(KeyError, match="task 3"):
        run_tasks(fail_on_three, [(i,) for i in range(6)], workers=2, progress=False)


def test_no_tasks_start_no_pool() -> None:
    assert run_tasks(square_with_pid, [], ray_address="unreachable:1", progress=False) == []


@pytest.mark.slow
def test_a_local_ray_cluster_gives_the_process_pool_results_and_errors() -> None:
    pytest.importorskip("ray")
    args = [(i,) for i in range(5)]
    ray_results = run_tasks(square_with_pid, args, workers=2, ray_address="local", initializer=mark_initialized,
                            progress=False)
    assert [r[0] for r in ray_results] == [i * i for i in range(5)]
    assert all(r[2] == "yes" for r in ray_results) and os.getpid() not in {r[1] for r in ray_results}
    with pytest.raises(KeyError, match="task 3"):
        run_tasks(fail_on_three, [(i,) for i in range(5)], workers=2, ray_address="local", progress=False)


@pytest.mark.slow
def test_an_unreachable_ray_cluster_is_a_named_error() -> None:
    pytest.importorskip("ray")
    with pytest.raises(ParallelError, match="ray_address='127.0.0.1:1'"):
        run_tasks(square_with_pid, [(1,)], ray_address="127.0.0.1:1", progress=False)


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="per-thread nice values are a Linux feature")
def test_lower_thread_priority_adds_to_the_calling_threads_nice_only() -> None:
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: list[tuple[bool, int]] = []

    def worker() -> None:
        seen.append((lower_thread_priority(3), os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen == [(True, min(19, base + 3))]
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base  # this thread untouched
