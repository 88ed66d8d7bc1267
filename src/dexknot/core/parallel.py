"""Independent episodes on a pool of workers: local processes (the default) or Ray tasks.

The evaluation's trials, the expert's demonstration cells and the knot-check cases are
independent and seeded by their own index, so the backend changes how long they take,
never what they give. :func:`run_tasks` runs ``fn(*args)`` for every argument tuple and
returns the results in argument order (:func:`iter_tasks` yields them as they finish):

- ``ray_address == ""``: ``workers`` spawned processes on this machine (1 = in this process);
- ``ray_address == "local"``: a Ray cluster of ``workers`` CPUs started for this call and
  stopped after it (no setup; what CI runs);
- any other address (``auto``, ``HOST:6379``, ``ray://HOST:10001``): the tasks go to that
  running cluster (``ray start --head`` on one node, ``ray start --address HOST:6379`` on the
  others), one CPU each. The nodes must see the repository at the same path (a shared file
  system): workers read the catalog and the policies from it.

Workers are fresh interpreters (spawn, or Ray's worker processes): no GL or MuJoCo state is
inherited. ``initializer`` runs once per process before its first task (thread pinning). A spawned
worker logs to stderr at the caller's level (a fresh interpreter has no handler: its INFO lines,
the expert's per-attempt progress among them, would be lost).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import socket
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

from tqdm import tqdm

from dexknot.core.errors import DexKnotError
from dexknot.core.logs import configure_logging

log = logging.getLogger(__name__)

__all__ = ["ParallelError", "RAY_FORWARDED_ENV", "ReplicaDone", "is_training_replica", "iter_tasks", "n_workers",
           "run_tasks"]

T = TypeVar("T")

# Environment the workers of a Ray cluster need to render and import as the driver does.
RAY_FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS", "PYTHONPATH", "OMP_NUM_THREADS")

# Seconds to wait for a cluster's head to accept a connection before the run is refused.
CONNECT_TIMEOUT_S = 5.0

_initialized: set[Callable[[], None]] = set()


class ParallelError(DexKnotError, RuntimeError):
    """The Ray backend was asked for but cannot run (package missing, cluster unreachable)."""


class ReplicaDone(Exception):
    """A data-parallel training replica (not global rank 0) finished its fit: rank 0 writes the outputs."""


# Rank variables of Lightning's ddp launcher (LOCAL_RANK), a multi-node run (NODE_RANK) and torchrun/SLURM.
_RANK_ENV = ("LOCAL_RANK", "NODE_RANK", "RANK", "SLURM_PROCID")


def is_training_replica() -> bool:
    """Whether this process is a data-parallel replica of a training stage (any rank variable != 0).

    Lightning's ``ddp`` strategy re-runs the stage script once per extra device with
    ``LOCAL_RANK`` set; only global rank 0 (no rank variable, or all 0) owns the MLflow run
    and writes the stage's outputs.
    """
    return any(os.environ.get(name, "0").strip() not in ("", "0") for name in _RANK_ENV)


def lower_thread_priority(nice: int) -> bool:
    """Add ``nice`` to the calling thread's nice value (Linux: a thread is its own task); False where refused.

    The runtime runs its episode starts below the running robots' steps with this. Relative to
    the process's own nice value, so a server started under ``nice`` keeps the order; lowering a
    priority needs no privilege.
    """
    if nice <= 0:
        return True
    try:
        thread = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, thread, min(19, os.getpriority(os.PRIO_PROCESS, thread) + nice))
    except (AttributeError, OSError) as exc:  # not Linux, or not allowed: the thread keeps its priority
        log.info("cannot lower this thread's priority by %d: %s", nice, exc)
        return False
    return True


def n_workers(requested: int, n_tasks: int) -> int:
    """Worker processes for ``n_tasks``: ``requested`` (0 = one per core), at least 1, at most ``n_tasks``."""
    return max(1, min(requested or os.cpu_count() or 1, n_tasks))


@contextlib.contextmanager
def _environment(values: Mapping[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` set inside the block (spawned workers inherit it), restored after."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _once(initializer: Callable[[], None] | None) -> None:
    if initializer is not None and initializer not in _initialized:
        initializer()
        _initialized.add(initializer)


def _start_worker(level: int, initializer: Callable[[], None] | None) -> None:
    configure_logging(level)
    _once(initializer)


def _call(fn: Callable[..., T], args: tuple, initializer: Callable[[], None] | None) -> T:
    _once(initializer)
    return fn(*args)


def run_tasks(fn: Callable[..., T], args: Sequence[tuple], *, workers: int = 0, ray_address: str = "",
              initializer: Callable[[], None] | None = None, environment: Mapping[str, str] | None = None,
              desc: str = "tasks", unit: str = "task", progress: bool = True) -> list[T]:
    """``[fn(*a) for a in args]`` on the chosen backend (see the module docstring), in ``args`` order."""
    results = dict(iter_tasks(fn, args, workers=workers, ray_address=ray_address, initializer=initializer,
                              environment=environment, desc=desc, unit=unit, progress=progress))
    return [results[i] for i in range(len(args))]


def iter_tasks(fn: Callable[..., T], args: Sequence[tuple], *, workers: int = 0, ray_address: str = "",
               initializer: Callable[[], None] | None = None, environment: Mapping[str, str] | None = None,
               desc: str = "tasks", unit: str = "task", progress: bool = True) -> Iterator[tuple[int, T]]:
    """``(index, fn(*args[index]))`` in the order the tasks finish (a progress bar with rate and ETA).

    ``fn`` and ``initializer`` must be module-level functions (they are pickled by reference).
    ``environment``: variables every worker process starts with (thread pools a library reads
    once at start, e.g. llvmpipe's ``LP_NUM_THREADS``); set in this process while the pool
    spawns, and in Ray's ``runtime_env``; the in-process path leaves the environment alone.
    A task's exception is raised here, unchanged, after the pool is shut down.
    """
    if not args:
        return
    with tqdm(total=len(args), desc=desc, unit=unit, disable=not progress) as bar:
        if ray_address:
            for index, result in _run_ray(fn, args, workers, ray_address, initializer, environment or {}):
                yield index, result
                bar.update()
        elif n_workers(workers, len(args)) == 1:
            for index, task_args in enumerate(args):
                yield index, _call(fn, task_args, initializer)
                bar.update()
        else:
            context = multiprocessing.get_context("spawn")
            with (_environment(environment or {}),
                  ProcessPoolExecutor(max_workers=n_workers(workers, len(args)), mp_context=context,
                                      initializer=_start_worker,
                                      initargs=(logging.getLogger().getEffectiveLevel(), initializer)) as pool):
                futures = {pool.submit(fn, *task_args): index for index, task_args in enumerate(args)}
                try:
                    for future in as_completed(futures):
                        yield futures[future], future.result()
                        bar.update()
                except BaseException:
                    # A failed task (or Ctrl-C) ends the run now, not after every queued task.
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise


def _run_ray(fn: Callable[..., T], args: Sequence[tuple], workers: int, address: str,
             initializer: Callable[[], None] | None, environment: Mapping[str, str]):
    """Yield ``(index, result)`` as Ray tasks finish; starts (and stops) a local cluster for ``local``."""
    try:
        import ray
    except ImportError as exc:
        raise ParallelError(f"ray_address={address!r} needs the ray package: pip install 'dexknot[ray]'") from exc
    started = False
    if not ray.is_initialized():
        env = {**{k: os.environ[k] for k in RAY_FORWARDED_ENV if k in os.environ}, **environment}
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                   "runtime_env": {"env_vars": env}, "logging_level": "warning"}
        if address == "local":
            options["num_cpus"] = n_workers(workers, len(args))
        elif address != "auto":
            _check_reachable(address)
        try:
            ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ParallelError(f"ray_address={address!r}: cannot start or reach the Ray cluster ({exc}); "
                                "use 'local', 'auto' (a cluster started with `ray start --head` on this "
                                "node) or HOST:PORT, or '' for local processes") from exc
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_call)
        pending = {remote.remote(fn, task_args, initializer): index for index, task_args in enumerate(args)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    # Both a RayTaskError and the task's own exception class: callers catch what fn raises.
                    raise exc.as_instanceof_cause() from None
                yield pending.pop(ref), result
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str) -> None:
    """Fail fast on a cluster that does not answer: ``ray.init`` retries an unreachable GCS for minutes."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except (OSError, ValueError) as exc:
        raise ParallelError(f"ray_address={address!r}: no Ray cluster answers there ({exc}); expected "
                            "HOST:PORT of a head started with `ray start --head`, 'auto', 'local', or '' "
                            "for local processes") from exc
